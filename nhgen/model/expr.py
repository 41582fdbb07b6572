"""Safe expression parsing for model files.

Expressions in model and controller files are parsed with Python's ``ast``
module and turned into SymPy objects node by node.  Only arithmetic, numbers,
declared names and a fixed list of functions are accepted: nothing is passed
to ``eval``, and an unknown name is an error naming the file and key.

Every expression is bounded before SymPy sees it (the limits below, documented
in ``docs/models.md``, "Limits and bad input"): its length, its size in tokens,
its nesting depth and its depth of nested function calls are checked on the
text and on the syntax tree; every numeric literal and every constant
subexpression must be a finite real number of bounded magnitude; powers have
bounded integer exponents.
"""
from __future__ import annotations

import ast
import io
import math
import tokenize
import unicodedata
from typing import Mapping

import sympy as sp

from ..errors import ModelError
from ..spec.functions import sat, spow

#: Functions a model expression may call.
FUNCTIONS = {
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "atan": sp.atan, "atan2": sp.atan2,
    "asin": sp.asin, "acos": sp.acos, "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh,
    "sqrt": sp.sqrt, "exp": sp.exp, "log": sp.log, "abs": sp.Abs, "Abs": sp.Abs,
    "sign": sp.sign, "sgn": sp.sign, "sat": sat, "spow": spow, "min": sp.Min, "max": sp.Max,
}
CONSTANTS = {"pi": sp.pi, "E": sp.E}

# Limits that keep a hostile or mistyped file from hanging or crashing the parser
# and the symbolic steps after it.  The shipped models use at most 22 tokens,
# depth 8 and one level of calls per expression.
#: largest integer exponent of a power, after SymPy folds ``(a**m)**n`` into ``a**(m*n)``
MAX_EXPONENT = 64
#: characters in one expression
MAX_LENGTH = 10_000
#: tokens (names, numbers, operators, brackets) in one expression
MAX_TOKENS = 1_000
#: nesting depth of the syntax tree; a chain ``a + b - c + ...`` or ``a*b/c*...`` is one level
MAX_DEPTH = 32
#: function calls nested inside function calls, ``sin(cos(x))`` is 2 (SymPy's simplification
#: time grows exponentially with it)
MAX_CALL_DEPTH = 8
#: characters in one numeric literal
MAX_LITERAL = 40
#: magnitude of any numeric literal or constant subexpression (float32 overflows at 3.4e38)
MAX_MAGNITUDE = 1e30
#: height of the SymPy tree once the definitions it names are substituted (SymPy spells
#: ``a - b`` and ``a/b`` with one more level than the syntax tree)
MAX_TREE_HEIGHT = 2 * MAX_DEPTH
#: nodes of the SymPy tree once the definitions it names are substituted, counted as a tree
#: (a definition used twice counts twice); ``d2 = "d1*(d1 + 1)"`` repeated doubles it
MAX_TREE_NODES = 20_000
#: terms the expression would have if fully expanded, an upper bound from its powers and
#: products of sums: ``(a + b + c + d)**64`` has 47,905 and makes every derivation crawl
MAX_EXPANDED_TERMS = 10_000

_BINOPS = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a ** b,
}
# Left-associative chains counted as one level of nesting.
_FAMILY = {ast.Add: "sum", ast.Sub: "sum", ast.Mult: "product", ast.Div: "product"}


def _check_magnitude(value, what: str) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{what} {value!r} is not finite")
    if abs(value) > MAX_MAGNITUDE:
        raise ValueError(f"{what} {value!r} is larger in magnitude than {MAX_MAGNITUDE:g}")


def _number(value):
    if isinstance(value, bool):
        raise TypeError("booleans are not numbers")
    if isinstance(value, int):
        if abs(value) > MAX_MAGNITUDE:
            shown = value if abs(value) < 10 ** 40 else f"of about 1e{int(math.log10(abs(value)))}"
            raise ValueError(f"constant {shown} is larger in magnitude than {MAX_MAGNITUDE:g}")
        return sp.Integer(value)
    if isinstance(value, float):
        _check_magnitude(value, "constant")
        # Keep exact rationals for short decimals so derivations stay exact (0.5 -> 1/2).
        return sp.nsimplify(value, rational=True) if len(repr(value)) <= 12 else sp.Float(value)
    raise TypeError(f"unsupported constant {value!r}")


