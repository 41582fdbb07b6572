"""USV controllers of thesis Chapter 3 on the generated laws (no SymPy).

* :class:`SetpointController` -- the generated setpoint law (3.20)-(3.29)
  (``usv/setpoint_smc``: ``setpoint_law`` and the hybrid ``surge_law``) and its
  supervisor (Section 3.3.4), with the gains and ``[hybrid]`` settings of the
  bundle's manifest.
* :class:`TrackingController` -- the generated tracking law (3.30)-(3.56)
  (``usv/tracking_smc``) with its integral states (3.35), (3.44).
* :class:`TargetJet`, :func:`target_path` -- the target paths of Section 3.4
  (line and circle) and their time derivatives to third order, in closed form.
"""
from __future__ import annotations

import math
import numpy as np

from ...errors import ArgumentError, SimulationError
from ..bundles import bundle
from ..loop import format_state, wrap_angle

#: state names of the USV laws' state argument (3.1)-(3.8)
STATE_NAMES = ("x", "y", "psi", "vx", "vy", "omega")
from .gains import ControllerSettings

__all__ = ["SetpointController", "TrackingController", "TargetJet", "target_path", "target_expressions",
           "LinearAxis", "HarmonicAxis", "TARGETS", "setpoint_bundle", "tracking_bundle"]


def setpoint_bundle():
    """The generated setpoint law ``usv/setpoint_smc`` (3.20)-(3.29) of the current project."""
    return bundle("usv", "setpoint_smc")


def tracking_bundle():
    """The generated tracking law ``usv/tracking_smc`` (3.30)-(3.56) of the current project."""
    return bundle("usv", "tracking_smc")


