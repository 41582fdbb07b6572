"""One simplified, CSE'd description of a generated function, shared by every backend.

A :class:`~nhgen.spec.ir.FunctionSpec` is turned, once, into a
:class:`FlatFunction`: a straight-line list of assignments ``_tmpN = expr``
followed by the output expressions, all in terms of the input symbols and
earlier temporaries.  Every ``guard(d, eps)`` becomes a statement of its own
(``_gN = guard(d, eps)``) so that each backend can print it as a helper that
also sets the ``STATUS_SINGULAR`` bit.

Everything here is deterministic: temporaries come from a numbered symbol
generator, ``sympy.cse`` runs with canonical ordering, and no ``set`` is ever
iterated, so two derivations produce byte-identical code.
"""
from __future__ import annotations

import keyword
import re
from dataclasses import dataclass

import sympy as sp

from ..spec.functions import guard, guards_in, spow
from . import dag
from .dag import memoised
from ..spec.ir import Argument, FunctionSpec, Output

#: Names no generated identifier may take (C and Python keywords, helper names).
RESERVED = frozenset(
    set(keyword.kwlist)
    | {
        "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else",
        "enum", "extern", "float", "for", "goto", "if", "inline", "int", "long", "register",
        "restrict", "return", "short", "signed", "sizeof", "static", "struct", "switch", "typedef",
        "union", "unsigned", "void", "volatile", "while", "math", "np", "ca", "status", "p",
        "out", "self", "inf", "nan", "pi", "e", "E", "I", "N",
    }
)


#: integer powers up to this exponent are printed as multiplications by every backend
MAX_EXPAND = 8


@dataclass(frozen=True)
class Statement:
    """``target = expr``; ``is_guard`` marks ``target = guard(d, eps)`` (``expr`` is the guard)."""

    target: sp.Symbol
    expr: sp.Expr
    is_guard: bool = False


@dataclass(frozen=True)
class FlatOutput:
    spec: Output
    exprs: tuple[sp.Expr, ...]
    #: value returned for each component when the status is NONFINITE:
    #: ``safe`` (default 0) clamped to ``[lower, upper]``.
    fallback: tuple[float, ...]


@dataclass(frozen=True)
class FlatFunction:
    spec: FunctionSpec
    statements: tuple[Statement, ...]
    outputs: tuple[FlatOutput, ...]
    #: identifier used for each input symbol in generated code
    names: dict

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def inputs(self) -> tuple[Argument, ...]:
        return self.spec.inputs

    @property
    def guards(self) -> tuple[Statement, ...]:
        return tuple(s for s in self.statements if s.is_guard)

    def op_count(self) -> int:
        """Operations after CSE, counted by ``sympy.count_ops`` (each guard counts as one call);
        counted once, then remembered (derive and every backend print it)."""
        n = self.__dict__.get("_op_count")
        if n is not None:
            return n
        n = 0
        for s in self.statements:
            n += int(sp.count_ops(s.expr))
        for o in self.outputs:
            n += sum(int(sp.count_ops(e)) for e in o.exprs)
        self.__dict__["_op_count"] = n      # frozen dataclass: a cache, not a field
        return n


def identifier(name: str) -> str:
    """A C- and Python-safe identifier for a symbol name (``m_{11}`` -> ``m_11``)."""
    ident = re.sub(r"[^0-9A-Za-z_]", "_", name)
    ident = re.sub(r"_+", "_", ident).strip("_") or "v"
    if ident[0].isdigit():
        ident = "v" + ident
    if ident in RESERVED or ident.startswith("_tmp") or ident.startswith("_g"):
        ident = ident + "_"
    return ident


def input_names(spec: FunctionSpec) -> dict:
    """Unique identifiers for every input symbol, in argument order."""
    names: dict = {}
    used: dict[str, int] = {a.name: 1 for a in spec.inputs}
    used.update({o.name: 1 for o in spec.outputs})
    for arg in spec.inputs:
        for s in arg.symbols:
            if s in names:
                continue
            base = identifier(s.name)
            ident = base
            k = 1
            while ident in used:
                ident = f"{base}_{k}"
                k += 1
            used[ident] = 1
            names[s] = ident
    return names


