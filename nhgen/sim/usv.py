"""The USV plant for closed-loop simulation: full nonlinear model (3.1)-(3.8).

The right-hand side is the *generated* numpy code of the ``usv/dynamics``
bundle (``generated/usv/numpy/dynamics.py``, power-law drag (3.8) written with
``spow`` so that reversing is defined) -- simulation runs generated code, not
SymPy.  Only when ``generated/`` is absent (a fresh checkout before ``nhgen
derive usv``) does :func:`generated` fall back to lambdifying the registered
bundle, with a note on stderr.

* :class:`UsvPlant` -- parameters (nominal, or drawn within the Table 3.2
  bounds for model mismatch), ``drag = "power"`` or ``"linear"``
  (``a1 = a2 = a3 = 1``) and optional actuator saturation of the surge force
  and yaw moment (``|f| <= f_max``, ``|T| <= T_max``), which is how the
  thesis states the experiment's limits.
"""
from __future__ import annotations

import math
import sys
from functools import lru_cache

import numpy as np

from ..errors import ArgumentError
from ..model import load_model

STATE_NAMES = ("x", "y", "psi", "vx", "vy", "omega")
_warned = set()


class _Lambdified:
    """Fallback with the generated modules' calling convention (``outs..., status``)."""

    def __init__(self, bundle):
        import sympy as sp
        for fn in bundle.functions:
            args = [sp.Matrix(a.symbols) for a in fn.inputs]
            exprs = [sp.Matrix(o.exprs) for o in fn.outputs]
            f = sp.lambdify(args, exprs, modules="numpy")

            def call(*vals, _f=f):
                outs = _f(*[np.asarray(v, dtype=float).reshape(-1, 1) for v in vals])
                return (*[tuple(np.asarray(o, dtype=float).ravel()) for o in outs], 0)
            setattr(self, fn.name, call)


@lru_cache(maxsize=None)
def generated(bundle: str):
    """The generated numpy module of ``usv/<bundle>`` (lambdify fallback if not generated)."""
    from ..codegen import load_numpy
    try:
        return load_numpy("usv", bundle)
    except ArgumentError:
        from ..laws import registry
        if bundle not in _warned:
            print(f"nhgen: note: generated/usv/numpy/{bundle}.py missing; using a SymPy fallback "
                  "(run `nhgen derive usv`)", file=sys.stderr)
            _warned.add(bundle)
        return _Lambdified(registry()["usv"][bundle]())


PLANT_PARAMS = ("m11", "m22", "m33", "d1", "d2", "d3", "a1", "a2", "a3")


class UsvPlant:
    """xdot = rhs(x, u) of the full USV with the given parameters."""

    def __init__(self, params: dict | None = None, drag: str = "power", saturate: bool = False,
                 f_max: float | None = None, T_max: float | None = None):
        model = load_model("usv")
        if drag not in ("power", "linear"):
            raise ArgumentError("--drag", f"unknown drag model {drag!r} (power, linear)")
        values = {k: model.parameters[k].value for k in PLANT_PARAMS}
        values.update(params or {})
        if drag == "linear":
            values.update(a1=1.0, a2=1.0, a3=1.0)
        self.values = values
        self.p = tuple(values[k] for k in PLANT_PARAMS)
        self.drag = drag
        self.saturate = saturate
        self.f_max = f_max if f_max is not None else model.limits["f_max"].value
        self.T_max = T_max if T_max is not None else model.limits["T_max"].value
        self._mod = generated("dynamics")

    def rhs(self, t, x, u):
        out = self._mod.rhs(x, u, self.p)
        return np.asarray(out[0], dtype=float)

    def actuator(self, u):
        """Propeller limits on the surge force and yaw moment (applied only with ``saturate``)."""
        if not self.saturate:
            return u
        return np.array([min(max(u[0], -self.f_max), self.f_max), min(max(u[1], -self.T_max), self.T_max)])


def mismatched_parameters(seed: int, scale: float = 1.0) -> dict:
    """Parameters drawn uniformly within ``scale`` x the Table 3.2 bounds (model mismatch)."""
    if not 0 <= scale <= 1:
        raise ArgumentError("--mismatch-scale", f"must be in [0, 1] (within the declared bounds), got {scale}")
    model = load_model("usv")
    rng = np.random.default_rng(seed)
    out = {}
    for k in PLANT_PARAMS:
        p = model.parameters[k]
        out[k] = p.value + scale * p.uncertainty * rng.uniform(-1.0, 1.0)
    return out


def worst_case_parameters(sign: float = 1.0) -> dict:
    """Every mass and drag at +/- its bound (a corner of the Table 3.2 box)."""
    model = load_model("usv")
    return {k: model.parameters[k].value + sign * model.parameters[k].uncertainty for k in PLANT_PARAMS}


def pose_noise(rng, sigma_pos: float, sigma_psi: float):
    """Gaussian camera noise on (x, y, psi)."""
    return np.array([rng.normal(0, sigma_pos), rng.normal(0, sigma_pos), rng.normal(0, sigma_psi)])


__all__ = ["UsvPlant", "generated", "mismatched_parameters", "worst_case_parameters", "STATE_NAMES",
           "pose_noise", "PLANT_PARAMS"]