# ----------------------------------------------------------------------------- setpoint
class SetpointController:
    """The generated setpoint law plus its supervisor (Section 3.3.4).

    * **Equal headings.**  With ``|z1| < z1_min`` at rest the surge law cannot
      act (z1 = z5 = 0 for all time).  The supervisor first turns in place to
      ``psis +- perturbation`` (towards the bearing of the setpoint) by running
      the same law with the current position as setpoint.  It switches to the
      true setpoint once the heading is within ``switch_tolerance *
      perturbation`` of the perturbed one.
    * **Surge mode near z5 = 0.**  While ``|z5| < z5_switch`` the generated
      ``surge_law`` reaches s2 directly; (3.26) divides by ``mr z5``.
    * **Re-trigger (the return for s3).**  s3 = dr z3 + z4 moves only while
      the vessel turns (s3dot = -mr z5 s2, (3.24)).  When the heading has
      converged (``|z1| < z1_min``, surge mode) but the lateral error is still
      ``|z3| > retrigger_z3`` and the vessel has settled
      (``|vx|, |vy| < settle_speed``), the equal-headings manoeuvre is run again
      from the current position, at most ``max_retriggers`` times.  The turn
      back gives (3.26) the z5 it needs to remove the residual of s3.
    * **Approach (hybrid start, on by default with saturation).**  Under the
      propeller limits (3.26) cannot follow its finite-time trajectory for a
      large lateral error: it asks for surge forces far above ``f_max`` while
      z5 is small, and z5 decays before s3 is reached.  With ``approach`` the
      law first runs towards ``(xs, ys, bearing)``, the setpoint with the
      heading that faces it from the start, so that z3 = 0 and s3 = 0 there
      and only the surge surface s2 has work to do.  Within
      ``approach_radius`` of the setpoint it switches to the true setpoint,
      and (3.26) only has a small position error left.
    """

    def __init__(self, start, setpoint, f_lim=None, T_lim=None, gains=None, approach=False, dwell=0.0):
        b = setpoint_bundle()
        self.law = "linear"
        self.ctl = ControllerSettings(b, gains)
        # unsaturated plant: the law still bounds its own surge force at the f_lim gain
        f_lim = self.ctl["f_lim"] if f_lim is None else f_lim
        T_lim = self.ctl["T_lim"] if T_lim is None else T_lim
        self.fn = b.function("setpoint_law")
        self.fn_surge = b.function("surge_law")
        self.mod = b.module
        self._main_law = self.fn.impl
        self._surge_law = self.fn_surge.impl
        # one parameter layout for both functions of the bundle
        self.params = self.params_surge = self.ctl.param_vector({"f_lim": f_lim, "T_lim": T_lim})
        self.z5_switch = self.ctl[b.manifest["supervisor"]["threshold"]]   # [hybrid.switch] threshold
        self.f_lim, self.T_lim = f_lim, T_lim
        self.setpoint = tuple(setpoint)
        self.hy = hy = self.ctl.hybrid
        self.phase = "main"
        self.active = self.setpoint
        self.switch_time = None
        self.retrigger_times = []
        self.singular_samples = 0
        self.z1_min = hy.get("z1_min", 0.05)
        self.approach_time = None
        self.approach_legs = []
        # the hybrid law's mode switch is the generated one (usv/setpoint_smc hybrid_step, from the
        # controller file's [hybrid.switch]), the same code the NXT app runs: the dwell in control steps
        self._hybrid_step = self.mod.hybrid_step
        self.dwell = dwell
        self.dwell_steps = int(math.ceil(dwell / self.ctl["Ts"] - 1e-9)) if dwell > 0 else 0
        self.mode_int, self.mode_steps = 0, self.dwell_steps      # surge mode, free to leave
        self.mode = 0.0
        dist = math.hypot(setpoint[0] - start[0], setpoint[1] - start[1])
        if approach and dist > hy.get("approach_radius", 0.03):
            self.phase = "approach"
            self.active = (setpoint[0], setpoint[1], math.atan2(setpoint[1] - start[1], setpoint[0] - start[0]))
        elif abs(wrap_angle(start[2] - setpoint[2])) < self.z1_min and dist > 1e-3:
            self._perturb(start)

    def _perturb(self, pose):
        sp_ = self.setpoint
        bearing = math.atan2(sp_[1] - pose[1], sp_[0] - pose[0])
        side = 1.0 if wrap_angle(bearing - sp_[2]) >= 0 else -1.0
        self.delta = side * self.hy.get("perturbation", 0.5)
        self.phase = "perturb"
        self.active = (pose[0], pose[1], sp_[2] + self.delta)
        self.tol = self.hy.get("switch_tolerance", 0.1) * abs(self.delta)

    def _retrigger_due(self, y):
        if self.phase != "main" or len(self.retrigger_times) >= self.hy.get("max_retriggers", 0):
            return False
        xs, ys, psis = self.setpoint
        z1 = wrap_angle(y[2] - psis)
        z3 = -(y[0] - xs) * math.sin(y[2]) + (y[1] - ys) * math.cos(y[2])     # (3.11)
        v = self.hy.get("settle_speed", 0.005)
        return (abs(z1) < self.z1_min and abs(y[5]) < self.z5_switch and abs(z3) > self.hy.get("retrigger_z3", 0.005)
                and abs(y[3]) < v and abs(y[4]) < v)

    def __call__(self, t, y, k):
        if self.phase == "approach":
            dist = math.hypot(y[0] - self.setpoint[0], y[1] - self.setpoint[1])
            v = self.hy.get("settle_speed", 0.005)
            if (dist >= self.hy.get("approach_radius", 0.03) and len(self.approach_legs) < self.hy.get("approach_legs", 0)
                    and abs(y[3]) < v and abs(y[4]) < v and abs(y[5]) < self.z5_switch
                    and abs(wrap_angle(y[2] - self.active[2])) < self.z1_min):
                # stopped short (sway drift in the turn left a lateral offset): a new leg from here
                self.approach_legs.append(t)
                self.active = (self.setpoint[0], self.setpoint[1],
                               math.atan2(self.setpoint[1] - y[1], self.setpoint[0] - y[0]))
            elif dist < self.hy.get("approach_radius", 0.03) or (
                    abs(y[3]) < v and abs(y[4]) < v and abs(y[5]) < self.z5_switch
                    and abs(wrap_angle(y[2] - self.active[2])) < self.z1_min):
                self.phase, self.active, self.approach_time = "main", self.setpoint, t
                if abs(wrap_angle(y[2] - self.setpoint[2])) < self.z1_min:
                    self._perturb(y)
        elif self.phase == "perturb" and abs(wrap_angle(y[2] - self.active[2])) < self.tol:
            self.phase, self.active = "main", self.setpoint
            if self.switch_time is None:
                self.switch_time = t
        elif self._retrigger_due(y):
            self.retrigger_times.append(t)
            self._perturb(y)
        sp_ = self.active
        # heading error wrapped to (-pi, pi] before it enters z1 (3.11)
        psis = y[2] - wrap_angle(y[2] - sp_[2])
        args = (y, (sp_[0], sp_[1], psis))
        u, s, piv, status = self._main_law(*args, self.params)
        # surge mode while |z5| < z5_switch, each mode held for the dwell, so that noise on a
        # measured omega near z5_switch does not chatter between the two surge solves
        self.mode_int, self.mode_steps = self._hybrid_step(self.mode_int, self.mode_steps, piv[0], self.z5_switch,
                                                           self.dwell_steps)
        self.mode = mode = float(self.mode_int)
        if mode == 0.0:
            # hybrid law: near z5 = 0 the surge input reaches s2 directly (surge mode)
            u, s, piv, status = self._surge_law(*args, self.params_surge)
        if status == 2:
            law = f"{self.fn_surge.name} (surge mode)" if mode == 0.0 else f"{self.fn.name} ((3.21), (3.26))"
            raise SimulationError(f"usv-setpoint: {law} returned non-finite values (status 2) at t = {t:.3f} s; "
                                  f"surfaces s1..s4 = {np.asarray(s).tolist()}, z5 = {piv[0]}; measured state "
                                  f"{format_state(y, STATE_NAMES)}")
        if status == 1:
            self.singular_samples += 1
        return np.array(u), {"s1": s[0], "s2": s[1], "s3": s[2], "s4": s[3], "z5": piv[0], "mode": mode,
                             "status": status, "phase": 1.0 if self.phase == "main" else 0.0}