def fallback_values(out: Output) -> tuple[float, ...]:
    n = len(out.exprs)
    safe = list(out.safe) if out.safe is not None else [0.0] * n
    vals = []
    for i in range(n):
        v = float(safe[i])
        if out.lower is not None:
            v = max(v, float(out.lower[i]))
        if out.upper is not None:
            v = min(v, float(out.upper[i]))
        vals.append(v)
    return tuple(vals)


def _prepare(expr: sp.Expr) -> sp.Expr:
    """Cheap, predictable clean-up before CSE (no full ``simplify``: it is slow on large laws
    and changes nothing the C compiler or CSE would not)."""
    expr = sp.sympify(expr)
    # Floats equal to small integers print better as integers (exact in every backend).
    reps = {}
    for a in sp.preorder_traversal(expr):
        if isinstance(a, sp.Float) and a == int(a) and abs(a) < 2**24:
            reps[a] = sp.Integer(int(a))
    if reps:
        expr = expr.xreplace(reps)
    return expr.replace(lambda e: isinstance(e, sp.Add), _pythagoras)


def _pythagoras(add: sp.Expr) -> sp.Expr:
    """``c sin(a)^2 + c cos(a)^2 = c`` inside a sum (a rotation's columns have unit norm,
    e.g. the heading rotation (3.1) differentiated in (3.50)); a targeted rule, not
    ``trigsimp``.  Every pair with the same argument and the same cofactor is replaced."""
    terms = list(sp.Add.make_args(add))
    squares = []
    for k, t in enumerate(terms):
        for f in sp.Mul.make_args(t):
            if isinstance(f, sp.Pow) and f.exp == 2 and isinstance(f.base, (sp.sin, sp.cos)):
                squares.append((k, f))
    used: set = set()
    out = []
    for k, f in squares:
        if k in used or not isinstance(f.base, sp.sin):
            continue
        a = f.base.args[0]
        cof = terms[k] / f
        for k2, f2 in squares:
            if k2 not in used and k2 != k and isinstance(f2.base, sp.cos) and f2.base.args[0] == a \
                    and terms[k2] / f2 == cof:
                used.update((k, k2))
                out.append(cof)
                break
    if not used:
        return add
    return sp.Add(*([t for k, t in enumerate(terms) if k not in used] + out))


def _repeats_base(exp) -> bool:
    """Whether a power with this exponent prints its base more than once."""
    if exp.is_Integer:
        return 2 <= abs(int(exp)) <= MAX_EXPAND
    if exp.is_Rational and exp.q == 2:
        return 3 <= abs(exp.p) <= 2 * MAX_EXPAND + 1
    return False



def _product_factors(term: sp.Expr) -> dict:
    """Non-numeric factors of a product: {base: positive integer exponent} (others count once)."""
    out: dict = {}
    for f in sp.Mul.make_args(term):
        if f.is_Number:
            continue
        if isinstance(f, sp.Pow) and f.exp.is_Integer and f.exp > 0:
            out[f.base] = out.get(f.base, 0) + int(f.exp)
        else:
            out[f] = out.get(f, 0) + 1
    return out


def _divide_out(term: sp.Expr, base: sp.Expr) -> sp.Expr:
    """``term / base`` for a term that has ``base`` as a factor (one power of it)."""
    fs, done = [], False
    for f in sp.Mul.make_args(term):
        if not done and f == base:
            done = True
            continue
        if not done and isinstance(f, sp.Pow) and f.base == base and f.exp.is_Integer and f.exp > 0:
            done = True
            if f.exp > 1:
                fs.append(sp.Pow(base, f.exp - 1))
            continue
        fs.append(f)
    return sp.Mul(*fs)


def _factor_sum(terms: list) -> sp.Expr:
    """Greedy multivariate Horner: pull out the factor shared by most terms, recursively.

    ``a*x + b*x + c`` becomes ``x*(a + b) + c``; one multiplication saved per extra term.
    Ties are broken by SymPy's canonical sort key, so the result is deterministic."""
    if len(terms) < 2:
        return sp.Add(*terms)
    count: dict = {}
    for t in terms:
        for b in _product_factors(t):
            count[b] = count.get(b, 0) + 1
    best = None
    for b, c in count.items():
        if c < 2:
            continue
        if best is None or c > count[best] or (c == count[best] and sp.default_sort_key(b) < sp.default_sort_key(best)):
            best = b
    if best is None:
        return sp.Add(*terms)
    inner = [t for t in terms if best in _product_factors(t)]
    rest = [t for t in terms if best not in _product_factors(t)]
    q = _factor_sum([_divide_out(t, best) for t in inner])
    return sp.Add(sp.Mul(best, q), _factor_sum(rest) if rest else sp.S.Zero)


