"""Printer for CasADi expressions: sat -> if_else, spow -> sign*|z|^p, guard -> if_else."""
from __future__ import annotations

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from ..common import NhPrinterMixin

_CALLS = {
    "sin": "ca.sin", "cos": "ca.cos", "tan": "ca.tan", "asin": "ca.asin", "acos": "ca.acos",
    "atan": "ca.atan", "atan2": "ca.atan2", "exp": "ca.exp", "log": "ca.log", "tanh": "ca.tanh",
    "sinh": "ca.sinh", "cosh": "ca.cosh", "sqrt": "ca.sqrt", "pow": "ca.power", "abs": "ca.fabs",
    "sign": "_sign", "sat": "_sat", "spow": "_spow", "min": "_min", "max": "_max",
}


class CasadiPrinter(NhPrinterMixin, PythonCodePrinter):
    def _lit(self, value: float) -> str:
        return repr(float(value))

    def _call(self, fname, *args):
        return f"{_CALLS[fname]}({', '.join(args)})"

    def _print_Piecewise(self, expr):
        out = self._print(expr.args[-1].expr)
        if expr.args[-1].cond != sp.true:
            out = f"ca.if_else({self._print(expr.args[-1].cond)}, {out}, ca.nan)"
        for e, c in reversed(expr.args[:-1]):
            out = f"ca.if_else({self._print(c)}, {self._print(e)}, {out})"
        return out

    def _print_And(self, expr):
        args = [self._print(a) for a in expr.args]
        out = args[0]
        for a in args[1:]:
            out = f"ca.logic_and({out}, {a})"
        return out

    def _print_Or(self, expr):
        args = [self._print(a) for a in expr.args]
        out = args[0]
        for a in args[1:]:
            out = f"ca.logic_or({out}, {a})"
        return out

    def _print_Not(self, expr):
        return f"ca.logic_not({self._print(expr.args[0])})"

    def _print_BooleanTrue(self, expr):
        return "1"

    def _print_BooleanFalse(self, expr):
        return "0"