# ----------------------------------------------------------------------------- target paths
TARGETS = ("line", "circle")


class LinearAxis:
    """One coordinate ``p(t) = p0 + v t`` of a target path, with its derivatives."""

    def __init__(self, p0: float, v: float):
        self.p0, self.v = float(p0), float(v)

    def jet(self, t: float, order: int = 3) -> tuple[float, ...]:
        return (self.p0 + self.v * t, self.v, *([0.0] * (order - 1)))[:order + 1]


class HarmonicAxis:
    """One coordinate ``p(t) = c + a sin(w t) + b cos(w t)`` of a target path.

    Its k-th derivative is ``a_k sin(w t) + b_k cos(w t)`` with
    ``(a_{k+1}, b_{k+1}) = (-w b_k, w a_k)``: closed form, to any order."""

    def __init__(self, c: float, a: float, b: float, w: float):
        self.c, self.a, self.b, self.w = float(c), float(a), float(b), float(w)

    def jet(self, t: float, order: int = 3) -> tuple[float, ...]:
        s, co = math.sin(self.w * t), math.cos(self.w * t)
        a, b = self.a, self.b
        out = [self.c + a * s + b * co]
        for _ in range(order):
            a, b = -self.w * b, self.w * a
            out.append(a * s + b * co)
        return tuple(out)


def target_expressions(kind: str, speed: float = 0.1, radius: float = 0.5):
    """The two coordinates ``(xt(t), yt(t))`` of a Section 3.4 target path, as closed-form axes.

    line: from (0.5, 0.6) m at 30 deg and ``speed``; circle: centre (1, 1) m, ``radius``,
    counter-clockwise at ``speed`` from (1, 1 - radius)."""
    if kind == "line":
        ang = math.radians(30.0)
        return LinearAxis(0.5, speed * math.cos(ang)), LinearAxis(0.6, speed * math.sin(ang))
    if kind == "circle":
        om = speed / radius
        return HarmonicAxis(1.0, radius, 0.0, om), HarmonicAxis(1.0, 0.0, -radius, om)
    raise ArgumentError("--target", f"unknown target {kind!r} (known: {', '.join(TARGETS)})")


class TargetJet:
    """``(xt, xt', xt'', xt''', yt, yt', yt'', yt''')`` at time t, the layout of the tracking law's
    ``target`` argument, from the closed-form axes of :func:`target_expressions`."""

    def __init__(self, xt, yt, order=3):
        self.xt, self.yt, self.order = xt, yt, order

    def __call__(self, t):
        return (*self.xt.jet(t, self.order), *self.yt.jet(t, self.order))