def factor_sums(expr: sp.Expr, cache: dict) -> sp.Expr:
    """:func:`_factor_sum` on every sum of ``expr`` (bottom-up, memoised in ``cache``)."""
    if expr in cache:
        return cache[expr]
    if not expr.args:
        return expr
    args = [factor_sums(a, cache) for a in expr.args]
    e = expr.func(*args) if any(n is not o for n, o in zip(args, expr.args)) else expr
    if isinstance(e, sp.Add):
        e = _factor_sum(list(sp.Add.make_args(e)))
    cache[expr] = e
    return e


def _dependency_order(stmts: list, defs: dict, outs: list) -> list:
    """``stmts`` (symbol, expression) in order, each preceded by the CSE temporaries of ``defs`` it
    uses (depth first, deterministic), then the temporaries only the outputs ``outs`` use."""
    emitted: set = set()
    order: list = []

    def emit(sym, expr):
        for dep in sorted(expr.free_symbols, key=sp.default_sort_key):
            if dep in defs and dep not in emitted:
                emit(dep, defs[dep])
        if sym not in emitted:
            emitted.add(sym)
            order.append((sym, expr))

    for sym, e in stmts:
        emit(sym, e)
    for e in outs:
        for dep in sorted(e.free_symbols, key=sp.default_sort_key):
            if dep in defs and dep not in emitted:
                emit(dep, defs[dep])
    return order


def _cse_factored(exprs: list, tmp_gen) -> tuple[list, list]:
    """CSE, then :func:`factor_sums` on every statement, then CSE again over the statements.

    The second pass finds products exposed by the factoring; its new temporaries are merged
    into the statement list in dependency order (depth first, deterministic).  On the USV
    tracking law this removes about a third of the operations of a single CSE pass."""
    # sympy.cse(optimizations="basic"), its preprocessing once per distinct node (dag.py)
    with memoised() as basic:
        rep, red = sp.cse(exprs, symbols=tmp_gen, optimizations=basic, order="canonical")
    cache: dict = {}
    rep = [(s, factor_sums(e, cache)) for s, e in rep]
    red = [factor_sums(e, cache) for e in red]
    with memoised() as basic:
        rep2, red2 = sp.cse([e for _, e in rep] + red, symbols=tmp_gen, optimizations=basic, order="canonical")
    stmts = [(s, e) for (s, _), e in zip(rep, red2[:len(rep)])]
    outs = red2[len(rep):]
    order = _dependency_order(stmts, dict(rep2), outs)
    # renumber the temporaries in statement order (readable, still deterministic)
    ren = {s: sp.Symbol(f"_tmp{i}") for i, (s, _) in enumerate(order)}
    order = [(ren[s], e.xreplace(ren)) for s, e in order]
    return order, [e.xreplace(ren) for e in outs]

def share_spow(replacements: list, reduced: list, tmp_gen) -> tuple[list, list]:
    """Share the power in spow pairs: where ``spow(x, p)`` and ``|x|^(p-1)`` (its derivative
    ``p |x|^(p-1)``, e.g. in the sliding-mode laws' equivalent control, thesis (3.50)-(3.56))
    both occur, ``t = |x|^(p-1)`` becomes a statement of its own and ``spow(x, p) = x t``:
    one ``pow`` (exp and log) instead of two.  Equal for x != 0 (x |x|^(p-1) = sgn(x) |x|^p);
    at x = +-0 it is +-0 for p > 1 (as spow), for p < 1 the pair's ``|x|^(p-1)`` is already
    infinite there.  Every backend prints the same statements, so the float32 mirror stays
    bit-exact with the C."""
    exprs = [e for _, e in replacements] + list(reduced)
    found = []
    for e in exprs:
        for node in sp.preorder_traversal(e):
            if isinstance(node, spow) and node not in found:
                found.append(node)
    pairs = []
    for node in sorted(found, key=sp.default_sort_key):
        x, p = node.args
        pw = sp.Pow(sp.Abs(x), p - 1)
        if any(e.has(pw) for e in exprs):
            pairs.append((node, pw))
    if not pairs:
        return replacements, reduced
    replacements = list(replacements)
    defined = [sym for sym, _ in replacements]
    for node, pw in pairs:
        t = next(tmp_gen)
        deps = [defined.index(s) for s in pw.free_symbols if s in defined]
        pos = max(deps) + 1 if deps else 0
        sub = {pw: t, node: node.args[0] * t}
        replacements = [(sym, e.xreplace(sub)) for sym, e in replacements]
        replacements.insert(pos, (t, pw))
        defined.insert(pos, t)
        reduced = [e.xreplace(sub) for e in reduced]
    return replacements, reduced


