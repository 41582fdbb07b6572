"""The seam between derivation and code generation.

The symbolic layer hands codegen a :class:`Bundle` of :class:`FunctionSpec`;
codegen never calls back into the model.  A function takes named vector
arguments (state, input, reference, parameters, ...) and returns named vector
outputs.  Divisions that can vanish are written with
:func:`nhgen.spec.functions.guard`; the backends report a guard that fired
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
    """The functions generated into one file per backend: generated/<model>/<backend>/<name>.*

    **One parameter layout per bundle.**  Every function that takes parameters
    takes the same parameter vector: the union of the parameter symbols of all
    functions, in order of first use, with their nominal values.  The C struct,
    the numpy and CasADi argument and the manifest therefore agree, and one
    parameter vector (or one struct) serves every function of the bundle.

    ``metadata`` describes the symbols (unit, range, nominal, uncertainty,
    source) and carries numeric model data (limits, tables) for the manifest:
    plain JSON-able values only.

    ``supervisor`` describes the mode switch of a hybrid law, generated into
    every scalar backend as ``hybrid_step`` (so the simulation and the NXT app
    run the same switch): ``{"main": fn, "mode": fn, "output": name,
    "component": index, "threshold": gain name, "doc": text}``.  While
    ``|output[component]| < threshold`` the function ``mode`` is used instead of
    ``main``; each mode is held for at least ``dwell_steps`` calls.
    """

    model: str
    name: str
    functions: tuple[FunctionSpec, ...]
    doc: str = ""
    metadata: Mapping = field(default_factory=dict)
    supervisor: Mapping = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "functions", _unify_parameters(tuple(self.functions), f"{self.model}/{self.name}"))

    @property
    def parameters(self) -> Argument | None:
        """The bundle's one parameter argument (None if no function takes parameters)."""
        for f in self.functions:
            for a in f.inputs:
                if a.is_parameters:
                    return a
        return None


def _unify_parameters(functions: tuple[FunctionSpec, ...], where: str) -> tuple[FunctionSpec, ...]:
    syms: list[sp.Symbol] = []
    values: dict[sp.Symbol, float | None] = {}
    doc = ""
    name = None
    for f in functions:
        pargs = [a for a in f.inputs if a.is_parameters]
        if len(pargs) > 1:
            raise ValueError(f"{where}/{f.name}: more than one parameter argument")
        for a in pargs:
            name = "params" if a.name == "params" else (name or a.name)
            doc = doc or a.doc
            nominal = a.nominal or (None,) * len(a.symbols)
            for s, v in zip(a.symbols, nominal):
                if s not in values:
                    syms.append(s)
                    values[s] = v
                elif v is not None and values[s] is not None and float(v) != float(values[s]):
                    raise ValueError(f"{where}: parameter {s} has nominal {values[s]} and {v} in different functions")
                elif values[s] is None:
                    values[s] = v
    if not syms:
        return functions
    nominal = None if any(values[s] is None for s in syms) else tuple(values[s] for s in syms)
    union = Argument(name, tuple(syms), doc, is_parameters=True, nominal=nominal)
    out = []
    for f in functions:
        if any(a.is_parameters for a in f.inputs):
            inputs = tuple(union if a.is_parameters else a for a in f.inputs)
            f = FunctionSpec(f.name, inputs, f.outputs, f.doc, f.ranges)
        out.append(f)
    return tuple(out)
