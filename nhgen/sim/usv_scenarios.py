"""``nhgen simulate usv-setpoint`` and ``nhgen simulate usv-track`` (thesis Chapter 3).

Both run the generated control laws (``generated/usv/numpy/setpoint_smc.py``,
``tracking_smc.py``) at a fixed sample rate with zero-order hold on the full
nonlinear plant (:mod:`nhgen.sim.usv`), using :func:`nhgen.sim.common.run_zoh`.

* ``usv-setpoint --case 1|2`` -- Section 3.3.5, Figs. 3.3-3.10; ``--law power`` runs the same
  surfaces derived on the power-law drag form (``usv/setpoint_smc_power``, a study).
* ``usv-track --target line|circle`` -- Section 3.4, Figs. 3.11-3.12.

Options common to both: ``--saturate`` (propeller limits in the plant *and*
in the law, so later equations see the applied input), ``--rate HZ``,
``--duration S``, ``--drag power|linear`` (plant; usv-setpoint defaults to
linear, the drag of the PFL form (3.9)-(3.17) its law is derived on,
usv-track to power), ``--mismatch SEED``
(plant parameters drawn within the Table 3.2 bounds), ``--measure pose``
(camera-only: velocities estimated from noisy poses), ``--gain NAME=VALUE``
(validated against the controller file), ``--plot FILE``, ``--json FILE``.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
import sympy as sp

from ..errors import ArgumentError, ModelError, SimulationError
from ..model import load_model
from .common import (SimResult, VelocityEstimator, add_output_arguments, check_output_paths, format_state,
                     new_figure, positive_float, reach_time, rms, run_zoh, save_figure, wrap_angle,
                     write_json_result)
from .usv import STATE_NAMES, UsvPlant, generated, mismatched_parameters, pose_noise

#: Section 3.3.5: start (x, y, psi) and setpoint (x, y, psi), SI units and radians.
CASES = {
    "1": {"start": (0.47, 0.28, 0.0), "setpoint": (2.0, 2.0, math.radians(90.0)), "f_max": None,
          "duration": 15.0},
    "2": {"start": (1.78, 0.28, 0.0), "setpoint": (1.0, 2.5, math.radians(175.0)), "f_max": 1.8,
          "duration": 20.0},
}
#: setpoint laws: name -> (controller file, generated bundle).  "linear" is (3.20)-(3.29) on the
#: linear-drag PFL form (3.9)-(3.17); "power" the same surfaces on the power-law drag form (3.8).
SETPOINT_LAWS = {"linear": ("usv_setpoint", "setpoint_smc"), "power": ("usv_setpoint_power", "setpoint_smc_power")}
REACH_BAND = 1e-3      # a surface counts as reached once |s| stays below this
CONVERGED_WINDOW = 5.0  # s: a setpoint run has converged if the last 5 s stay inside 2 cm and 2 deg
TRACK_ENTRY_BAND = 0.05  # m: tracking convergence time = last entry into this band ...
TRACK_SETTLE = 2.0       # s: ... plus this settling margin; errors are reported after that time


# ----------------------------------------------------------------------------- parameters
def _param_vector(fn_spec, ctl, limits: dict):
    """Values for the generated law's ``params`` argument: nominal model values, file gains, limits."""
    arg = [a for a in fn_spec.inputs if a.is_parameters][0]
    vals = dict(zip((str(s) for s in arg.symbols), arg.nominal))
    for g in ctl.gains.values():
        vals[g.name] = g.value
    vals.update(limits)
    return tuple(vals[str(s)] for s in arg.symbols)