def share_reciprocals(replacements: list, reduced: list, tmp_gen) -> tuple[list, list]:
    """One division per denominator: where a base ``b`` is divided by more than once
    (``b^-n``, n a positive integer, e.g. the mass ``m22`` in (3.50)-(3.56) as 1/m22, 1/m22^2
    and 1/m22^3), ``r = 1/b`` is computed once and every ``b^-n`` becomes ``r^n``
    (multiplications: a soft-float division costs about four multiplications on the NXT).
    A statement that is exactly ``1/b`` keeps its name.  Same values up to rounding, and the
    same where ``b = 0`` (infinite either way); a guarded denominator stays guarded."""
    exprs = [e for _, e in replacements] + list(reduced)
    uses: dict = {}
    order: list = []
    for e in exprs:
        for node in sp.preorder_traversal(e):
            if isinstance(node, sp.Pow) and node.exp.is_Integer and node.exp < 0 and not node.base.is_Number:
                if node.base not in uses:
                    uses[node.base] = 0
                    order.append(node.base)
                uses[node.base] += 1
    bases = sorted((b for b in order if uses[b] >= 2), key=sp.default_sort_key)
    if not bases:
        return replacements, reduced
    replacements = list(replacements)
    for b in bases:
        inv = sp.Pow(b, -1)
        own = [sym for sym, e in replacements if e == inv]
        r = own[0] if own else next(tmp_gen)

        def rep(node, r=r, b=b):
            return sp.Pow(r, -node.exp)

        def is_inv_pow(node, b=b):
            return isinstance(node, sp.Pow) and node.base == b and node.exp.is_Integer and node.exp < 0

        # r goes right after the statements b depends on (before its first use)
        replacements = [(sym, e.replace(is_inv_pow, rep)) for sym, e in replacements if sym != r]
        reduced = [e.replace(is_inv_pow, rep) for e in reduced]
        defined = [sym for sym, _ in replacements]
        deps = [defined.index(x) for x in b.free_symbols if x in defined]
        pos = max(deps) + 1 if deps else 0
        replacements.insert(pos, (r, inv))
    return replacements, reduced


#: sums are compared in expanded form only up to this many operations (time bound)
EXPAND_MAX_OPS = 80


def share_expanded(replacements: list, reduced: list) -> tuple[list, list]:
    """Sums equal up to expansion: a sum whose expansion in the inputs equals, or is the
    negative of, that of an earlier sum statement ``t`` becomes ``t`` (``-t``).  The derivation
    writes the same rotated tracking error (3.50) once factored and once expanded, e.g.
    ``c (kr (x - xt) - xt') + s (...)`` and ``c xt' + s yt' + kr c xt + ... - kr s y``; CSE
    sees different trees.  sin/cos/abs/... are atoms of the expansion.  Exact identities only
    (``expand`` is an identity; nothing is divided), so values and singular sets are unchanged
    up to rounding.  Sums larger than ``EXPAND_MAX_OPS`` operations are not compared."""
    full: dict = {}
    avail: dict = {}
    cache: dict = {}

    size: dict = {}  # statement -> operations of its expression in the inputs

    def canon(e):
        if e in cache:
            return cache[e]
        k = None
        # a lower bound of the substituted size first (each temporary counted once): the
        # large sums are skipped without building them
        if sp.count_ops(e) + sum(size.get(d, 0) for d in e.free_symbols) <= EXPAND_MAX_OPS:
            fe = e.xreplace(full)
            if sp.count_ops(fe) <= EXPAND_MAX_OPS:
                k = sp.expand(fe, power_base=False, power_exp=False, log=False, multinomial=True)
        cache[e] = k = (k if k != 0 else None)
        return k

    seen: dict = {}  # expansion -> the first sum written with it (made the same tree for CSE)

    def visit(e, top=False):
        if isinstance(e, sp.Add) and not top:
            k = canon(e)
            if k is not None:
                if k in avail:
                    return avail[k]
                if -k in avail:
                    return -avail[-k]
                if k in seen:
                    return seen[k]
        if not e.args:
            return e
        args = [visit(a) for a in e.args]
        e2 = e.func(*args) if any(a is not b for a, b in zip(args, e.args)) else e
        if isinstance(e2, sp.Add) and not top:
            k = canon(e)
            if k is not None and k not in seen:
                seen[k] = e2
        return e2

    out = []
    for sym, e in replacements:
        e2 = visit(e, top=True)
        out.append((sym, e2))
        full[sym] = e2.xreplace(full)
        size[sym] = sp.count_ops(e2) + sum(size.get(d, 0) for d in e2.free_symbols)
        if isinstance(e2, sp.Add):
            k = canon(e2)
            if k is not None and k not in avail and -k not in avail:
                avail[k] = sym
    return out, [visit(e) for e in reduced]