def _short(text: str, n: int = 60) -> str:
    return repr(text) if len(text) <= n else repr(text[:n]) + "..."


def _scan(text: str, file, key) -> None:
    """Checks on the text and its tokens, before ``ast.parse``: size, literals, bracket depth."""
    shown = _short(text)
    if unicodedata.normalize("NFKC", text) != text:
        bad = sorted({c for c in text if unicodedata.normalize("NFKC", c) != c})
        raise ModelError(file, key, f"characters {''.join(bad)!r} change under Unicode NFKC "
                                    f"normalisation (Python would read another name) in {shown}")
    count, depth = 0, 0
    try:
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type in (tokenize.NEWLINE, tokenize.NL, tokenize.ENDMARKER, tokenize.INDENT,
                            tokenize.DEDENT, tokenize.COMMENT):
                continue
            count += 1
            if count > MAX_TOKENS:
                raise ModelError(file, key, f"expression has more than {MAX_TOKENS} tokens in {shown}")
            if tok.type == tokenize.NUMBER and len(tok.string) > MAX_LITERAL:
                raise ModelError(file, key, f"numeric literal of {len(tok.string)} characters "
                                            f"(at most {MAX_LITERAL}) in {shown}")
            if tok.string in "([{" and tok.type == tokenize.OP:
                depth += 1
                if depth > MAX_DEPTH:
                    raise ModelError(file, key, f"brackets nested deeper than {MAX_DEPTH} in {shown}")
            elif tok.string in ")]}" and tok.type == tokenize.OP:
                depth -= 1
    except (tokenize.TokenError, SyntaxError) as exc:
        msg = exc.args[0] if exc.args else "bad token"
        raise ModelError(file, key, f"expression does not parse: {shown} ({msg})") from None


def _check_tree(tree: ast.AST, file, key, shown: str) -> None:
    """Nesting depth (chains flattened) and call depth, walked without recursion."""
    stack = [(tree, 0, 0, None)]
    while stack:
        node, depth, calls, family = stack.pop()
        if isinstance(node, ast.BinOp) and _FAMILY.get(type(node.op)) is not None \
                and _FAMILY[type(node.op)] == family:
            here = depth                       # continues the parent's chain
        else:
            here = depth + 1
        if here > MAX_DEPTH:
            raise ModelError(file, key, f"expression nested deeper than {MAX_DEPTH} levels in {shown}")
        if isinstance(node, ast.Call):
            calls += 1
            if calls > MAX_CALL_DEPTH:
                raise ModelError(file, key, f"function calls nested deeper than {MAX_CALL_DEPTH} in {shown}")
        fam = _FAMILY.get(type(node.op)) if isinstance(node, ast.BinOp) else None
        for child in ast.iter_child_nodes(node):
            # only the left operand continues a left-associative chain
            chain = fam if isinstance(node, ast.BinOp) and child is node.left else None
            stack.append((child, here, calls, chain))


def _check_constant(value: sp.Expr, file, key, shown: str) -> None:
    """A constant subexpression must be a finite real number of bounded magnitude."""
    if value.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
        raise ModelError(file, key, f"expression is not finite (division by zero?): {shown}")
    if value.is_Rational:
        if abs(value) > MAX_MAGNITUDE:
            raise ModelError(file, key, f"constant larger in magnitude than {MAX_MAGNITUDE:g} in {shown}")
        return
    num = value.evalf(15)
    re, im = num.as_real_imag()
    if not (re.is_Number and im.is_Number):
        raise ModelError(file, key, f"constant {sp.sstr(value)[:40]} cannot be evaluated in {shown}")
    if im != 0:
        raise ModelError(file, key, f"complex constant {sp.sstr(value)[:40]} = {sp.sstr(num)[:40]} "
                                    f"(only real values are allowed) in {shown}")
    if not re.is_finite or abs(re) > MAX_MAGNITUDE:
        raise ModelError(file, key, f"constant larger in magnitude than {MAX_MAGNITUDE:g} in {shown}")