def _parse_gains(items):
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise ArgumentError("--gain", f"expected NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ArgumentError("--gain", f"{name.strip()}: not a number: {value!r}") from None
    return out


def _triple(text, argument, degrees_last=True):
    parts = text.split(",")
    if len(parts) != 3:
        raise ArgumentError(argument, f"expected X,Y,PSI_DEG, got {text!r}")
    try:
        v = [float(p) for p in parts]
    except ValueError:
        raise ArgumentError(argument, f"expected three numbers, got {text!r}") from None
    if not all(math.isfinite(a) for a in v):
        raise ArgumentError(argument, f"must be finite, got {text!r}")
    if degrees_last:
        v[2] = math.radians(v[2])
    return tuple(v)


def _pose_noise_arg(text):
    """``--pose-noise SIGMA_M,SIGMA_RAD``: two finite, nonnegative standard deviations."""
    parts = str(text).split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected SIGMA_M,SIGMA_RAD (two numbers), got {text!r}")
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers, got {text!r}") from None
    if not all(math.isfinite(a) and a >= 0 for a in v):
        raise argparse.ArgumentTypeError(f"standard deviations must be finite and >= 0, got {text!r}")
    return v


def _nonnegative_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (a random seed), got {text}")
    return v


def _nonnegative_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be finite and >= 0, got {text}")
    return v


def _check_duration(duration, dt, argument="--duration"):
    """At least ten control samples: the reports take differences and reach times."""
    if duration is not None and duration < 10 * dt:
        raise ArgumentError(argument, f"{duration:g} s is shorter than ten control samples ({10 * dt:g} s)")


def _check_in_workspace(pose, argument):
    model = load_model("usv")
    for name, val in zip(("x", "y"), pose[:2]):
        lo, hi = next(s.range for s in model.states if s.name == name)
        if not lo <= val <= hi:
            raise ArgumentError(argument, f"{name} = {val:g} m is outside the workspace [{lo:g}, {hi:g}] m "
                                          "declared in models/usv.toml: unreachable")


def _plant_and_measure(args, dt):
    params = mismatched_parameters(args.mismatch) if args.mismatch is not None else None
    plant = UsvPlant(params, drag=args.drag, saturate=args.saturate, f_max=getattr(args, "f_max", None))
    measure = None
    if args.measure == "pose":
        rng = np.random.default_rng(args.noise_seed)
        est = VelocityEstimator(dt, tau=args.velocity_filter)
        sp_, spsi = args.pose_noise

        def measure(t, x):
            pose = x[:3] + pose_noise(rng, sp_, spsi)
            return np.concatenate([pose, est(pose)])
    return plant, measure


def _common_arguments(p, drag_default="power"):
    p.add_argument("--saturate", action="store_true",
                   help="propeller limits |f| <= f_max, |T| <= T_max in the plant and in the law")
    p.add_argument("--rate", type=positive_float, default=100.0, metavar="HZ", help="control rate (default 100)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="simulated time")
    p.add_argument("--drag", choices=("power", "linear"), default=drag_default,
                   help=f"plant drag model (default {drag_default})")
    p.add_argument("--mismatch", type=_nonnegative_int, default=None, metavar="SEED",
                   help="plant parameters drawn within the Table 3.2 bounds with this seed")
    p.add_argument("--measure", choices=("state", "pose"), default="state",
                   help="pose: camera-only, velocities by differences (default: full state)")
    p.add_argument("--pose-noise", type=_pose_noise_arg, default=(0.002, 0.01),
                   metavar="SIGMA_M,SIGMA_RAD", help="pose noise with --measure pose (default 0.002,0.01)")
    p.add_argument("--noise-seed", type=_nonnegative_int, default=0)
    p.add_argument("--velocity-filter", type=_nonnegative_float, default=0.05, metavar="TAU",
                   help="low-pass time constant of the velocity estimate, s (default 0.05)")
    p.add_argument("--gain", action="append", metavar="NAME=VALUE", help="override a controller gain")
    add_output_arguments(p)


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("usv-setpoint", help="USV setpoint sliding-mode control, Section 3.3 (Figs. 3.3-3.10)")
    p.add_argument("--case", default=None, help="thesis case 1 or 2")
    p.add_argument("--start", default=None, metavar="X,Y,PSI_DEG", help="custom start pose (at rest)")
    p.add_argument("--setpoint", default=None, metavar="X,Y,PSI_DEG", help="custom setpoint")
    p.add_argument("--f-max", type=positive_float, default=None, metavar="N", help="surge force limit")
    p.add_argument("--law", choices=tuple(SETPOINT_LAWS), default=None,
                   help="setpoint law derived on the linear (default) or the power-law drag form (a study: "
                        "the power form does not converge, docs/usv.md)")
    # default plant: linear drag, the model (3.9)-(3.17) the setpoint law (3.20)-(3.29) is derived on;
    # --drag power is the model-mismatch study (docs/usv.md)
    _common_arguments(p, drag_default="linear")
    p.set_defaults(func=cmd_setpoint)

    q = subparsers.add_parser("usv-track", help="USV trajectory-tracking sliding-mode control, Section 3.4 "
                                                "(Figs. 3.11-3.12)")
    q.add_argument("--target", default="line", help="line or circle")
    q.add_argument("--speed", type=positive_float, default=0.2, metavar="M/S", help="target speed (default 0.2)")
    q.add_argument("--radius", type=positive_float, default=0.5, metavar="M", help="circle radius (default 0.5)")
    q.add_argument("--start", default=None, metavar="X,Y,PSI_DEG", help="vessel start pose (at rest)")
    q.add_argument("--integrals", choices=("surface", "zero"), default="surface",
                   help="initial integrals I1, I2: 'surface' puts s1 = s2 = 0 at t = 0 (default), 'zero' starts "
                        "them at 0")
    q.add_argument("--stop-on-singular", action="store_true",
                   help="stop at the first sample with |b| < eps_b instead of running on the guarded law")
    _common_arguments(q)
    q.set_defaults(func=cmd_track)


# ----------------------------------------------------------------------------- setpoint
@dataclass
class SetpointSetup:
    start: tuple
    setpoint: tuple
    duration: float
    f_max: float | None
    label: str


def setpoint_setup(case=None, start=None, setpoint=None, duration=None, f_max=None) -> SetpointSetup:
    if case is not None and (start is not None or setpoint is not None):
        raise ArgumentError("--case", "give either --case or --start/--setpoint, not both")
    if case is not None:
        if str(case) not in CASES:
            raise ArgumentError("--case", f"unknown case {case!r} (known: {', '.join(CASES)})")
        c = CASES[str(case)]
        return SetpointSetup(c["start"], c["setpoint"], duration or c["duration"],
                             f_max if f_max is not None else c["f_max"], f"usv-setpoint case {case}")
    if start is None or setpoint is None:
        raise ArgumentError("--case", "give --case 1|2, or both --start and --setpoint")
    s0 = _triple(start, "--start") if isinstance(start, str) else tuple(start)
    s1 = _triple(setpoint, "--setpoint") if isinstance(setpoint, str) else tuple(setpoint)
    _check_in_workspace(s0, "--start")
    _check_in_workspace(s1, "--setpoint")
    return SetpointSetup(s0, s1, duration or 20.0, f_max, "usv-setpoint")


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

    def __init__(self, start, setpoint, f_lim=None, T_lim=None, gains=None, approach=False, dwell=0.0,
                 law="linear"):
        from ..symbolic.smc import load_controller
        from ..symbolic.smc_laws import setpoint_function
        if law not in SETPOINT_LAWS:
            raise ArgumentError("--law", f"unknown setpoint law {law!r} ({', '.join(SETPOINT_LAWS)})")
        path, bundle = SETPOINT_LAWS[law]
        self.law = law
        self.ctl = load_controller(path, gains)
        g = self.ctl.gains
        # unsaturated plant: the law still bounds its own surge force at the f_lim gain
        f_lim = g["f_lim"].value if f_lim is None else f_lim
        T_lim = g["T_lim"].value if T_lim is None else T_lim
        self.fn = setpoint_function(path)
        self.fn_surge = setpoint_function(path, mode="surge")
        self.mod = generated(bundle)
        self._main_law = getattr(self.mod, self.fn.name)
        self._surge_law = getattr(self.mod, self.fn_surge.name)
        self.params = _param_vector(self.fn, self.ctl, {"f_lim": f_lim, "T_lim": T_lim})
        self.params_surge = _param_vector(self.fn_surge, self.ctl, {"f_lim": f_lim, "T_lim": T_lim})
        self.z5_switch = g["z5_switch"].value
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
        self.mode, self.mode_since = 0.0, -math.inf
        self.dwell = dwell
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
        want = 0.0 if abs(piv[0]) < self.z5_switch else 1.0
        # minimum dwell time in each mode of the hybrid law, so that noise on a measured
        # omega near z5_switch does not chatter between the two surge solves
        if want != self.mode and t - self.mode_since >= self.dwell - 1e-12:
            self.mode, self.mode_since = want, t
        mode = self.mode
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


def run_setpoint(case=None, start=None, setpoint=None, saturate=False, rate=100.0, duration=None, drag="linear",
                 mismatch=None, measure="state", pose_noise_=(0.002, 0.01), noise_seed=0, velocity_filter=0.05,
                 gains=None, f_max=None, progress=True, approach=None, law=None):
    from ..symbolic.smc import load_controller
    setup = setpoint_setup(case, start, setpoint, duration, f_max)
    # default law: (3.20)-(3.29) on the linear-drag PFL form; "power" (derived on the power-law form) does
    # not converge on either plant (docs/usv.md, open problems)
    law = "linear" if law is None else law
    if law not in SETPOINT_LAWS:
        raise ArgumentError("--law", f"unknown setpoint law {law!r} ({', '.join(SETPOINT_LAWS)})")
    if saturate:
        # slower heading and (3.26) gains under the propeller limits ([hybrid.saturated_gains]);
        # --gain still overrides them
        gains = {**load_controller(SETPOINT_LAWS[law][0]).hybrid.get("saturated_gains", {}), **(gains or {})}
        if duration is None:
            setup.duration = max(setup.duration, 40.0)
    args = argparse.Namespace(mismatch=mismatch, drag=drag, saturate=saturate, f_max=setup.f_max,
                              measure=measure, noise_seed=noise_seed, velocity_filter=velocity_filter,
                              pose_noise=pose_noise_)
    dt = 1.0 / rate
    _check_duration(setup.duration, dt)
    plant, meas = _plant_and_measure(args, dt)
    # the law's surge bound: the plant limit with --saturate (case 2: its own 1.8 N), else the f_lim gain.
    # Case 2's 1.8 N as the law limit without --saturate does not converge with the thesis gains (docs/usv.md).
    lim_f, lim_T = (plant.f_max, plant.T_max) if saturate else (None, None)
    if "Ts" in load_controller(SETPOINT_LAWS[law][0]).gains:
        # the sample time of the sampled finite-time law (3.26) is the control period; --gain Ts=... wins
        gains = {"Ts": dt, **(gains or {})}
    ctl = SetpointController(setup.start, setup.setpoint, lim_f, lim_T, gains,
                             approach=saturate if approach is None else approach,
                             dwell=load_controller(SETPOINT_LAWS[law][0]).hybrid.get("dwell", 0.0) if measure == "pose" else 0.0,
                             law=law)
    x0 = np.array([*setup.start, 0.0, 0.0, 0.0])
    res = run_zoh(plant.rhs, ctl, x0, setup.duration, dt, measure=meas, actuator=plant.actuator,
                  state_names=STATE_NAMES, label=setup.label, progress=progress)
    return setup, ctl, plant, res, setpoint_report(setup, ctl, plant, res)


def setpoint_report(setup, ctl, plant, res: SimResult) -> dict:
    t = res.t
    main = res.info["phase"] > 0.5
    t0 = float(t[np.argmax(main)])        # first sample of the law on the true setpoint
    s1, s2, s3, s4 = (res.info[k] for k in ("s1", "s2", "s3", "s4"))
    tau1 = reach_time(t, np.where(main, s1, np.inf), REACH_BAND, t0)
    tau2 = reach_time(t, np.where(main, np.maximum(np.abs(s3), np.abs(s4)), np.inf), REACH_BAND, t0)
    # the first pass of the law, before any re-trigger manoeuvre (tau1 above counts from the last one)
    first = t < (ctl.retrigger_times[0] if ctl.retrigger_times else np.inf)
    tau1_first = reach_time(t[first], np.where(main, s1, np.inf)[first], REACH_BAND, t0)
    xf = res.x[-1]
    pos_err = math.hypot(xf[0] - setup.setpoint[0], xf[1] - setup.setpoint[1])
    head_err = abs(float(wrap_angle(xf[2] - setup.setpoint[2])))
    win = t >= t[-1] - CONVERGED_WINDOW
    pos_win = np.hypot(res.x[win, 0] - setup.setpoint[0], res.x[win, 1] - setup.setpoint[1])
    head_win = np.abs(wrap_angle(res.x[win, 2] - setup.setpoint[2]))
    s1_0 = abs(s1[np.argmax(main)])
    gam, beta = ctl.ctl.gains["gamma1"].value, ctl.ctl.gains["beta1"].value
    return {
        "scenario": setup.label, "start": list(setup.start), "setpoint": list(setup.setpoint),
        "saturate": plant.saturate, "f_max": plant.f_max if plant.saturate else None,
        "T_max": plant.T_max if plant.saturate else None, "drag": plant.drag, "law": ctl.law,
        "rate_hz": 1.0 / (t[1] - t[0]), "duration": float(t[-1]),
        "tau1": tau1, "tau2": tau2, "reach_band": REACH_BAND, "tau1_first_pass": tau1_first, "main_start": t0,
        "tau1_analytic": t0 + s1_0 ** (1 - gam) / (beta * (1 - gam)),
        "final_position_error": pos_err, "final_heading_error_deg": math.degrees(head_err),
        "peak_force": float(np.max(np.abs(res.u[:, 0]))), "peak_moment": float(np.max(np.abs(res.u[:, 1]))),
        "peak_force_commanded": float(np.max(np.abs(res.u_cmd[:, 0]))),
        "peak_moment_commanded": float(np.max(np.abs(res.u_cmd[:, 1]))),
        "guard_samples": int(np.sum(res.info["status"] == 1)),
        "hybrid_switch_time": ctl.switch_time, "approach_end_time": ctl.approach_time,
        "approach_legs": list(ctl.approach_legs), "retrigger_times": list(ctl.retrigger_times),
        "law_f_lim": ctl.f_lim,
        # converged: inside 2 cm and 2 deg over the whole last CONVERGED_WINDOW of the run, not only at its end
        "converged": bool(np.all(pos_win < 0.02) and np.all(head_win < math.radians(2.0))),
        "converged_window": CONVERGED_WINDOW,
        "max_position_error_final_window": float(np.max(pos_win)),
    }


def plot_setpoint(res: SimResult, report: dict, path):
    fig, ax = new_figure(3, 2, figsize=(11, 10))
    x, y, psi = res.x[:, 0], res.x[:, 1], res.x[:, 2]
    a = ax[0, 0]
    a.plot(x, y, label="simulation")
    a.plot(*report["setpoint"][:2], "r*", ms=12, label="desired setpoint")
    a.plot(*report["start"][:2], "ko", label="start")
    a.set_xlabel("x (m)"), a.set_ylabel("y (m)"), a.set_aspect("equal", adjustable="datalim"), a.legend()
    a.set_title("path (Figs. 3.3, 3.7)")
    for i, (sig, lab, ref) in enumerate(((x, "x (m)", report["setpoint"][0]), (y, "y (m)", report["setpoint"][1]),
                                         (psi, "psi (rad)", report["setpoint"][2]))):
        a = ax[i, 1] if i < 2 else ax[1, 0]
        a.plot(res.t, sig)
        a.axhline(ref, color="r", ls="--", lw=0.8)
        a.set_ylabel(lab), a.set_xlabel("time (s)")
    ax[0, 1].set_title("global trajectories (Figs. 3.4, 3.8)")
    a = ax[2, 0]
    a.step(res.t, res.u[:, 0], where="post", label="surge force f (N)")
    a.step(res.t, res.u[:, 1] * 10, where="post", label="yaw moment T x 10 (N m)")
    a.set_xlabel("time (s)"), a.legend(), a.set_title("inputs (Figs. 3.5, 3.9)")
    a = ax[2, 1]
    for k in ("s1", "s2", "s3", "s4"):
        a.plot(res.t, res.info[k], label=k)
    for k in ("tau1", "tau2"):
        if report[k] is not None and math.isfinite(report[k]):
            a.axvline(report[k], color="k", ls=":", lw=0.8)
    a.set_xlabel("time (s)"), a.legend(), a.set_title("surfaces (Figs. 3.6, 3.10)")
    fig.suptitle(f"{report['scenario']}: tau1 = {report['tau1']:.2f} s, tau2 = {report['tau2']:.2f} s")
    save_figure(fig, path)


def cmd_setpoint(args) -> int:
    check_output_paths(args)
    setup = setpoint_setup(args.case, args.start, args.setpoint, args.duration, args.f_max)  # validate first
    del setup
    _, _, _, res, report = run_setpoint(args.case, args.start, args.setpoint, args.saturate, args.rate,
                                        args.duration, args.drag, args.mismatch, args.measure, args.pose_noise,
                                        args.noise_seed, args.velocity_filter, _parse_gains(args.gain),
                                        args.f_max, progress=not args.quiet, law=args.law)
    if args.json:
        write_json_result(args.json, report)
    if args.plot:
        plot_setpoint(res, report, args.plot)
    print(f"{report['scenario']}: tau1 = {report['tau1']:.3f} s (analytic {report['tau1_analytic']:.3f} s), "
          f"tau2 = {report['tau2']:.3f} s, final error {100 * report['final_position_error']:.2f} cm, "
          f"{report['final_heading_error_deg']:.2f} deg, peak |f| = {report['peak_force']:.3f} N, "
          f"peak |T| = {report['peak_moment']:.4f} N m")
    return 0


# ----------------------------------------------------------------------------- tracking
TARGETS = ("line", "circle")
_t = sp.Symbol("t", real=True)


def target_expressions(kind: str, speed: float = 0.1, radius: float = 0.5):
    """Target path (xt(t), yt(t)) as SymPy expressions; derivatives are taken symbolically."""
    if kind == "line":
        ang = math.radians(30.0)
        return 0.5 + speed * sp.cos(ang) * _t, 0.6 + speed * sp.sin(ang) * _t
    if kind == "circle":
        om = speed / radius
        return 1.0 + radius * sp.sin(om * _t), 1.0 - radius * sp.cos(om * _t)
    raise ArgumentError("--target", f"unknown target {kind!r} (known: {', '.join(TARGETS)})")


class TargetJet:
    """(xt, xt', xt'', xt''', yt, ...) at time t, from symbolic derivatives of the target path."""

    def __init__(self, xt, yt, order=3):
        exprs = [sp.diff(e, _t, k) for e in (xt, yt) for k in range(order + 1)]
        self.f = sp.lambdify(_t, exprs, modules="math")

    def __call__(self, t):
        return tuple(float(v) for v in self.f(t))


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
      the run (:func:`nhgen.sim.common.run_zoh`).
    * **Anti-windup.**  While an input is saturated and the surface pushes
      further into the limit, the corresponding integral is frozen
      (conditional integration).
    """

    def __init__(self, jet: TargetJet, dt, f_lim=1000.0, T_lim=1000.0, gains=None, stop_on_singular=False,
                 start_on_surface=True):
        from ..symbolic.smc import load_controller
        from ..symbolic.smc_laws import tracking_function
        self.ctl = load_controller("usv_tracking", gains)
        self.fn = tracking_function()
        self.mod = generated("tracking_smc")
        self.params = _param_vector(self.fn, self.ctl, {"f_lim": f_lim, "T_lim": T_lim})
        self.eps_b = self.ctl.gains["eps_b"].value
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
                _, s, _, _, _ = self.mod.tracking_law(y, np.zeros(2), tj, self.params)
                g = self.ctl.gains
                self.I = np.array([-s[0] / g["lambda1"].value, -s[1] / g["lambda2"].value ** 2])
        u, s, e, d, status = self.mod.tracking_law(y, self.I, tj, self.params)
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


def max_surge_speed(f_max=None) -> float:
    """Steady surge speed under the force f_max (nominal plant): d1 vx^a1 = f_max (3.4), (3.8)."""
    m = load_model("usv")
    f = m.limits["f_max"].value if f_max is None else f_max
    return (f / m.parameters["d1"].value) ** (1.0 / m.parameters["a1"].value)


def _check_target_speed(speed, saturate):
    """The reference (2.12) moves at the target speed once the gap has closed: the vessel must be able to
    hold it with the propellers' f_max (always, not only with --saturate: f_max is the physical thrust)."""
    vmax = max_surge_speed()
    if not (math.isfinite(speed) and 0 < speed < vmax):
        raise ArgumentError("--speed", f"target speed {speed:g} m/s is unreachable: the vessel's steady surge speed "
                                       f"under f_max is {vmax:.3f} m/s (d1 vx^a1 = f_max)")


def run_track(target="line", speed=0.2, radius=0.5, start=None, saturate=False, rate=100.0, duration=None,
              drag="power", mismatch=None, measure="state", pose_noise_=(0.002, 0.01), noise_seed=0,
              velocity_filter=0.05, gains=None, progress=True, stop_on_singular=False, start_on_surface=True):
    xt, yt = target_expressions(target, speed, radius)
    jet = TargetJet(xt, yt)
    if start is None:
        start = (0.4, 0.5, math.radians(30.0)) if target == "line" else (1.0, 0.4, 0.0)
    elif isinstance(start, str):
        start = _triple(start, "--start")
    _check_in_workspace(start, "--start")
    duration = duration or (40.0 if target == "line" else 60.0)
    _check_duration(duration, 1.0 / rate)
    _check_target_speed(speed, saturate)
    args = argparse.Namespace(mismatch=mismatch, drag=drag, saturate=saturate, f_max=None, measure=measure,
                              noise_seed=noise_seed, velocity_filter=velocity_filter, pose_noise=pose_noise_)
    dt = 1.0 / rate
    plant, meas = _plant_and_measure(args, dt)
    lim_f, lim_T = (plant.f_max, plant.T_max) if saturate else (1000.0, 1000.0)
    ctl = TrackingController(jet, dt, lim_f, lim_T, gains, stop_on_singular, start_on_surface)
    x0 = np.array([*start, 0.0, 0.0, 0.0])
    label = f"usv-track {target}"
    res = run_zoh(plant.rhs, ctl, x0, duration, dt, measure=meas, actuator=plant.actuator,
                  state_names=STATE_NAMES, label=label, progress=progress)
    return ctl, plant, res, track_report(label, target, plant, ctl, res)


def track_report(label, target, plant, ctl, res) -> dict:
    """RMS and maximum position error after convergence (the time after which the
    error stays inside the 5 cm band, plus a 2 s settling margin), over the last half of the run, peak inputs,
    and how close ``b`` (3.50) came to its singular set."""
    t = res.t
    err = np.hypot(res.x[:, 0] - res.info["xt"], res.x[:, 1] - res.info["yt"])
    # convergence time defined independently of the reported errors: the error stays within
    # TRACK_ENTRY_BAND from t_entry on; the max / RMS are measured from t_entry + TRACK_SETTLE, so they can
    # exceed any band (and fail a test)
    t_entry = reach_time(t, err, TRACK_ENTRY_BAND)
    t_conv = t_entry + TRACK_SETTLE if math.isfinite(t_entry) and t_entry + TRACK_SETTLE <= t[-1] else math.nan
    after = t >= (t_conv if math.isfinite(t_conv) else t[-1] / 2)
    late = t >= t[-1] / 2
    bmin = float(np.min(np.abs(res.info["b"])))
    return {
        "scenario": label, "target": target, "saturate": plant.saturate, "drag": plant.drag,
        "rate_hz": 1.0 / (t[1] - t[0]), "duration": float(t[-1]),
        "convergence_time": t_conv, "convergence_entry_time": t_entry, "convergence_band": TRACK_ENTRY_BAND,
        "convergence_settle_margin": TRACK_SETTLE,
        "rms_position_error": rms(err[after]), "max_position_error": float(np.max(err[after])),
        "rms_position_error_last_half": rms(err[late]), "max_position_error_last_half": float(np.max(err[late])),
        "final_position_error": float(err[-1]),
        "peak_force": float(np.max(np.abs(res.u[:, 0]))), "peak_moment": float(np.max(np.abs(res.u[:, 1]))),
        "peak_force_commanded": float(np.max(np.abs(res.u_cmd[:, 0]))),
        "peak_moment_commanded": float(np.max(np.abs(res.u_cmd[:, 1]))),
        "min_abs_b": bmin, "b_near_zero": bool(bmin < 10 * ctl.eps_b), "eps_b": ctl.eps_b,
        "guard_samples": int(ctl.singular_samples),
        "first_guard": None if ctl.first_singular is None else
        {"t": ctl.first_singular[0], "state": ctl.first_singular[1]},
        "start_on_surface": ctl.start_on_surface,
        "converged": bool(math.isfinite(t_conv)),
    }


def plot_track(res, report, path):
    fig, ax = new_figure(2, 2, figsize=(11, 8))
    a = ax[0, 0]
    a.plot(res.info["xt"], res.info["yt"], "r--", label="target")
    a.plot(res.x[:, 0], res.x[:, 1], label="USV")
    a.set_aspect("equal", adjustable="datalim"), a.legend(), a.set_xlabel("x (m)"), a.set_ylabel("y (m)")
    a.set_title("path (Figs. 3.11, 3.12)")
    a = ax[0, 1]
    a.step(res.t, res.u[:, 0], where="post", label="f (N)")
    a.step(res.t, res.u[:, 1] * 10, where="post", label="T x 10 (N m)")
    a.legend(), a.set_xlabel("time (s)"), a.set_title("control input")
    a = ax[1, 0]
    err = np.hypot(res.x[:, 0] - res.info["xt"], res.x[:, 1] - res.info["yt"])
    a.semilogy(res.t, np.maximum(err, 1e-6)), a.set_xlabel("time (s)"), a.set_ylabel("position error (m)")
    a = ax[1, 1]
    a.plot(res.t, res.info["s1"], label="s1"), a.plot(res.t, res.info["s2"], label="s2")
    a.plot(res.t, res.info["b"], label="b"), a.legend(), a.set_xlabel("time (s)")
    save_figure(fig, path)


def cmd_track(args) -> int:
    check_output_paths(args)
    if args.target not in TARGETS:
        raise ArgumentError("--target", f"unknown target {args.target!r} (known: {', '.join(TARGETS)})")
    _, _, res, report = run_track(args.target, args.speed, args.radius, args.start, args.saturate, args.rate,
                                  args.duration, args.drag, args.mismatch, args.measure, args.pose_noise,
                                  args.noise_seed, args.velocity_filter, _parse_gains(args.gain),
                                  progress=not args.quiet, stop_on_singular=args.stop_on_singular,
                                  start_on_surface=args.integrals == "surface")
    if args.json:
        write_json_result(args.json, report)
    if args.plot:
        plot_track(res, report, args.plot)
    print(f"{report['scenario']}: converged at {report['convergence_time']:.2f} s, RMS error "
          f"{1000 * report['rms_position_error']:.2f} mm, max {1000 * report['max_position_error']:.2f} mm, "
          f"peak |f| = {report['peak_force']:.3f} N, |T| = {report['peak_moment']:.4f} N m, "
          f"min |b| = {report['min_abs_b']:.3f} ({report['guard_samples']} guarded samples)")
    return 0


__all__ = ["register_scenarios", "run_setpoint", "run_track", "CASES", "ModelError"]
