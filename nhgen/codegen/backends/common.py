"""Printing rules shared by all backends: the special functions and powers."""
from __future__ import annotations

import sympy as sp

from ...spec.functions import guard
from ..expr import MAX_EXPAND


class NhPrinterMixin:
    """Mixed into a SymPy code printer.

    Subclasses set ``names`` (input symbol -> identifier) and implement
    ``_lit(value)``, ``_call(fname, *args)`` and ``_mul_chain(base, n)``.
    Integer powers up to ``max_expand`` are expanded into multiplications;
    ``z**(1/2)`` uses the square root; other powers call ``pow_name``.
    """

    max_expand = MAX_EXPAND
    pow_name = "pow"
    sqrt_name = "sqrt"

    def __init__(self, names=None, settings=None):
        super().__init__(settings or {})
        self.names = dict(names or {})

    # -- atoms ---------------------------------------------------------------
    def _print_Symbol(self, expr):
        if expr in self.names:
            return self.names[expr]
        return expr.name

    def _print_Integer(self, expr):
        return self._lit(float(expr.p))

    def _print_Rational(self, expr):
        return self._lit(float(expr.p) / float(expr.q))

    def _print_Float(self, expr):
        return self._lit(float(expr))

    def _print_Zero(self, expr):
        return self._lit(0.0)

    def _print_One(self, expr):
        return self._lit(1.0)

    def _print_NegativeOne(self, expr):
        return self._lit(-1.0)

    def _print_Half(self, expr):
        return self._lit(0.5)

    def _print_Pi(self, expr):
        return self._lit(float(sp.pi))

    def _print_Exp1(self, expr):
        return self._lit(float(sp.E))

    # -- powers (small integer powers are multiplications) --------------------
    def _print_Pow(self, expr, rational=False):
        b, e = expr.base, expr.exp
        if b == sp.E:
            return self._call("exp", self._print(e))
        bs = self.parenthesize(b, 60)  # PRECEDENCE["Mul"] + 10: a product/atom needs no parentheses
        if e.is_Integer and 1 <= abs(int(e)) <= self.max_expand:
            n = abs(int(e))
            chain = bs if n == 1 else "(" + "*".join([bs] * n) + ")"
            return chain if int(e) > 0 else f"({self._lit(1.0)}/{chain})"
        if e == sp.S.Half:
            return self._call("sqrt", self._print(b))
        if e == -sp.S.Half:
            return f"({self._lit(1.0)}/{self._call('sqrt', self._print(b))})"
        if e.is_Rational and e.q == 2 and 1 <= abs(e.p) <= 2 * self.max_expand + 1:
            # z**(k/2) = z**((k-1)/2) * sqrt(z)
            n = (abs(e.p) - 1) // 2
            chain = "*".join([bs] * n)
            val = f"({chain}*{self._call('sqrt', self._print(b))})"
            return val if e.p > 0 else f"({self._lit(1.0)}/{val})"
        return self._call("pow", self._print(b), self._print(e))

    # -- functions -----------------------------------------------------------
    _FUNCS = {
        "sin": "sin", "cos": "cos", "tan": "tan", "asin": "asin", "acos": "acos",
        "atan": "atan", "atan2": "atan2", "exp": "exp", "log": "log", "tanh": "tanh",
        "Abs": "abs", "sign": "sign", "sat": "sat", "spow": "spow",
        "sinh": "sinh", "cosh": "cosh",
    }

    def _print_Function(self, expr):
        name = type(expr).__name__
        if isinstance(expr, guard):
            raise ValueError("guard() must have been extracted into a statement before printing")
        if name in self._FUNCS:
            return self._call(self._FUNCS[name], *[self._print(a) for a in expr.args])
        raise ValueError(f"no printer rule for function {name}")

    def _print_sat(self, expr):
        return self._call("sat", self._print(expr.args[0]))

    def _print_spow(self, expr):
        return self._call("spow", self._print(expr.args[0]), self._print(expr.args[1]))

    for _n in ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "exp", "tanh", "sinh", "cosh"):
        locals()["_print_" + _n] = _print_Function
    del _n

    def _print_log(self, expr):
        if len(expr.args) != 1:
            raise ValueError("log with a base is not supported; rewrite as log(x)/log(b)")
        return self._call("log", self._print(expr.args[0]))

    def _print_Abs(self, expr):
        return self._call("abs", self._print(expr.args[0]))

    def _print_sign(self, expr):
        return self._call("sign", self._print(expr.args[0]))

    def _print_Min(self, expr):
        args = [self._print(a) for a in expr.args]
        out = args[0]
        for a in args[1:]:
            out = self._call("min", out, a)
        return out

    def _print_Max(self, expr):
        args = [self._print(a) for a in expr.args]
        out = args[0]
        for a in args[1:]:
            out = self._call("max", out, a)
        return out
