"""Dynamics in state-space form.

A model's equations ``xdot = rhs(x, u)`` are split into the control-affine
form ``xdot = f(x) + sum_i g_i(x) u_i`` when the right-hand side is affine in
the inputs (checked symbolically: the second derivatives in ``u`` vanish).
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from ..errors import NhgenError


@dataclass(frozen=True)
class ControlAffineSystem:
    """``xdot = drift + sum_i fields[i] * inputs[i]`` over ``states``."""

    name: str
    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    drift: sp.Matrix
    fields: tuple[sp.Matrix, ...]

    @property
    def dimension(self) -> int:
        return len(self.states)

    def rhs(self) -> sp.Matrix:
        out = self.drift
        for g, u in zip(self.fields, self.inputs):
            out = out + g * u
        return out

    @property
    def driftless(self) -> bool:
        return all(sp.simplify(e) == 0 for e in self.drift)


def control_affine(name, rhs: sp.Matrix, states, inputs) -> ControlAffineSystem:
    """Split ``rhs(x, u)`` into drift and input fields; error if not affine in ``u``."""
    rhs = sp.Matrix(rhs)
    inputs = tuple(inputs)
    fields = []
    for u in inputs:
        g = rhs.diff(u)
        for v in inputs:
            if any(sp.simplify(e) != 0 for e in g.diff(v)):
                raise NhgenError(f"{name}: the dynamics are not affine in the input {u} "
                                 "(no form xdot = f(x) + g(x) u)")
        fields.append(g.applyfunc(sp.simplify))
    drift = rhs.subs({u: 0 for u in inputs}).applyfunc(sp.simplify)
    return ControlAffineSystem(name, tuple(states), inputs, drift, tuple(fields))


def model_system(model) -> ControlAffineSystem:
    """The model's own equations (3.1)-(3.6) or (2.2) in control-affine form."""
    return control_affine(model.name, model.rhs, tuple(model.x), tuple(model.u))
