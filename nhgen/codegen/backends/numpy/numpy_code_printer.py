"""Printers for the scalar (``math``) and batched (``numpy``) Python modules."""
from __future__ import annotations

import sympy as sp
from sympy.printing.numpy import NumPyPrinter
from sympy.printing.pycode import PythonCodePrinter

from ..common import NhPrinterMixin

_SCALAR_CALLS = {
    "sin": "math.sin", "cos": "math.cos", "tan": "math.tan", "asin": "math.asin", "acos": "math.acos",
    "atan": "math.atan", "atan2": "math.atan2", "exp": "math.exp", "log": "math.log",
    "tanh": "math.tanh", "sinh": "math.sinh", "cosh": "math.cosh", "sqrt": "math.sqrt",
    "pow": "math.pow", "abs": "abs", "sign": "_sign", "sat": "_sat", "spow": "_spow",
    "min": "_min", "max": "_max",
}

_BATCH_CALLS = {
    "sin": "numpy.sin", "cos": "numpy.cos", "tan": "numpy.tan", "asin": "numpy.arcsin",
    "acos": "numpy.arccos", "atan": "numpy.arctan", "atan2": "numpy.arctan2", "exp": "numpy.exp",
    "log": "numpy.log", "tanh": "numpy.tanh", "sinh": "numpy.sinh", "cosh": "numpy.cosh",
    "sqrt": "numpy.sqrt", "pow": "numpy.power", "abs": "numpy.abs", "sign": "numpy.sign",
    "sat": "_sat", "spow": "_spow", "min": "_min", "max": "_max",
}


class ScalarPrinter(NhPrinterMixin, PythonCodePrinter):
    """Plain-``math`` Python: one evaluation per call, no numpy."""

    def _lit(self, value: float) -> str:
        return repr(float(value))

    def _call(self, fname, *args):
        return f"{_SCALAR_CALLS[fname]}({', '.join(args)})"


class BatchPrinter(NhPrinterMixin, NumPyPrinter):
    """numpy arrays: every symbol is an array of shape (N,) (or a broadcastable scalar)."""

    def _lit(self, value: float) -> str:
        return repr(float(value))

    def _call(self, fname, *args):
        return f"{_BATCH_CALLS[fname]}({', '.join(args)})"

    def _print_Piecewise(self, expr):
        # nested numpy.where, last branch as default (no NaN default)
        out = self._print(expr.args[-1].expr)
        if expr.args[-1].cond != sp.true:
            out = f"numpy.where({self._print(expr.args[-1].cond)}, {out}, numpy.nan)"
        for e, c in reversed(expr.args[:-1]):
            out = f"numpy.where({self._print(c)}, {self._print(e)}, {out})"
        return out
