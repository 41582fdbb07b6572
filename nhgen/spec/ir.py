"""The seam between derivation and code generation.

The symbolic layer hands codegen a :class:`Bundle` of :class:`FunctionSpec`;
codegen never calls back into the model.  A function takes named vector
arguments (state, input, reference, parameters, ...) and returns named vector
outputs.  Divisions that can vanish are written with
:func:`nhgen.symbolic.functions.guard`; the backends report a guard that fired
through the function's status code.

Status codes (identical in every backend):

* ``STATUS_OK = 0``
* ``STATUS_SINGULAR = 1``   a guard fired: a denominator was within ``eps`` of zero
* ``STATUS_NONFINITE = 2``  an input or a computed output was NaN or infinite;
  every output is then replaced by its declared safe value (0 unless declared)
  and clamped to its declared limits.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import sympy as sp

STATUS_OK = 0
STATUS_SINGULAR = 1
STATUS_NONFINITE = 2


@dataclass(frozen=True)
class Argument:
    """A named vector argument, e.g. ``Argument("state", (x, y, psi, vx, vy, omega))``."""

    name: str
    symbols: tuple[sp.Symbol, ...]
    doc: str = ""
    #: a parameter argument is printed as a struct in C (``params->m11``) and a
    #: sequence elsewhere; it carries the nominal values.
    is_parameters: bool = False
    nominal: tuple[float, ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "symbols", tuple(self.symbols))
        if self.nominal is not None:
            object.__setattr__(self, "nominal", tuple(float(v) for v in self.nominal))


@dataclass(frozen=True)
class Output:
    """A named vector output with optional limits and a safe value for non-finite input."""

    name: str
    exprs: tuple[sp.Expr, ...]
    names: tuple[str, ...] = ()          # component names, e.g. ("f", "T")
    doc: str = ""
    lower: tuple[float, ...] | None = None   # saturation applied only on non-finite fallback
    upper: tuple[float, ...] | None = None
    safe: tuple[float, ...] | None = None    # value used when the status is NONFINITE

    def __post_init__(self):
        object.__setattr__(self, "exprs", tuple(sp.sympify(e) for e in self.exprs))
        object.__setattr__(self, "names", tuple(self.names))


@dataclass(frozen=True)
class FunctionSpec:
    """One generated function: ``outputs = name(*inputs)`` plus a status code."""

    name: str
    inputs: tuple[Argument, ...]
    outputs: tuple[Output, ...]
    doc: str = ""                  # cite the thesis equations, e.g. "(3.27)-(3.29)"
    #: operating range for random verification: symbol -> (lo, hi)
    ranges: Mapping[sp.Symbol, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "inputs", tuple(self.inputs))
        object.__setattr__(self, "outputs", tuple(self.outputs))

    @property
    def input_symbols(self) -> tuple[sp.Symbol, ...]:
        return tuple(s for a in self.inputs for s in a.symbols)


@dataclass(frozen=True)
class Bundle:
    """The functions generated into one file per backend: generated/<model>/<backend>/<name>.*"""

    model: str
    name: str
    functions: tuple[FunctionSpec, ...]
    doc: str = ""

    def __post_init__(self):
        object.__setattr__(self, "functions", tuple(self.functions))
