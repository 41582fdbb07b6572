"""A small bundle exercising every printer rule (used by the codegen tests and the docs).

It is not registered in :mod:`nhgen.laws`: ``nhgen derive`` never writes it.
The law is a toy yaw-rate controller with a unicycle flavour: it contains
sin/cos/atan2/sqrt/exp/log, integer, half-integer and fractional powers, a
boundary-layer ``sat`` (3.38), a finite-time ``spow`` (3.21) and a guarded
division (the singular set ``|v| < eps``).
"""
from __future__ import annotations

import sympy as sp

from ..spec.functions import guard, sat, spow
from ..spec.ir import Argument, Bundle, FunctionSpec, Output


def sample_bundle(model: str = "demo", name: str = "toy") -> Bundle:
    x, y, th, v = sp.symbols("x y theta v", real=True)
    k, lam, gam, phi = sp.symbols("k lambda gamma phi", real=True)
    state = Argument("state", (x, y, th, v), doc="pose and speed")
    params = Argument("params", (k, lam, gam, phi), is_parameters=True, nominal=(2.0, 0.5, 0.6, 1.5))
    ref = Argument("ref", (sp.Symbol("x_r", real=True),))
    xr = ref.symbols[0]
    eps = sp.Float(1e-3)
    s = lam * (x - xr) + sp.sin(th) * v
    u1 = -k * spow(s, gam) - lam * sp.cos(th) ** 3 * v / guard(v, eps)
    u2 = sat(s / phi) + sp.atan2(y, x - xr) + sp.sqrt(1 + x**2) * sp.exp(-y**2) + sp.log(1 + v**2)
    u3 = (x**2 + y**2) ** sp.Rational(3, 2) / guard(x**2 + y**2 - sp.Rational(1, 4), eps) + (1 + th**2) ** phi
    law = FunctionSpec(
        "toy_law",
        (state, params, ref),
        (
            Output("u", (u1, u2), names=("u1", "u2"), doc="two inputs", lower=(-5.0, -5.0), upper=(5.0, 5.0),
                   safe=(0.0, 7.0)),
            Output("w", (u3,), names=("w",)),
        ),
        doc="toy law after (3.21), (3.38)",
        ranges={x: (-2.0, 2.0), y: (-2.0, 2.0), th: (-3.2, 3.2), v: (-1.0, 1.0), xr: (-1.0, 1.0)},
    )
    kin = FunctionSpec(
        "toy_kinematics",
        (state,),
        (Output("rate", (v * sp.cos(th), v * sp.sin(th), sp.tanh(v)), names=("xdot", "ydot", "vdot")),),
        doc="(2.2)",
    )
    return Bundle(model, name, (law, kin), doc="Toy bundle for the code generation tests.")