def _post_order(expr):
    """Distinct subexpressions of ``expr``, children before parents, without recursion.

    SymPy shares equal subtrees, so this visits each once even when the tree, written
    out, is exponentially larger."""
    seen, order, stack = set(), [], [(expr, False)]
    while stack:
        e, ready = stack.pop()
        if ready:
            order.append(e)
            continue
        if e in seen:
            continue
        seen.add(e)
        stack.append((e, True))
        stack.extend((a, False) for a in e.args if a not in seen)
    return order


def _sizes(expr) -> tuple[int, int, int, int]:
    """(tree nodes, upper bound on the terms of the full expansion, tree height, depth of
    nested function calls) of the SymPy tree, definitions substituted; the first two capped.

    The term bound is the smaller of two: sums add and products multiply the bounds of
    their parts, a power ``b**n`` has at most C(n + k - 1, k - 1) terms for ``k`` terms of
    ``b``; and a polynomial of degree ``d`` in ``v`` generators (symbols, and function
    calls or other powers taken whole) has at most C(d + v, v) monomials."""
    nodes, terms, degree, gens, height, calls = {}, {}, {}, {}, {}, {}
    cap_n, cap_t = MAX_TREE_NODES + 1, MAX_EXPANDED_TERMS + 1
    for e in _post_order(expr):
        nodes[e] = min(cap_n, 1 + sum(nodes[a] for a in e.args))
        height[e] = 1 + max((height[a] for a in e.args), default=0)
        calls[e] = isinstance(e, sp.Function) + max((calls[a] for a in e.args), default=0)
        if e.is_Symbol:
            t, d, g = 1, 1, frozenset([e])
        elif e.is_number:
            t, d, g = 1, 0, frozenset()
        elif e.is_Add:
            t = sum(terms[a] for a in e.args)
            d = max(degree[a] for a in e.args)
            g = frozenset().union(*(gens[a] for a in e.args))
        elif e.is_Mul:
            t = 1
            for a in e.args:
                t = min(cap_t, t * terms[a])
            d = sum(degree[a] for a in e.args)
            g = frozenset().union(*(gens[a] for a in e.args))
        elif e.is_Pow and e.exp.is_Integer and e.exp > 0:
            k, n = terms[e.base], int(e.exp)            # monomials of degree n in k terms
            t = math.comb(n + k - 1, k - 1) if k < cap_t else cap_t
            d, g = n * degree[e.base], gens[e.base]
        else:                                           # sin(x), sqrt(x), 1/x: one generator
            t, d, g = 1, 1, frozenset([e])
        d = min(d, cap_t)
        terms[e] = min(cap_t, t, math.comb(d + len(g), len(g)) if len(g) < 64 else cap_t)
        degree[e], gens[e] = d, g
    return nodes[expr], terms[expr], height[expr], calls[expr]


def _check_size(expr, file, key, shown: str) -> None:
    nodes, terms, height, calls = _sizes(expr)
    if calls > MAX_CALL_DEPTH:
        raise ModelError(file, key, f"function calls nested deeper than {MAX_CALL_DEPTH} once its definitions "
                                    f"are substituted, in {shown}")
    if height > MAX_TREE_HEIGHT:
        raise ModelError(file, key, f"expression nested deeper than {MAX_TREE_HEIGHT} levels once its definitions "
                                    f"are substituted, in {shown}")
    if nodes > MAX_TREE_NODES:
        raise ModelError(file, key, f"expression has more than {MAX_TREE_NODES} nodes once its definitions "
                                    f"are substituted, in {shown}")
    if terms > MAX_EXPANDED_TERMS:
        raise ModelError(file, key, f"expression would expand to more than {MAX_EXPANDED_TERMS} terms "
                                    f"(a power or product of sums), in {shown}")


def _check_exponent(exponent: sp.Expr, file, key, shown: str) -> None:
    if exponent.is_Number and abs(exponent) > MAX_EXPONENT:
        raise ModelError(file, key, f"exponent {exponent} is too large (at most {MAX_EXPONENT}) in {shown}")