def recse(replacements: list, reduced: list, tmp_gen) -> tuple[list, list]:
    """A last CSE over the statements after the sharing passes: a temporary that is only a
    negation (``t = -u``) is written as ``-u`` where it is used, so that ``c (-u)`` and ``c u``
    become one product; sums made identical by :func:`share_expanded` become one temporary.
    New temporaries go right before their first use (depth first, deterministic)."""
    sub: dict = {}
    kept = []
    for sym, e in replacements:
        e = e.xreplace(sub)
        if isinstance(e, sp.Mul) and len(e.args) == 2 and e.args[0] == -1 and not isinstance(e.args[1], guard):
            sub[sym] = e
            continue
        kept.append((sym, e))
    reduced = [e.xreplace(sub) for e in reduced]
    rep, red = sp.cse([e for _, e in kept] + reduced, symbols=tmp_gen, optimizations="basic", order="canonical")
    outs = red[len(kept):]
    stmts = [(sym, e) for (sym, _), e in zip(kept, red[:len(kept)])]
    return _dependency_order(stmts, dict(rep), outs), outs


def drop_unused(replacements: list, reduced: list) -> list:
    """The statements some output still depends on (after the sharing passes), in order."""
    need = set()
    for e in reduced:
        need |= e.free_symbols
    keep = []
    for sym, e in reversed(replacements):
        if sym in need:
            keep.append((sym, e))
            need |= e.free_symbols
    return keep[::-1]


def share_sincos(replacements: list, reduced: list, tmp_gen) -> tuple[list, list]:
    """``sin(a)`` and ``cos(a)`` of the same argument (the heading in the rotations (3.1),
    (3.50)) become two adjacent statements ``s = sin(a)``, ``c = cos(a)``, placed right after
    the statements ``a`` depends on; the C backend and its mirror print such a pair as one
    ``nh_sincosf`` call (one argument reduction and both polynomials, bit-identical to the two
    calls).  An existing statement that is exactly ``sin(a)`` or ``cos(a)`` keeps its name."""
    exprs = [e for _, e in replacements] + list(reduced)
    sins, coss = [], []
    for e in exprs:
        for node in sp.preorder_traversal(e):
            if isinstance(node, sp.sin) and node.args[0] not in sins:
                sins.append(node.args[0])
            elif isinstance(node, sp.cos) and node.args[0] not in coss:
                coss.append(node.args[0])
    args = sorted((a for a in sins if a in coss), key=sp.default_sort_key)
    if not args:
        return replacements, reduced
    replacements = list(replacements)
    for a in args:
        pair = (sp.sin(a), sp.cos(a))
        syms = []
        for f in pair:
            own = [sym for sym, e in replacements if e == f]
            syms.append(own[0] if own else next(tmp_gen))
        replacements = [(sym, e) for sym, e in replacements if sym not in syms]
        sub = {pair[0]: syms[0], pair[1]: syms[1]}
        replacements = [(sym, e.xreplace(sub)) for sym, e in replacements]
        reduced = [e.xreplace(sub) for e in reduced]
        defined = [sym for sym, _ in replacements]
        deps = [defined.index(x) for x in a.free_symbols if x in defined]
        pos = max(deps) + 1 if deps else 0
        replacements[pos:pos] = [(syms[0], pair[0]), (syms[1], pair[1])]
    return replacements, reduced


