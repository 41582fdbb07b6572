"""C printer (float only, F literals, own math) and its float32 numpy mirror.

Both printers share SymPy's ``C99CodePrinter`` for sums, products and
quotients, so the mirror evaluates exactly the same operations in the same
order as the C compiler (with ``-ffp-contract=off``).
"""
from __future__ import annotations

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter

from ..common import NhPrinterMixin

_C_CALLS = {
    "sin": "nh_sinf", "cos": "nh_cosf", "tan": "nh_tanf", "asin": "nh_asinf", "acos": "nh_acosf",
    "atan": "nh_atanf", "atan2": "nh_atan2f", "exp": "nh_expf", "log": "nh_logf", "tanh": "nh_tanhf",
    "sinh": "nh_sinhf", "cosh": "nh_coshf", "sqrt": "nh_sqrtf", "pow": "nh_powf", "abs": "nh_fabsf",
    "sign": "nh_signf", "sat": "nh_satf", "spow": "nh_spowf", "min": "nh_minf", "max": "nh_maxf",
}


def float32_literal(value: float, suffix: str = "F") -> str:
    """Shortest decimal that a correctly rounding compiler reads back as float32(value)."""
    v = np.float32(value)
    if not np.isfinite(v):
        raise ValueError(f"constant {value!r} is not a finite float32")
    a = abs(float(v))
    if a == 0.0 or 1e-4 <= a < 1e7:
        text = np.format_float_positional(v, unique=True, trim="0")
    else:
        text = np.format_float_scientific(v, unique=True, trim="0")
    return text + suffix


class NhCPrinter(NhPrinterMixin, C99CodePrinter):
    """float-only C: ``F`` literals, nh_* elementary functions, no ``double``."""

    def _lit(self, value: float) -> str:
        return float32_literal(value)

    def _call(self, fname, *args):
        return f"{_C_CALLS[fname]}({', '.join(args)})"

    def _print_Piecewise(self, expr):
        out = self._print(expr.args[-1].expr)
        if expr.args[-1].cond != sp.true:
            out = f"(({self._print(expr.args[-1].cond)}) ? ({out}) : nh_nanf())"
        for e, c in reversed(expr.args[:-1]):
            out = f"(({self._print(c)}) ? ({self._print(e)}) : ({out}))"
        return out


class MirrorPrinter(NhCPrinter):
    """Python/numpy float32 text of the same C expression."""

    def _lit(self, value: float) -> str:
        return f'_h("{float(np.float32(value)).hex()}")'

    def _print_Piecewise(self, expr):
        out = self._print(expr.args[-1].expr)
        if expr.args[-1].cond != sp.true:
            out = f"numpy.where({self._print(expr.args[-1].cond)}, {out}, _NAN)"
        for e, c in reversed(expr.args[:-1]):
            out = f"numpy.where({self._print(c)}, {self._print(e)}, {out})"
        return out

    def _print_And(self, expr):
        return "(" + " & ".join(f"({self._print(a)})" for a in expr.args) + ")"

    def _print_Or(self, expr):
        return "(" + " | ".join(f"({self._print(a)})" for a in expr.args) + ")"

    def _print_Not(self, expr):
        return f"(~({self._print(expr.args[0])}))"