def target_path(kind: str, speed: float = 0.1, radius: float = 0.5) -> TargetJet:
    return TargetJet(*target_expressions(kind, speed, radius))


# ----------------------------------------------------------------------------- tracking
class TrackingController:
    """The generated tracking law with its integral states (3.35), (3.44).

    * **Start on the surfaces.**  At the first sample the integrals are set so
      that ``s1 = e_vx + lambda1 I1`` and ``s2 = e_vy_d + 2 lambda2 e_vy +
      lambda2^2 I2`` are zero.  The integral terms of (3.35) and (3.44) exist
      only to remove a steady error, so their initial value is free.  On
      ``s1 = 0``, ``e_vx`` then decays as ``e^(-lambda1 t)`` from its
      initial value without changing sign: the surge speed approaches the
      reference from below and never overshoots it.  That keeps the vessel
      out of the singular set ``b = m22 vrx - m11 vx = 0`` (3.50), which
      an overshoot ``vx > (m22/m11) vrx = 1.22 vrx`` would cross.  A start
      from ``I = 0`` lets the integral wind up during the reaching phase and
      drives exactly that overshoot.
    * **Guard, do not stop.**  The generated law divides by
      ``guard(b, eps_b)``, so it stays bounded near ``b = 0`` (status 1).
      The run goes on; how often and how closely ``b`` came near zero is
      reported.  ``stop_on_singular=True`` stops at the first guarded sample
      instead.  Real divergence (non-finite or runaway state) always stops
      the run (:func:`nhgen.sim.loop.run_zoh`).
    * **Anti-windup.**  While an input is saturated and the surface pushes
      further into the limit, the corresponding integral is frozen
      (conditional integration).
    """

    def __init__(self, jet: TargetJet, dt, f_lim=1000.0, T_lim=1000.0, gains=None, stop_on_singular=False,
                 start_on_surface=True):
        b = tracking_bundle()
        self.ctl = ControllerSettings(b, gains)
        self.fn = b.function("tracking_law")
        self.mod = b.module
        self._law = self.fn.impl
        self.params = self.ctl.param_vector({"f_lim": f_lim, "T_lim": T_lim})
        self.eps_b = self.ctl["eps_b"]
        self.jet, self.dt, self.f_lim, self.T_lim = jet, dt, f_lim, T_lim
        self.I = np.zeros(2)
        self.stop_on_singular = stop_on_singular
        self.start_on_surface = start_on_surface
        self._started = False
        self.singular_samples = 0
        self.first_singular = None

    def __call__(self, t, y, k):
        tj = self.jet(t)
        if not self._started:
            self._started = True
            if self.start_on_surface:
                _, s, _, _, _ = self._law(y, np.zeros(2), tj, self.params)
                self.I = np.array([-s[0] / self.ctl["lambda1"], -s[1] / self.ctl["lambda2"] ** 2])
        u, s, e, d, status = self._law(y, self.I, tj, self.params)
        if status == 2:
            raise SimulationError(f"usv-track: tracking_law returned non-finite values (status 2) at t = {t:.3f} s; "
                                  f"surfaces s1 (3.35), s2 (3.44) = {np.asarray(s).tolist()}, b = {d[0]}; "
                                  f"measured state {format_state(y, STATE_NAMES)}")
        b = d[0]
        if abs(b) < self.eps_b:
            self.singular_samples += 1
            if self.first_singular is None:
                self.first_singular = (t, format_state(y, STATE_NAMES))
            if self.stop_on_singular:
                raise SimulationError(f"usv-track: singular set b = m22 vrx - m11 vx = {b:.3g} (|b| < eps_b = "
                                      f"{self.eps_b:g}) at t = {t:.3f} s: the lateral surface s2 cannot be "
                                      f"controlled; state {format_state(y, STATE_NAMES)}")
        for i, (lim, ui) in enumerate(((self.f_lim, u[0]), (self.T_lim, u[1]))):
            if abs(ui) >= lim * (1 - 1e-9) and np.sign(s[i]) == np.sign(e[i]):
                continue                                   # anti-windup: hold the integral
            self.I[i] += self.dt * e[i]
        return np.array(u), {"s1": s[0], "s2": s[1], "b": b, "k1": d[1], "k2": d[2], "xt": tj[0],
                             "yt": tj[4], "status": status}