def sincos_pair(statements, k: int) -> bool:
    """Whether statements k and k+1 are ``sin(a)``, ``cos(a)`` of one argument (one sincos)."""
    if k + 1 >= len(statements):
        return False
    s, c = statements[k], statements[k + 1]
    return (not s.is_guard and not c.is_guard and isinstance(s.expr, sp.sin) and isinstance(c.expr, sp.cos)
            and s.expr.args[0] == c.expr.args[0])


def flatten(spec: FunctionSpec) -> FlatFunction:
    """CSE and guard extraction for one function; the only place expressions are optimised."""
    names = input_names(spec)
    for o in spec.outputs:
        for e in o.exprs:
            free = sorted(dag.free_symbols(e) - set(spec.input_symbols), key=sp.default_sort_key)
            if free:
                raise ValueError(
                    f"function {spec.name}: output {o.name} uses symbols that are not inputs: "
                    + ", ".join(str(s) for s in free)
                )
    exprs = [_prepare(e) for o in spec.outputs for e in o.exprs]
    tmp_gen = sp.numbered_symbols("_tmpc", start=0)
    replacements, reduced = _cse_factored(exprs, tmp_gen)
    tmp_gen = sp.numbered_symbols("_tmp", start=len(replacements))
    replacements, reduced = share_spow(replacements, reduced, tmp_gen)
    replacements, reduced = share_sincos(replacements, reduced, tmp_gen)
    replacements, reduced = share_reciprocals(replacements, reduced, tmp_gen)
    replacements, reduced = share_expanded(replacements, reduced)
    replacements, reduced = recse(replacements, reduced, tmp_gen)
    replacements = drop_unused(replacements, reduced)

    statements: list[Statement] = []
    guard_syms: dict = {}
    base_syms: dict = {}
    counter = [0]

    def extract(e: sp.Expr) -> sp.Expr:
        """Post-order: every guard(...) node becomes a guard statement of its own."""
        if not e.args:
            return e
        new_args = [extract(a) for a in e.args]
        if any(na is not a for na, a in zip(new_args, e.args)):
            e = e.func(*new_args, evaluate=False) if isinstance(e, (sp.Add, sp.Mul, sp.Pow)) else e.func(*new_args)
        if isinstance(e, sp.Pow) and not isinstance(e.base, sp.Symbol) and _repeats_base(e.exp):
            # z**n prints as z*z*...: give a compound base a name of its own first
            base = e.base
            if base not in base_syms:
                t = next(tmp_gen)
                base_syms[base] = t
                statements.append(Statement(t, base))
            e = sp.Pow(base_syms[base], e.exp, evaluate=False)
        if isinstance(e, guard):
            if e in guard_syms:
                return guard_syms[e]
            g = sp.Symbol(f"_g{counter[0]}", real=True)
            counter[0] += 1
            guard_syms[e] = g
            statements.append(Statement(g, e, True))
            return g
        return e

    for sym, e in replacements:
        e2 = extract(e)
        if isinstance(e2, sp.Symbol) and e2 in guard_syms.values():
            # the whole temporary was a guard: keep its name pointing at the guard value
            statements.append(Statement(sym, e2))
        else:
            statements.append(Statement(sym, e2))
    flat_exprs = [extract(e) for e in reduced]

    outputs = []
    i = 0
    for o in spec.outputs:
        n = len(o.exprs)
        outputs.append(FlatOutput(o, tuple(flat_exprs[i:i + n]), fallback_values(o)))
        i += n
    return FlatFunction(spec, tuple(statements), tuple(outputs), names)


#: spec_guards results of the last functions rendered: id(spec) -> (spec, guards)
_SPEC_GUARDS: dict = {}


def spec_guards(spec: FunctionSpec) -> list:
    """The guards of a function as written in its spec (for documentation): ``guards_in`` of
    each output in turn, each distinct node visited once; remembered for the last few specs
    (every backend and the manifest ask for them)."""
    hit = _SPEC_GUARDS.get(id(spec))
    if hit is not None and hit[0] is spec:
        return list(hit[1])
    found = []
    for o in spec.outputs:
        for e in o.exprs:
            for g in sorted(dag.atoms(e, guard), key=sp.default_sort_key):
                if g not in found:
                    found.append(g)
    if len(_SPEC_GUARDS) >= 64:
        _SPEC_GUARDS.clear()
    _SPEC_GUARDS[id(spec)] = (spec, tuple(found))
    return found
