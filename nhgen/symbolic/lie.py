"""Lie derivatives, Lie brackets, accessibility and Brockett's condition.

Convention (stated once, tested in ``tests/test_lie.py``)::

    [f, g] = (dg/dx) f - (df/dx) g

the convention of Murray, Li & Sastry (1994) and of the thesis (3.19).  With it
the unicycle ``g1 = (cos th, sin th, 0)``, ``g2 = (0, 0, 1)`` has
``[g1, g2] = (sin th, -cos th, 0)``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import sympy as sp

from .dynamics import ControlAffineSystem


def lie_derivative(h: sp.Expr, f: sp.Matrix, x) -> sp.Expr:
    """L_f h = (dh/dx) f."""
    x = sp.Matrix(x)
    return (sp.Matrix([h]).jacobian(x) * f)[0]


def lie_bracket(f: sp.Matrix, g: sp.Matrix, x) -> sp.Matrix:
    """[f, g] = (dg/dx) f - (df/dx) g."""
    x = sp.Matrix(x)
    return (g.jacobian(x) * f - f.jacobian(x) * g).applyfunc(sp.simplify)


@dataclass(frozen=True)
class Bracket:
    """A vector field with its bracket expression, e.g. ``[g2,[F,g1]]``."""

    label: str
    depth: int          # number of letters in the word
    field: sp.Matrix


@dataclass
class AccessibilityResult:
    system: str
    state_dimension: int
    bracket_depth: int
    rank: int                       # generic rank of the accessibility distribution
    basis: list[Bracket]            # fields spanning it (chosen as simply as possible)
    determinant: sp.Expr | None     # of the basis, when it is square
    rank_drop: list[sp.Expr] = field(default_factory=list)   # factors whose zero set drops the rank
    undefined: list[sp.Expr] = field(default_factory=list)   # denominator factors: fields undefined there
    evaluated: int = 0              # number of bracket fields computed

    @property
    def accessible(self) -> bool:
        return self.rank == self.state_dimension


def _is_zero(v: sp.Matrix) -> bool:
    return all(sp.simplify(e) == 0 for e in v)


def _generic_rank(columns: list[sp.Matrix], symbols, seed=7) -> int:
    """Generic rank: the rank at random rational points (exact arithmetic).

    A rank found at any point is a lower bound for the generic rank; several
    points make the chance of landing in the rank-drop set negligible.
    """
    if not columns:
        return 0
    import random

    rng = random.Random(seed)
    M = sp.Matrix.hstack(*columns)
    best = 0
    syms = sorted(M.free_symbols | set(symbols), key=sp.default_sort_key)
    for _ in range(3):
        point = {s: sp.Rational(rng.randint(-97, 97), rng.randint(11, 53)) or sp.Rational(1, 3) for s in syms}
        try:
            best = max(best, M.subs(point).rank())
        except (ZeroDivisionError, TypeError):
            continue
        if best == min(M.shape):
            break
    return best


def strong_accessibility_fields(system: ControlAffineSystem, depth: int) -> list[Bracket]:
    """All brackets of the strong accessibility distribution up to ``depth`` letters.

    Level 1 holds the input fields g_i; level k+1 brackets every field of level k
    with the drift F and with each g_j, on the left: [X, Y] with X in {F, g_j}.
    (The drift alone is not included: strong accessibility, as in (3.19).)
    """
    x = system.states
    letters = [("F", system.drift)] + [(f"g{i + 1}", g) for i, g in enumerate(system.fields)]
    level = [Bracket(f"g{i + 1}", 1, g) for i, g in enumerate(system.fields)]
    out = list(level)
    seen = {tuple(b.field) for b in out}

    def add(label, d, X, Y, into):
        v = lie_bracket(X, Y, x)
        if _is_zero(v) or tuple(v) in seen or tuple(-v) in seen:
            return
        seen.add(tuple(v))
        into.append(Bracket(label, d, v))

    for d in range(2, depth + 1):
        nxt: list[Bracket] = []
        for b in level:
            for name, X in letters:
                add(f"[{name},{b.label}]", d, X, b.field, nxt)
        # brackets of two fields that are themselves brackets, e.g. [[F,g2],[F,g1]] (depth 4);
        # a bracket with a single letter is already among the left brackets above
        for b1, b2 in itertools.combinations(out, 2):
            if b1.depth + b2.depth == d and b1.depth > 1 and b2.depth > 1:
                add(f"[{b2.label},{b1.label}]", d, b2.field, b1.field, nxt)
        out.extend(nxt)
        level = nxt
    return out


def _complexity(b: Bracket):
    # Constant fields first, then the simplest: a basis of simple fields has a
    # determinant with the smallest zero set (e.g. the constant +-mr of (3.19)).
    nsyms = len(set().union(*(sp.sympify(e).free_symbols for e in b.field)))
    return (nsyms, sum(sp.count_ops(e) for e in b.field), b.depth)


def accessibility(system: ControlAffineSystem, depth: int) -> AccessibilityResult:
    """Generic rank of the strong accessibility distribution up to ``depth``, with a basis."""
    fields = strong_accessibility_fields(system, depth)
    candidates = sorted(enumerate(fields), key=lambda ib: (_complexity(ib[1]), ib[0]))
    basis: list[Bracket] = []
    n = system.dimension
    for _, b in candidates:
        if len(basis) == n:
            break
        if _generic_rank([c.field for c in basis] + [b.field], system.states) > len(basis):
            basis.append(b)
    # Present the basis in the order the fields were generated (by depth).
    order = {id(b): i for i, b in enumerate(fields)}
    basis.sort(key=lambda b: order[id(b)])
    det = None
    drop: list[sp.Expr] = []
    undefined: list[sp.Expr] = []
    if len(basis) == n:
        det = sp.factor(sp.simplify(sp.Matrix.hstack(*[b.field for b in basis]).det()))
        drop = rank_drop_factors(det, system.states)
        undefined = undefined_factors(det, system.states)
    return AccessibilityResult(system.name, n, depth, len(basis), basis, det, drop, undefined, len(fields))


def rank_drop_factors(det: sp.Expr, states) -> list[sp.Expr]:
    """Factors of the determinant that depend on the state: the rank may drop where they vanish."""
    states = set(states)
    num, _ = sp.fraction(sp.factor(sp.together(det)))
    return _state_factors(num, states)


def undefined_factors(det: sp.Expr, states) -> list[sp.Expr]:
    """Factors of the determinant's denominator: where they vanish the fields themselves are undefined."""
    _, den = sp.fraction(sp.factor(sp.together(det)))
    return _state_factors(den, set(states))


