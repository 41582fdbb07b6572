"""Safe expression parsing for model files.

Expressions in model and controller files are parsed with Python's ``ast``
module and turned into SymPy objects node by node.  Only arithmetic, numbers,
declared names and a fixed list of functions are accepted: nothing is passed
to ``eval``, and an unknown name is an error naming the file and key.
"""
from __future__ import annotations

import ast
from typing import Mapping

import sympy as sp

from ..errors import ModelError
from ..symbolic.functions import sat, spow

#: Functions a model expression may call.
FUNCTIONS = {
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "atan": sp.atan, "atan2": sp.atan2,
    "asin": sp.asin, "acos": sp.acos, "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh,
    "sqrt": sp.sqrt, "exp": sp.exp, "log": sp.log, "abs": sp.Abs, "Abs": sp.Abs,
    "sign": sp.sign, "sgn": sp.sign, "sat": sat, "spow": spow, "min": sp.Min, "max": sp.Max,
}
CONSTANTS = {"pi": sp.pi, "E": sp.E}

#: Limits that keep a hostile or mistyped file from hanging the parser.
MAX_EXPONENT = 64
MAX_LENGTH = 10_000

_BINOPS = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a ** b,
}


def _number(value):
    if isinstance(value, bool):
        raise TypeError("booleans are not numbers")
    if isinstance(value, int):
        return sp.Integer(value)
    if isinstance(value, float):
        # Keep exact rationals for short decimals so derivations stay exact (0.5 -> 1/2).
        return sp.nsimplify(value, rational=True) if len(repr(value)) <= 12 else sp.Float(value)
    raise TypeError(f"unsupported constant {value!r}")


def parse_expr(text, names: Mapping[str, sp.Expr], file, key: str) -> sp.Expr:
    """Parse ``text`` into a SymPy expression over ``names``; errors name ``file`` and ``key``."""
    if isinstance(text, bool) or not isinstance(text, (str, int, float)):
        raise ModelError(file, key, f"expected an expression string, got {type(text).__name__}")
    if not isinstance(text, str):
        return _number(text)
    if len(text) > MAX_LENGTH:
        raise ModelError(file, key, f"expression longer than {MAX_LENGTH} characters")
    if "^" in text:
        raise ModelError(file, key, "'^' is not a power here; write '**'")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ModelError(file, key, f"expression does not parse: {text!r} ({exc.msg})") from None

    def build(node):
        if isinstance(node, ast.Expression):
            return build(node.body)
        if isinstance(node, ast.Constant):
            try:
                return _number(node.value)
            except TypeError as exc:
                raise ModelError(file, key, f"{exc} in {text!r}") from None
        if isinstance(node, ast.Name):
            if node.id in names:
                return names[node.id]
            if node.id in CONSTANTS:
                return CONSTANTS[node.id]
            if node.id in FUNCTIONS:
                raise ModelError(file, key, f"function {node.id!r} used without arguments in {text!r}")
            raise ModelError(file, key, f"undefined symbol {node.id!r} in {text!r}")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            left, right = build(node.left), build(node.right)
            if isinstance(node.op, ast.Pow) and right.is_Number and abs(right) > MAX_EXPONENT:
                raise ModelError(file, key, f"exponent {right} is too large (at most {MAX_EXPONENT}) in {text!r}")
            return _BINOPS[type(node.op)](left, right)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = build(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                fname = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
                raise ModelError(file, key, f"unknown function {fname!r} in {text!r}")
            if node.keywords:
                raise ModelError(file, key, f"keyword arguments are not allowed in {text!r}")
            try:
                return FUNCTIONS[node.func.id](*[build(a) for a in node.args])
            except (TypeError, ValueError) as exc:
                raise ModelError(file, key, f"bad call to {node.func.id} in {text!r}: {exc}") from None
        raise ModelError(file, key, f"unsupported syntax {type(node).__name__} in {text!r}")

    expr = build(tree)
    if expr.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
        raise ModelError(file, key, f"expression is not finite (division by zero?): {text!r}")
    return expr
