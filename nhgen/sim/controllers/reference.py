"""Reference generators of thesis Chapter 2 on the generated reference bundles (no SymPy).

* :class:`Ramp` -- the 5th-order gain / orbit-rate ramp (2.14), (2.15), generated
  ``reference/ramp``;
* :class:`Cycle` -- an elliptical limit cycle (2.16)-(2.22) with moving centre and
  rotating ellipse; :class:`Target` -- a (moving) target (2.12), (2.13);
* :class:`ReferenceGenerator` -- integrates the reference ODE (2.8) with RK4 at
  the control period; the posture (2.10), (2.11) is the generated one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ...errors import ArgumentError, SimulationError
from .laws import law

__all__ = ["ramp_values", "Ramp", "Cycle", "Target", "ReferenceGenerator"]


# --------------------------------------------------------------------------- signals
def ramp_values(t: float, t0: float, period: float, final: float, floor: float) -> tuple[float, float, float]:
    """Generated ``gain_ramp`` (2.14), (2.15): ``(k, k', k'')``."""
    res = law("reference", "ramp", "gain_ramp").checked({"t": t, "t0": t0, "period": period, "final": final,
                                                   "floor": floor}, t)
    return tuple(res[0])


@dataclass
class Ramp:
    """Ramp settings shared by the gains and the orbit rate ((2.15): same ``t1``)."""
    period: float = 5.0
    floor: float = 0.01
    t0: float = 0.0

    def jet(self, t, final, name):
        k, k1, k2 = ramp_values(t, self.t0, self.period, final, self.floor)
        return {name: k, f"{name}_d1": k1, f"{name}_d2": k2}


@dataclass
class Cycle:
    """An elliptical limit cycle (2.18): semi-axes, orientation, direction, orbit rate, gains.

    The centre moves at ``centre_velocity`` and the ellipse rotates at ``phi_rate``.
    """
    a: float
    b: float
    phi: float = 0.0
    direction: float = 1.0
    centre: tuple[float, float] = (0.0, 0.0)
    centre_velocity: tuple[float, float] = (0.0, 0.0)
    phi_rate: float = 0.0
    Omega: float = 0.5
    k1: float = 0.8
    k2: float = 0.8

    def __post_init__(self):
        for name in ("a", "b", "Omega", "k1", "k2"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ArgumentError(name, f"must be positive, got {v}")
        if self.direction not in (1, -1, 1.0, -1.0):
            raise ArgumentError("direction", f"must be +1 or -1, got {self.direction}")

    def centre_at(self, t):
        return (self.centre[0] + self.centre_velocity[0] * t, self.centre[1] + self.centre_velocity[1] * t)

    def signals(self, t: float, ramp: Ramp) -> dict[str, float]:
        xo, yo = self.centre_at(t)
        v = {"xo": xo, "yo": yo, "xo_d1": self.centre_velocity[0], "yo_d1": self.centre_velocity[1],
             "phi": self.phi + self.phi_rate * t, "phi_d1": self.phi_rate,
             "a": self.a, "b": self.b, "d": float(self.direction)}
        for k in (2, 3):
            v[f"xo_d{k}"] = v[f"yo_d{k}"] = v[f"phi_d{k}"] = 0.0
        v.update(ramp.jet(t, self.k1, "k1"))
        v.update(ramp.jet(t, self.k2, "k2"))
        v.update(ramp.jet(t, self.Omega, "Omega"))
        return v

    def level(self, x, y, t):
        """``l`` of (2.18) at ``(x, y)``: positive outside, zero on the orbit."""
        xo, yo = self.centre_at(t)
        phi = self.phi + self.phi_rate * t
        c, s = math.cos(phi), math.sin(phi)
        xi1 = c * (x - xo) + s * (y - yo)
        xi2 = -s * (x - xo) + c * (y - yo)
        return (xi1 / self.a) ** 2 + (xi2 / self.b) ** 2 - 1.0

    def phase(self, x, y, t):
        xo, yo = self.centre_at(t)
        phi = self.phi + self.phi_rate * t
        c, s = math.cos(phi), math.sin(phi)
        xi1 = c * (x - xo) + s * (y - yo)
        xi2 = -s * (x - xo) + c * (y - yo)
        return math.atan2(xi2 / self.b, xi1 / self.a)


@dataclass
class Target:
    position: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    k1: float = 0.5
    k2: float = 0.5

    def __post_init__(self):
        for name in ("k1", "k2"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ArgumentError(name, f"must be positive, got {v}")

    def at(self, t):
        return (self.position[0] + self.velocity[0] * t, self.position[1] + self.velocity[1] * t)

    def signals(self, t, ramp: Ramp):
        xt, yt = self.at(t)
        v = {"xt": xt, "yt": yt, "xt_d1": self.velocity[0], "yt_d1": self.velocity[1]}
        for k in (2, 3):
            v[f"xt_d{k}"] = v[f"yt_d{k}"] = 0.0
        v.update(ramp.jet(t, self.k1, "k1"))
        v.update(ramp.jet(t, self.k2, "k2"))
        return v


# --------------------------------------------------------------------------- reference generators
class ReferenceGenerator:
    """Integrates a reference ODE (2.8) with RK4 at the control period; posture from (2.10), (2.11).

    ``mode`` is a :class:`Target` (target tracking), a :class:`Cycle` (limit
    cycle) or a ``(Cycle, slot)`` pair (coordinated cycle with phase-slot
    clock ``theta_s(t) = slot + d * integral(Omega)``); it may be switched at
    any sample (:meth:`switch`), which restarts the ramp when asked.
    """

    def __init__(self, start, mode, ramp: Ramp, kappa: float = 0.5):
        self.p = np.array(start, dtype=float)
        self.ramp = ramp
        self.kappa = kappa
        self.mode = mode
        self.slot_clock = 0.0       # integral of d*Omega since the slot was set
        self._theta_hold = None

    def switch(self, mode, t: float, restart_ramp: bool = True):
        self.mode = mode
        if restart_ramp:
            self.ramp = replace(self.ramp, t0=t)

    def _values(self, t, p, clock=None):
        m = self.mode
        if isinstance(m, Target):
            v = m.signals(t, self.ramp)
            bundle, prefix = "target_tracking", "target_tracking"
        elif isinstance(m, tuple):
            cyc, slot = m
            v = cyc.signals(t, self.ramp)
            v["theta_s"] = slot + (self.slot_clock if clock is None else clock)
            v["kappa"] = self.kappa
            bundle, prefix = "coordination", "coordinated_cycle"
        else:
            v = m.signals(t, self.ramp)
            bundle, prefix = "limit_cycle", "limit_cycle"
        v["x_r"], v["y_r"] = float(p[0]), float(p[1])
        return v, bundle, prefix

    def rate(self, t, p, clock=None):
        v, bundle, prefix = self._values(t, p, clock)
        return np.array(law("reference", bundle, f"{prefix}_rhs").checked(v, t, p)[0])

    def _clock_rate(self, t):
        m = self.mode
        if isinstance(m, tuple):
            cyc = m[0]
            return cyc.direction * self.ramp.jet(t, cyc.Omega, "Omega")["Omega"]
        return 0.0

    def posture(self, t):
        """``(d1, d2, theta_r, v_r, omega_r)`` at the current reference state."""
        v, bundle, prefix = self._values(t, self.p)
        d1, d2, post, status = law("reference", bundle, f"{prefix}_posture").checked(v, t, self.p)
        theta_r, v_r, omega_r = post
        if v_r < 1e-4:                 # stopped reference: hold the last heading
            theta_r = self._theta_hold if self._theta_hold is not None else theta_r
        self._theta_hold = theta_r
        return d1, d2, theta_r, v_r, omega_r

    def step(self, t, dt):
        """One RK4 step of the reference ODE (and of the slot clock)."""
        p, c = self.p, self.slot_clock
        f = self.rate
        cr = self._clock_rate
        k1 = f(t, p, c)
        c1 = cr(t)
        k2 = f(t + dt / 2, p + dt / 2 * k1, c + dt / 2 * c1)
        c2 = cr(t + dt / 2)
        k3 = f(t + dt / 2, p + dt / 2 * k2, c + dt / 2 * c2)
        k4 = f(t + dt, p + dt * k3, c + dt * c2)
        c4 = cr(t + dt)
        self.p = p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.slot_clock = c + dt / 6 * (c1 + 4 * c2 + c4)
        if not np.all(np.isfinite(self.p)):
            raise SimulationError(f"reference ODE diverged at t = {t:.3f} s")