def _state_factors(expr, states) -> list[sp.Expr]:
    factors = []
    for f in sp.Mul.make_args(expr):
        base = f.base if f.is_Pow and f.exp.is_positive else f
        if base.free_symbols & states and base not in factors:
            factors.append(base)
    return sorted(factors, key=sp.default_sort_key)


# -- Brockett's necessary condition ------------------------------------------------

@dataclass
class BrockettResult:
    holds: bool | None          # None: inconclusive
    reason: str
    direction: tuple | None = None   # a direction eps*w not in the image near the equilibrium


def brockett(system: ControlAffineSystem, equilibrium: dict) -> BrockettResult:
    """Brockett's (1983) necessary condition for smooth/continuous stabilisation.

    The map (x, u) -> f(x, u) must be onto a neighbourhood of 0.  If its Jacobian
    at the equilibrium has full rank n the condition holds (implicit function
    theorem).  Otherwise a certificate of failure is sought: for each unit
    direction w, the equations f(x, u) = eps w (trigonometric functions replaced
    by c, s with c^2 + s^2 = 1) are reduced to a Groebner basis; an element
    eps * q(x, u) with q nonzero at the equilibrium shows that no (x, u) near
    the equilibrium reaches eps w for small eps != 0.
    """
    x, u = system.states, system.inputs
    rhs = system.rhs()
    eq = {sp.Symbol(str(k), real=True) if isinstance(k, str) else k: v for k, v in equilibrium.items()}
    sub = {}
    for s in (*x, *u):
        for k, v in eq.items():
            if str(k) == str(s):
                sub[s] = sp.nsimplify(v)
    missing = [s for s in (*x, *u) if s not in sub]
    if missing:
        raise ValueError(f"equilibrium misses {', '.join(map(str, missing))}")
    f0 = rhs.subs(sub).applyfunc(sp.simplify)
    if any(e != 0 for e in f0):
        return BrockettResult(None, "the given point is not an equilibrium: f(x0, u0) != 0")
    J = rhs.jacobian(sp.Matrix([*x, *u])).subs(sub)
    n = len(x)
    if J.rank() == n:
        return BrockettResult(True, "the Jacobian of (x, u) -> f(x, u) at the equilibrium has full rank")

    eps = sp.Symbol("eps", real=True)
    # Replace trigonometric functions of single symbols by (c, s) pairs.
    trig_args = sorted({a.args[0] for a in rhs.atoms(sp.sin, sp.cos, sp.tan)}, key=sp.default_sort_key)
    repl, extra, point = {}, [], dict(sub)
    for i, arg in enumerate(trig_args):
        c, s = sp.symbols(f"_c{i} _s{i}", real=True)
        repl[sp.cos(arg)] = c
        repl[sp.sin(arg)] = s
        repl[sp.tan(arg)] = s / c
        extra.append(c ** 2 + s ** 2 - 1)
        point[c] = sp.cos(arg.subs(sub))
        point[s] = sp.sin(arg.subs(sub))
    poly_rhs = [sp.together(e.xreplace(repl)) for e in rhs]
    gens = [*x, *u, *[sym for k in repl.values() for sym in k.free_symbols if sym.name.startswith("_")]]
    gens = sorted(set(gens), key=sp.default_sort_key) + [eps]
    for i in range(n):
        w = [0] * n
        w[i] = 1
        eqs = [sp.numer(e) - eps * w[j] * sp.denom(e) for j, e in enumerate(poly_rhs)] + extra
        try:
            G = sp.groebner(eqs, *gens, order="lex")
        except Exception:  # noqa: BLE001 - SymPy raises many types on non-polynomial input
            continue
        for g in G.exprs:
            q, r = sp.div(g, eps, *gens)
            if r != 0 or q == 0:
                continue
            # strip further powers of eps
            while True:
                q2, r2 = sp.div(q, eps, *gens)
                if r2 != 0 or q2 == 0:
                    break
                q = q2
            val = sp.simplify(q.subs(point).subs(eps, 0))
            if val.is_number and val != 0:
                q = q.xreplace({v: k for k, v in repl.items() if not isinstance(k, sp.tan)})
                return BrockettResult(False, f"f(x, u) = eps*e{i + 1} has no solution near the equilibrium "
                                             f"for eps != 0 (certificate: eps*({q}) is in the ideal)",
                                      tuple(w))
    return BrockettResult(None, "Jacobian rank deficient at the equilibrium; no certificate of failure found")
