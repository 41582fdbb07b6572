"""The USV plant for closed-loop simulation: full nonlinear model (3.1)-(3.8).

The right-hand side is the generated numpy code of the ``usv/dynamics``
bundle (power-law drag (3.8) written with ``spow`` so that reversing is
defined), loaded through :mod:`nhgen.runtime`: simulation runs the generated
code, not SymPy.  Parameters, their Table 3.2 uncertainty bounds and the
actuator limits come from the bundle's manifest.

* :class:`UsvPlant` -- parameters (nominal, or drawn within the Table 3.2
  bounds for model mismatch), ``drag = "power"`` or ``"linear"``
  (``a1 = a2 = a3 = 1``) and optional actuator saturation of the surge force
  and yaw moment (``|f| <= f_max``, ``|T| <= T_max``), which is how the
  thesis states the experiment's limits.
"""
from __future__ import annotations

import numpy as np

from ...errors import ArgumentError
from ..bundles import bundle

STATE_NAMES = ("x", "y", "psi", "vx", "vy", "omega")
#: plant parameters of (3.1)-(3.8) that a model mismatch draws, in the draw order
PLANT_PARAMS = ("m11", "m22", "m33", "d1", "d2", "d3", "a1", "a2", "a3")
DRAGS = ("power", "linear")


def dynamics_bundle():
    """The generated ``usv/dynamics`` bundle (numpy backend) of the current project."""
    return bundle("usv", "dynamics")


def limits() -> dict[str, float]:
    """The model's actuator limits (``f_max``, ``T_max``, ...), from the manifest."""
    return dict(dynamics_bundle().data.get("limits") or {})


def workspace() -> dict[str, tuple[float, float]]:
    """Declared ranges of the position states x, y (m), from the manifest."""
    sym = dynamics_bundle().symbols
    return {k: tuple(sym[k]["range"]) for k in ("x", "y") if "range" in sym.get(k, {})}


class UsvPlant:
    """xdot = rhs(x, u) of the full USV with the given parameters."""

    def __init__(self, params: dict | None = None, drag: str = "power", saturate: bool = False,
                 f_max: float | None = None, T_max: float | None = None):
        if drag not in DRAGS:
            raise ArgumentError("--drag", f"unknown drag model {drag!r} ({', '.join(DRAGS)})")
        b = dynamics_bundle()
        values = b.params(params)
        if drag == "linear":
            values.update(a1=1.0, a2=1.0, a3=1.0)
        self.values = {k: values[k] for k in PLANT_PARAMS}
        self.p = b.param_vector(values)
        self.drag = drag
        self.saturate = saturate
        lim = limits()
        self.f_max = f_max if f_max is not None else lim["f_max"]
        self.T_max = T_max if T_max is not None else lim["T_max"]
        self._rhs = b.function("rhs").impl

    def rhs(self, t, x, u):
        out = self._rhs(x, u, self.p)
        return np.asarray(out[0], dtype=float)

    def actuator(self, u):
        """Propeller limits on the surge force and yaw moment (applied only with ``saturate``)."""
        if not self.saturate:
            return u
        return np.array([min(max(u[0], -self.f_max), self.f_max), min(max(u[1], -self.T_max), self.T_max)])


def mismatched_parameters(seed: int, scale: float = 1.0) -> dict:
    """Parameters drawn uniformly within ``scale`` x the Table 3.2 bounds (nominal +- uncertainty)."""
    if not 0 <= scale <= 1:
        raise ArgumentError("--mismatch-scale", f"must be in [0, 1] (within the declared bounds), got {scale}")
    b = dynamics_bundle()
    rng = np.random.default_rng(seed)
    out = {}
    for k in PLANT_PARAMS:
        sym = b.symbols[k]
        out[k] = float(sym["nominal"]) + scale * float(sym.get("uncertainty", 0.0)) * rng.uniform(-1.0, 1.0)
    return out


def pose_noise(rng, sigma_pos: float, sigma_psi: float):
    """Gaussian camera noise on (x, y, psi)."""
    return np.array([rng.normal(0, sigma_pos), rng.normal(0, sigma_pos), rng.normal(0, sigma_psi)])


def max_surge_speed(f_max=None) -> float:
    """Steady surge speed under the force f_max (nominal plant): d1 vx^a1 = f_max (3.4), (3.8)."""
    p = dynamics_bundle().params()
    f = limits()["f_max"] if f_max is None else f_max
    return (f / p["d1"]) ** (1.0 / p["a1"])


def max_yaw_rate(T_max=None) -> float:
    """Steady yaw rate under the moment T_max (nominal plant): d3 omega^a3 = T_max (3.6), (3.8)."""
    p = dynamics_bundle().params()
    T = limits()["T_max"] if T_max is None else T_max
    return (T / p["d3"]) ** (1.0 / p["a3"])


__all__ = ["UsvPlant", "mismatched_parameters", "pose_noise", "STATE_NAMES", "PLANT_PARAMS", "DRAGS", "limits",
           "workspace", "max_surge_speed", "max_yaw_rate", "dynamics_bundle"]