def parse_expr(text, names: Mapping[str, sp.Expr], file, key: str) -> sp.Expr:
    """Parse ``text`` into a SymPy expression over ``names``; errors name ``file`` and ``key``."""
    if isinstance(text, bool) or not isinstance(text, (str, int, float)):
        raise ModelError(file, key, f"expected an expression string, got {type(text).__name__}")
    if not isinstance(text, str):
        try:
            return _number(text)
        except ValueError as exc:
            raise ModelError(file, key, str(exc)) from None
    if len(text) > MAX_LENGTH:
        raise ModelError(file, key, f"expression longer than {MAX_LENGTH} characters")
    shown = _short(text)
    if "^" in text:
        raise ModelError(file, key, "'^' is not a power here; write '**'")
    _scan(text, file, key)
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ModelError(file, key, f"expression does not parse: {shown} ({exc.msg})") from None
    except (RecursionError, MemoryError, ValueError):
        raise ModelError(file, key, f"expression too large or too deeply nested to parse: {shown}") from None
    _check_tree(tree, file, key, shown)

    def checked(value):
        if value.is_number:
            _check_constant(value, file, key, shown)
        return value

    def build(node):
        if isinstance(node, ast.Expression):
            return build(node.body)
        if isinstance(node, ast.Constant):
            try:
                return checked(_number(node.value))
            except (TypeError, ValueError) as exc:
                raise ModelError(file, key, f"{exc} in {shown}") from None
        if isinstance(node, ast.Name):
            if node.id in names:
                return names[node.id]
            if node.id in CONSTANTS:
                return CONSTANTS[node.id]
            if node.id in FUNCTIONS:
                raise ModelError(file, key, f"function {node.id!r} used without arguments in {shown}")
            raise ModelError(file, key, f"undefined symbol {node.id!r} in {shown}")
        if isinstance(node, ast.BinOp) and type(node.op) in _FAMILY:
            # A left-associative chain a + b - c ... is built iteratively, left to right,
            # with the same binary operations as the nested form.
            family, chain = _FAMILY[type(node.op)], []
            while isinstance(node, ast.BinOp) and _FAMILY.get(type(node.op)) == family:
                chain.append((node.op, node.right))
                node = node.left
            acc = build(node)
            for op, right in reversed(chain):
                acc = checked(_BINOPS[type(op)](acc, build(right)))
            return acc
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            left, right = build(node.left), build(node.right)
            if isinstance(node.op, ast.Pow):
                _check_exponent(right, file, key, shown)
            return checked(_BINOPS[type(node.op)](left, right))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = build(node.operand)
            return checked(-v) if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                fname = node.func.id if isinstance(node.func, ast.Name) else type(node.func).__name__
                raise ModelError(file, key, f"unknown function {fname!r} in {shown}")
            if node.keywords:
                raise ModelError(file, key, f"keyword arguments are not allowed in {shown}")
            args = [build(a) for a in node.args]
            if node.func.id == "spow" and len(args) == 2:
                _check_exponent(args[1], file, key, shown)
            try:
                return checked(FUNCTIONS[node.func.id](*args))
            except (TypeError, ValueError) as exc:
                raise ModelError(file, key, f"bad call to {node.func.id} in {shown}: {exc}") from None
        raise ModelError(file, key, f"unsupported syntax {type(node).__name__} in {shown}")

    try:
        expr = build(tree)
    except (ArithmeticError, RecursionError, MemoryError) as exc:
        raise ModelError(file, key, f"expression cannot be built ({type(exc).__name__}) in {shown}") from None
    # Each distinct subexpression once: a definition used twice is not walked twice.
    parts = _post_order(expr)
    if any(e in (sp.zoo, sp.oo, -sp.oo, sp.nan) for e in parts):
        raise ModelError(file, key, f"expression is not finite (division by zero?): {shown}")
    for e in parts:
        if e.is_Pow:
            _check_exponent(e.exp, file, key, shown)
        elif e.is_Number and abs(e) > MAX_MAGNITUDE:   # coefficients SymPy folded: (3*x)**64 = 3**64*x**64
            raise ModelError(file, key, f"constant larger in magnitude than {MAX_MAGNITUDE:g} "
                                        f"(after folding) in {shown}")
    _check_size(expr, file, key, shown)
    return expr
