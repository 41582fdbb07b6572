"""``nhgen simulate usv-setpoint`` and ``nhgen simulate usv-track`` (thesis Chapter 3).

Both run the generated control laws (``usv/setpoint_smc``, ``usv/tracking_smc``,
loaded through :mod:`nhgen.runtime`) at a fixed sample rate with zero-order
hold on the full nonlinear plant (:mod:`nhgen.sim.plants.usv`), using
:func:`nhgen.sim.loop.run_zoh`.  No SymPy is imported.

* ``usv-setpoint --case 1|2`` (default 1) -- Section 3.3.5, Figs. 3.3-3.10.
* ``usv-track --target line|circle`` -- Section 3.4, Figs. 3.11-3.12.

Options common to both: ``--saturate`` (propeller limits in the plant *and*
in the law, so later equations see the applied input), ``--rate HZ``,
``--duration S``, ``--drag power|linear`` (plant; usv-setpoint defaults to
linear, the drag of the PFL form (3.9)-(3.17) its law is derived on,
usv-track to power, the full plant (3.8) its law is derived on),
``--mismatch SEED`` (plant parameters drawn within the Table 3.2 bounds),
``--measure pose`` (camera-only: velocities estimated from noisy poses),
``--gain NAME=VALUE`` (validated against the bundle's manifest), ``--plot
FILE``, ``--json FILE``.  Exit code 0 when the run converged, 1 when it did
not, 2 for bad input.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from ...errors import ArgumentError
from ..controllers.gains import ControllerSettings, parse_gain_items
from ..controllers.usv import (TARGETS, SetpointController, TargetJet, TrackingController, setpoint_bundle,
                               target_expressions, target_path)
from ..loop import SimResult, VelocityEstimator, check_steps, not_reached, reach_time, rms, run_zoh, wrap_angle
from ..output import (add_output_arguments, check_output_paths, exit_code, nonnegative_float, nonnegative_int,
                      positive_float, write_json_result)
from ..plants.usv import (STATE_NAMES, UsvPlant, max_surge_speed, max_yaw_rate, mismatched_parameters,
                          pose_noise, workspace)

__all__ = ["register_scenarios", "run_setpoint", "run_track", "setpoint_setup", "setpoint_report", "track_report",
           "CASES", "SetpointController", "TrackingController", "TargetJet", "target_expressions", "target_path",
           "cmd_setpoint", "cmd_track", "DRAG_DEFAULTS"]

#: Section 3.3.5: start (x, y, psi) and setpoint (x, y, psi), SI units and radians.
CASES = {
    "1": {"start": (0.47, 0.28, 0.0), "setpoint": (2.0, 2.0, math.radians(90.0)), "f_max": None,
          "duration": 15.0},
    "2": {"start": (1.78, 0.28, 0.0), "setpoint": (1.0, 2.5, math.radians(175.0)), "f_max": 1.8,
          "duration": 20.0},
}
DEFAULT_CASE = "1"
REACH_BAND = 1e-3      # a surface counts as reached once |s| stays below this
CONVERGED_WINDOW = 5.0  # s: a setpoint run has converged if the last 5 s stay inside 2 cm and 2 deg
TRACK_ENTRY_BAND = 0.05  # m: tracking convergence time = last entry into this band ...
TRACK_SETTLE = 2.0       # s: ... plus this settling margin; errors are reported after that time
#: plant drag per scenario, and why
DRAG_DEFAULTS = {
    "usv-setpoint": ("linear", "the PFL form (3.9)-(3.17) the setpoint law is derived on; power: "
                               "model-mismatch study"),
    "usv-track": ("power", "the full plant (3.8) the tracking law is derived on"),
}
#: floats recorded per sample (t, x, y, u_cmd, u, diagnostics) for the memory bound
_FLOATS_PER_STEP = 1 + 6 + 6 + 2 + 2 + 8


# ----------------------------------------------------------------------------- arguments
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


def _check_duration(duration, dt, argument="--duration"):
    """At least ten control samples (the reports take differences and reach times), at most MAX_STEPS."""
    if duration is not None and duration < 10 * dt:
        raise ArgumentError(argument, f"{duration:g} s is shorter than ten control samples ({10 * dt:g} s)")
    check_steps(duration, 1.0 / dt, floats_per_step=_FLOATS_PER_STEP, argument=argument)


def _check_in_workspace(pose, argument):
    for name, val in zip(("x", "y"), pose[:2]):
        lo, hi = workspace()[name]
        if not lo <= val <= hi:
            raise ArgumentError(argument, f"{name} = {val:g} m is outside the workspace [{lo:g}, {hi:g}] m "
                                          "declared in the usv model: unreachable")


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


def _common_arguments(p, scenario):
    drag_default, why = DRAG_DEFAULTS[scenario]
    p.add_argument("--saturate", action="store_true",
                   help="propeller limits |f| <= f_max, |T| <= T_max in the plant and in the law")
    p.add_argument("--rate", type=positive_float, default=100.0, metavar="HZ", help="control rate (default 100)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="simulated time (at most duration x rate = 500000 control steps)")
    p.add_argument("--drag", choices=("power", "linear"), default=drag_default,
                   help=f"plant drag model (default {drag_default}: {why})")
    p.add_argument("--mismatch", type=nonnegative_int, default=None, metavar="SEED",
                   help="plant parameters drawn within the Table 3.2 bounds with this seed")
    p.add_argument("--measure", choices=("state", "pose"), default="state",
                   help="pose: camera-only, velocities by differences (default: full state)")
    p.add_argument("--pose-noise", type=_pose_noise_arg, default=(0.002, 0.01),
                   metavar="SIGMA_M,SIGMA_RAD", help="pose noise with --measure pose (default 0.002,0.01)")
    p.add_argument("--noise-seed", type=nonnegative_int, default=0)
    p.add_argument("--velocity-filter", type=nonnegative_float, default=0.05, metavar="TAU",
                   help="low-pass time constant of the velocity estimate, s (default 0.05)")
    p.add_argument("--gain", action="append", metavar="NAME=VALUE",
                   help="override a controller gain (names: the bundle's manifest)")
    add_output_arguments(p)


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("usv-setpoint", help="USV setpoint sliding-mode control, Section 3.3 (Figs. 3.3-3.10)")
    p.add_argument("--case", choices=tuple(CASES), default=None,
                   help=f"thesis case (default {DEFAULT_CASE} unless --start and --setpoint are given)")
    p.add_argument("--start", default=None, metavar="X,Y,PSI_DEG", help="custom start pose (at rest)")
    p.add_argument("--setpoint", default=None, metavar="X,Y,PSI_DEG", help="custom setpoint")
    p.add_argument("--f-max", type=positive_float, default=None, metavar="N", help="surge force limit")
    _common_arguments(p, "usv-setpoint")
    p.set_defaults(func=cmd_setpoint)

    q = subparsers.add_parser("usv-track", help="USV trajectory-tracking sliding-mode control, Section 3.4 "
                                                "(Figs. 3.11-3.12)")
    q.add_argument("--target", default="line", help="line or circle (default line)")
    q.add_argument("--speed", type=positive_float, default=0.2, metavar="M/S", help="target speed (default 0.2)")
    q.add_argument("--radius", type=positive_float, default=0.5, metavar="M",
                   help="circle radius (default 0.5); the circle must lie in the workspace and its turn rate "
                        "speed/radius stay below the steady yaw rate under T_max")
    q.add_argument("--start", default=None, metavar="X,Y,PSI_DEG", help="vessel start pose (at rest)")
    q.add_argument("--integrals", choices=("surface", "zero"), default="surface",
                   help="initial integrals I1, I2: 'surface' puts s1 = s2 = 0 at t = 0 (default), 'zero' starts "
                        "them at 0")
    q.add_argument("--stop-on-singular", action="store_true",
                   help="stop at the first sample with |b| < eps_b instead of running on the guarded law")
    _common_arguments(q, "usv-track")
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
    if case is None and start is None and setpoint is None:
        case = DEFAULT_CASE
    if case is not None:
        if str(case) not in CASES:
            raise ArgumentError("--case", f"unknown case {case!r} (known: {', '.join(CASES)})")
        c = CASES[str(case)]
        return SetpointSetup(c["start"], c["setpoint"], duration or c["duration"],
                             f_max if f_max is not None else c["f_max"], f"usv-setpoint case {case}")
    if start is None or setpoint is None:
        raise ArgumentError("--setpoint" if start is not None else "--start",
                            "give both --start and --setpoint, or --case 1|2")
    s0 = _triple(start, "--start") if isinstance(start, str) else tuple(start)
    s1 = _triple(setpoint, "--setpoint") if isinstance(setpoint, str) else tuple(setpoint)
    _check_in_workspace(s0, "--start")
    _check_in_workspace(s1, "--setpoint")
    return SetpointSetup(s0, s1, duration or 20.0, f_max, "usv-setpoint")


def run_setpoint(case=None, start=None, setpoint=None, saturate=False, rate=100.0, duration=None, drag="linear",
                 mismatch=None, measure="state", pose_noise_=(0.002, 0.01), noise_seed=0, velocity_filter=0.05,
                 gains=None, f_max=None, progress=True, approach=None):
    setup = setpoint_setup(case, start, setpoint, duration, f_max)
    # the controller's [hybrid] settings: the saturated gains and the dwell time
    hybrid = ControllerSettings(setpoint_bundle(), gains).hybrid
    if saturate:
        # slower heading and (3.26) gains under the propeller limits ([hybrid.saturated_gains]);
        # --gain still overrides them
        gains = {**hybrid.get("saturated_gains", {}), **(gains or {})}
        if duration is None:
            setup.duration = max(setup.duration, 40.0)
    dt = 1.0 / rate
    _check_duration(setup.duration, dt)
    args = argparse.Namespace(mismatch=mismatch, drag=drag, saturate=saturate, f_max=setup.f_max,
                              measure=measure, noise_seed=noise_seed, velocity_filter=velocity_filter,
                              pose_noise=pose_noise_)
    plant, meas = _plant_and_measure(args, dt)
    # the law's surge bound: the plant limit with --saturate (case 2: its own 1.8 N), else the f_lim gain.
    # Case 2's 1.8 N as the law limit without --saturate does not converge with the thesis gains (docs/usv.md).
    lim_f, lim_T = (plant.f_max, plant.T_max) if saturate else (None, None)
    # the sample time of the sampled finite-time law (3.26) is the control period; --gain Ts=... wins
    gains = {"Ts": dt, **(gains or {})}
    ctl = SetpointController(setup.start, setup.setpoint, lim_f, lim_T, gains,
                             approach=saturate if approach is None else approach,
                             dwell=hybrid.get("dwell", 0.0) if measure == "pose" else 0.0)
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
    gam, beta = ctl.ctl["gamma1"], ctl.ctl["beta1"]
    return {
        "scenario": setup.label, "start": list(setup.start), "setpoint": list(setup.setpoint),
        "saturate": plant.saturate, "f_max": plant.f_max if plant.saturate else None,
        "T_max": plant.T_max if plant.saturate else None, "drag": plant.drag,
        "rate_hz": 1.0 / (t[1] - t[0]), "duration": float(t[-1]),
        "tau1": tau1, "tau2": tau2, "reach_band": REACH_BAND, "tau1_first_pass": tau1_first, "main_start": t0,
        # (3.21) from |s1(t0)| to 0: |s1|^(1-g) / (beta1 (1-g))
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


def cmd_setpoint(args) -> int:
    check_output_paths(args)
    gains = parse_gain_items(args.gain)
    setup = setpoint_setup(args.case, args.start, args.setpoint, args.duration, args.f_max)  # validate first
    _check_duration(setup.duration, 1.0 / args.rate)
    _, _, _, res, report = run_setpoint(args.case, args.start, args.setpoint, args.saturate, args.rate,
                                        args.duration, args.drag, args.mismatch, args.measure, args.pose_noise,
                                        args.noise_seed, args.velocity_filter, gains, args.f_max,
                                        progress=not args.quiet)
    if args.json is not None:
        write_json_result(args.json, report)
    if args.plot is not None:
        from ..plots.usv import plot_setpoint
        from ..output import save_figure
        save_figure(plot_setpoint(res, report), args.plot)
    print(f"{report['scenario']}: tau1 = {not_reached(report['tau1'])} (analytic {report['tau1_analytic']:.3f} s), "
          f"tau2 = {not_reached(report['tau2'])}, final error {100 * report['final_position_error']:.2f} cm, "
          f"{report['final_heading_error_deg']:.2f} deg, peak |f| = {report['peak_force']:.3f} N, "
          f"peak |T| = {report['peak_moment']:.4f} N m"
          + ("" if report["converged"] else f"; not converged (outside 2 cm / 2 deg in the last "
                                            f"{CONVERGED_WINDOW:g} s)"))
    return exit_code(report["converged"])


# ----------------------------------------------------------------------------- tracking
def _check_target(kind, speed, radius):
    """The target must be a path the vessel can follow: speed below the steady surge speed under the
    propellers' f_max (d1 vx^a1 = f_max, always: f_max is the physical thrust), a circle inside the
    declared workspace and with a turn rate speed/radius below the steady yaw rate under T_max
    (d3 omega^a3 = T_max)."""
    if kind not in TARGETS:
        raise ArgumentError("--target", f"unknown target {kind!r} (known: {', '.join(TARGETS)})")
    vmax = max_surge_speed()
    if not (math.isfinite(speed) and 0 < speed < vmax):
        raise ArgumentError("--speed", f"target speed {speed:g} m/s is unreachable: the vessel's steady surge speed "
                                       f"under f_max is {vmax:.3f} m/s (d1 vx^a1 = f_max)")
    if kind == "circle":
        ws = workspace()
        for name in ("x", "y"):
            lo, hi = ws[name]
            if not (lo <= 1.0 - radius and 1.0 + radius <= hi):
                raise ArgumentError("--radius", f"a circle of radius {radius:g} m about (1, 1) m leaves the workspace "
                                                f"{name} in [{lo:g}, {hi:g}] m declared in the usv model")
        wmax = max_yaw_rate()
        if not speed / radius < wmax:
            raise ArgumentError("--radius", f"radius {radius:g} m at {speed:g} m/s needs a turn rate of "
                                            f"{speed / radius:.3g} rad/s; the vessel's steady yaw rate under T_max is "
                                            f"{wmax:.3f} rad/s (d3 omega^a3 = T_max): use a radius above "
                                            f"{speed / wmax:.3f} m")


def run_track(target="line", speed=0.2, radius=0.5, start=None, saturate=False, rate=100.0, duration=None,
              drag="power", mismatch=None, measure="state", pose_noise_=(0.002, 0.01), noise_seed=0,
              velocity_filter=0.05, gains=None, progress=True, stop_on_singular=False, start_on_surface=True):
    _check_target(target, speed, radius)
    jet = target_path(target, speed, radius)
    if start is None:
        start = (0.4, 0.5, math.radians(30.0)) if target == "line" else (1.0, 0.4, 0.0)
    elif isinstance(start, str):
        start = _triple(start, "--start")
    _check_in_workspace(start, "--start")
    duration = duration or (40.0 if target == "line" else 60.0)
    dt = 1.0 / rate
    _check_duration(duration, dt)
    args = argparse.Namespace(mismatch=mismatch, drag=drag, saturate=saturate, f_max=None, measure=measure,
                              noise_seed=noise_seed, velocity_filter=velocity_filter, pose_noise=pose_noise_)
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


def cmd_track(args) -> int:
    check_output_paths(args)
    gains = parse_gain_items(args.gain)
    _check_target(args.target, args.speed, args.radius)
    _, _, res, report = run_track(args.target, args.speed, args.radius, args.start, args.saturate, args.rate,
                                  args.duration, args.drag, args.mismatch, args.measure, args.pose_noise,
                                  args.noise_seed, args.velocity_filter, gains,
                                  progress=not args.quiet, stop_on_singular=args.stop_on_singular,
                                  start_on_surface=args.integrals == "surface")
    if args.json is not None:
        write_json_result(args.json, report)
    if args.plot is not None:
        from ..plots.usv import plot_track
        from ..output import save_figure
        save_figure(plot_track(res, report), args.plot)
    print(f"{report['scenario']}: converged at {not_reached(report['convergence_time'], '{:.2f} s')}, RMS error "
          f"{1000 * report['rms_position_error']:.2f} mm, max {1000 * report['max_position_error']:.2f} mm, "
          f"peak |f| = {report['peak_force']:.3f} N, |T| = {report['peak_moment']:.4f} N m, "
          f"min |b| = {report['min_abs_b']:.3f} ({report['guard_samples']} guarded samples)")
    return exit_code(report["converged"])
