"""The four NMPC experiments of thesis Section 4.3 on the Chapter 3 plant.

``run_mpc`` runs one experiment (setpoint case 1 or 2, line or circle target)
with the NMPC on the full nonlinear USV plant (:class:`nhgen.sim.plants.usv.UsvPlant`,
integrated by :func:`nhgen.sim.loop.run_zoh`); ``run_smc`` runs the fixed-gain
Chapter 3 sliding-mode controller on the same experiment through the public
entry points of :mod:`nhgen.sim.scenarios.usv`, and scores it with the same
closed-loop cost.  The start poses, setpoints, target paths and durations are
those of the Chapter 3 scenarios (``CASES``, ``target_expressions``).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..errors import ArgumentError
from ..sim.loop import VelocityEstimator, run_zoh
from ..sim.plants.usv import UsvPlant, mismatched_parameters, pose_noise
from ..sim.scenarios.usv import CASES, TargetJet, target_expressions
from .controller import MpcController
from .ocp import Ocp, default_weights, parse_blocks
from .reference import SetpointReference, TrackingReference, closed_loop_figures
from .solvers import DEFAULT_QP, make_solver
from .vehicle import load_vehicle

TARGETS = ("setpoint", "line", "circle")
EXPERIMENTS = (("setpoint", "1"), ("setpoint", "2"), ("line", None), ("circle", None))
#: start poses of the Chapter 3 tracking scenario (nhgen simulate usv-track)
TRACK_START = {"line": (0.4, 0.5, math.radians(30.0)), "circle": (1.0, 0.4, 0.0)}
TRACK_DURATION = {"line": 40.0, "circle": 60.0}
MAX_STEPS = 100_000        # control samples per run


def experiment_label(target, case):
    return f"setpoint case {case}" if target == "setpoint" else f"{target} target"


def _check_rate(dt, rate):
    Ts = 1.0 / rate if rate is not None else dt
    ratio = dt / Ts
    if not (math.isfinite(ratio) and abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1):
        raise ArgumentError("--dt", f"{dt:g} s is not a whole multiple of the control period {Ts:g} s "
                                    f"(--rate {1.0 / Ts:g} Hz)")
    return Ts


def experiment_setup(target, case=None, speed=0.2, radius=0.5, duration=None):
    """(start pose, setpoint or None, target jet or None, duration, f_max or None) of an experiment."""
    if target not in TARGETS:
        raise ArgumentError("--target", f"unknown target {target!r} (known: {', '.join(TARGETS)})")
    if target == "setpoint":
        if case is None:
            raise ArgumentError("--case", "--target setpoint needs --case 1 or 2")
        if str(case) not in CASES:
            raise ArgumentError("--case", f"unknown case {case!r} (known: {', '.join(CASES)})")
        c = CASES[str(case)]
        return c["start"], c["setpoint"], None, duration or c["duration"], c["f_max"]
    if case is not None:
        raise ArgumentError("--case", f"--case applies to --target setpoint, not {target}")
    xt, yt = target_expressions(target, speed, radius)
    return TRACK_START[target], None, TargetJet(xt, yt), duration or TRACK_DURATION[target], None


def build_controller(target, case=None, horizon=20, dt=0.1, solver="rti", qp=DEFAULT_QP, blocks=None,
                     weights=None, rate=None, input_set="limits", state_bounds=None, drag="power",
                     speed=0.2, radius=0.5, substeps=1, first_guess="los"):
    """The vehicle, OCP, solver, reference and controller of an experiment (no simulation)."""
    start, setpoint, jet, _, f_max = experiment_setup(target, case, speed, radius)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon <= 0:
        raise ArgumentError("--horizon", f"must be a positive integer number of shooting intervals, got {horizon!r}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ArgumentError("--dt", f"must be positive and finite, got {dt!r}")
    Ts = _check_rate(dt, rate)
    veh = load_vehicle("usv", input_set, limits={"f_max": f_max} if f_max else None, drag=drag)
    kind = "setpoint" if target == "setpoint" else "tracking"
    w = default_weights(veh, kind).with_overrides(veh, weights)
    ocp = Ocp(veh, horizon, dt, parse_blocks(blocks, horizon) if not isinstance(blocks, tuple) else blocks,
              w, substeps, state_bounds, kind)
    ref = SetpointReference(ocp, setpoint) if kind == "setpoint" else TrackingReference(ocp, jet)
    sol = make_solver(solver, ocp, qp)
    return MpcController(ocp, sol, ref, Ts, first_guess=first_guess), start


def _plant_and_measure(saturate, mismatch, pose_sigma, Ts, drag, f_max, noise_seed=0):
    params = mismatched_parameters(mismatch) if mismatch is not None else None
    plant = UsvPlant(params, drag=drag, saturate=saturate, f_max=f_max)
    measure = None
    if pose_sigma is not None:
        rng = np.random.default_rng(noise_seed)
        est = VelocityEstimator(Ts, tau=0.05)
        s_pos, s_psi = pose_sigma

        def measure(t, x):
            pose = x[:3] + pose_noise(rng, s_pos, s_psi)
            return np.concatenate([pose, est(pose)])
    return plant, measure


def run_mpc(target="setpoint", case=None, horizon=20, dt=0.1, solver="rti", qp=DEFAULT_QP, blocks=None,
            weights=None, rate=None, saturate=False, mismatch=None, pose_sigma=None, duration=None,
            input_set="limits", state_bounds=None, drag="power", speed=0.2, radius=0.5, substeps=1,
            progress=True, noise_seed=0, controller_hook=None, first_guess="los"):
    """Run one experiment with the NMPC; returns (controller, plant, SimResult, report)."""
    start, setpoint, jet, dur, f_max = experiment_setup(target, case, speed, radius, duration)
    ctl, start = build_controller(target, case, horizon, dt, solver, qp, blocks, weights, rate, input_set,
                                  state_bounds, drag, speed, radius, substeps, first_guess)
    if controller_hook is not None:
        controller_hook(ctl)
    Ts = ctl.Ts
    if dur < 10 * Ts:
        raise ArgumentError("--duration", f"{dur:g} s is shorter than ten control samples ({10 * Ts:g} s)")
    if dur / Ts > MAX_STEPS:
        raise ArgumentError("--duration", f"{dur / Ts:.0f} control samples exceed the limit of {MAX_STEPS}")
    plant, meas = _plant_and_measure(saturate, mismatch, pose_sigma, Ts, drag, f_max, noise_seed)
    x0 = np.array([*start, 0.0, 0.0, 0.0])
    label = f"usv-mpc {experiment_label(target, case)} ({solver})"
    t0 = time.perf_counter()
    res = run_zoh(plant.rhs, ctl, x0, dur, Ts, measure=meas, actuator=plant.actuator,
                  state_names=ctl.ocp.vehicle.state_names, label=label, progress=progress)
    wall = time.perf_counter() - t0
    report = mpc_report(label, target, case, ctl, plant, res, saturate, mismatch, pose_sigma)
    report["wall_time_s"] = wall
    return ctl, plant, res, report


def mpc_report(label, target, case, ctl, plant, res, saturate, mismatch, pose_sigma) -> dict:
    ocp = ctl.ocp
    rep = {"scenario": label, "target": target, "case": case, "solver": ctl.solver.name,
           "qp_solver": getattr(ctl.solver, "qp", None), "horizon": ocp.N, "dt": ocp.dt, "blocks": list(ocp.blocks),
           "control_rate_hz": 1.0 / ctl.Ts, "substeps": ocp.substeps, "input_set": ocp.vehicle.input_set,
           "u_lower": ocp.vehicle.u_lower, "u_upper": ocp.vehicle.u_upper, "weights": ocp.weights.as_dict(ocp.vehicle),
           "saturate": saturate, "mismatch_seed": mismatch, "pose_noise": pose_sigma, "drag": plant.drag,
           "duration": float(res.t[-1]), "n_variables": ocp.nw, "n_constraints": ocp.ng}
    rep.update(ctl.timing_report())
    rep.update(closed_loop_figures(ocp, ctl.reference, res.t, res.x, res.u))
    v = ocp.vehicle
    rep["inputs_within_bounds"] = bool(all(v.input_feasible(u, tol=1e-12) for u in res.u))
    return rep


def run_smc(target="setpoint", case=None, saturate=True, rate=100.0, drag="power", mismatch=None, speed=0.2,
            radius=0.5, duration=None, weights=None, progress=False):
    """The Chapter 3 fixed-gain SMC on the same experiment, scored with the NMPC's closed-loop cost.

    Time per step: the controller object returned by the Chapter 3 runner replayed on the recorded
    measurements (law and supervisor, not the plant)."""
    from ..sim.scenarios.usv import run_setpoint, run_track
    start, setpoint, jet, dur, f_max = experiment_setup(target, case, speed, radius, duration)
    if target == "setpoint":
        _, ctl, plant, res, rep = run_setpoint(case=case, saturate=saturate, rate=rate, duration=dur, drag=drag,
                                               mismatch=mismatch, progress=progress)
    else:
        ctl, plant, res, rep = run_track(target, speed, radius, None, saturate, rate, dur, drag, mismatch,
                                         progress=progress)
    # the same cost as the NMPC's: weights and limits of that experiment
    mctl, _ = build_controller(target, case, weights=weights, drag=drag, speed=speed, radius=radius)
    fig = closed_loop_figures(mctl.ocp, mctl.reference, res.t, res.x, res.u)
    times = []
    for k in range(min(len(res.t), 2000)):
        t0 = time.perf_counter()
        ctl(res.t[k], res.y[k], k)
        times.append(time.perf_counter() - t0)
    fig.update({"scenario": f"usv smc {experiment_label(target, case)}", "control_rate_hz": rate,
                "step_time_median_ms": 1e3 * float(np.median(times)),
                "step_time_p99_ms": 1e3 * float(np.percentile(times, 99)),
                "step_time_max_ms": 1e3 * float(np.max(times)), "saturate": saturate, "drag": drag})
    return res, fig


__all__ = ["run_mpc", "run_smc", "build_controller", "experiment_setup", "EXPERIMENTS", "TARGETS"]
