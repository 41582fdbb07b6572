"""``nhgen simulate usv-mpc`` and ``nhgen simulate usv-mpc-compare`` (thesis Chapter 4).

* ``usv-mpc --target setpoint --case 1|2`` or ``--target line|circle``: one
  experiment of Section 4.3 with the NMPC on the full nonlinear plant; options
  ``--horizon N``, ``--dt S`` (shooting interval, a whole multiple of the
  control period ``1/--rate``), ``--blocks`` (move blocking, Fig. 4.3),
  ``--solver rti|ipopt``, ``--qp`` (the RTI's QP solver), ``--saturate``
  (propeller limits in the plant too), ``--mismatch SEED`` (plant parameters
  within the Table 3.2 bounds), ``--pose-noise SIGMA_M,SIGMA_RAD`` (camera-only
  measurement: noisy pose, velocities by differences), ``--weight NAME=VALUE``,
  ``--state-bound NAME=LO,HI``, ``--input-set limits|thrust-table``, ``--plot``,
  ``--json``.  Figures as Figs. 4.5-4.14: paths, inputs, errors.
* ``usv-mpc-compare``: the four experiments side by side on the same plant:
  fixed-gain SMC (Chapter 3), NMPC with RTI, NMPC with converged IPOPT;
  closed-loop cost, errors and time per step.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from ..errors import ArgumentError
from ..sim.output import add_output_arguments, check_output_paths, exit_code, new_figure, nonnegative_int, \
    positive_float, save_figure, write_json_result
from .ocp import MAX_HORIZON
from .scenarios import EXPERIMENTS, TARGETS, experiment_label, run_mpc, run_smc
from .solvers import DEFAULT_QP, QP_SOLVERS, SOLVERS
from .vehicle import INPUT_SETS


def _horizon(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer number of shooting intervals, got {text!r}") from None
    if not 1 <= v <= MAX_HORIZON:
        raise argparse.ArgumentTypeError(f"must be in [1, {MAX_HORIZON}] shooting intervals, got {v}")
    return v


def _pose_noise(text):
    parts = str(text).split(",")
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SIGMA_M,SIGMA_RAD, got {text!r}") from None
    if len(v) != 2 or not all(math.isfinite(a) and a >= 0 for a in v):
        raise argparse.ArgumentTypeError(f"expected two finite standard deviations >= 0, got {text!r}")
    return v


def parse_weights(items) -> dict:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise ArgumentError("--weight", f"expected NAME=VALUE, got {item!r}")
        try:
            v = float(value)
        except ValueError:
            raise ArgumentError("--weight", f"{name.strip()}: not a number: {value!r}") from None
        if not (math.isfinite(v) and v >= 0):
            raise ArgumentError("--weight", f"{name.strip()} = {value}: weights must be finite and >= 0")
        out[name.strip()] = v
    return out


def parse_state_bounds(items) -> dict:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        parts = value.split(",")
        if not sep or len(parts) != 2:
            raise ArgumentError("--state-bound", f"expected NAME=LO,HI, got {item!r}")
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise ArgumentError("--state-bound", f"{name.strip()}: expected two numbers, got {value!r}") from None
        if math.isnan(lo) or math.isnan(hi):
            raise ArgumentError("--state-bound", f"{name.strip()}: bounds must be numbers, got {value!r}")
        if lo > hi:
            raise ArgumentError("--state-bound", f"{name.strip()}: infeasible bound set, lower {lo:g} > upper {hi:g}")
        out[name.strip()] = (lo, hi)
    return out


def _common(p):
    p.add_argument("--horizon", type=_horizon, default=20, metavar="N", help="shooting intervals (default 20)")
    p.add_argument("--dt", type=positive_float, default=0.1, metavar="S", help="shooting interval, s (default 0.1)")
    p.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                   help="control rate of the plant loop (default 1/dt); dt must be a whole number of periods")
    p.add_argument("--blocks", default=None, metavar="L1,L2,...",
                   help="move blocking: input block lengths in intervals, e.g. 4x1,4x2,2x4 (default: one per interval)")
    p.add_argument("--qp", choices=QP_SOLVERS, default=DEFAULT_QP, help=f"QP solver of the RTI (default {DEFAULT_QP})")
    p.add_argument("--saturate", action="store_true",
                   help="propeller limits |f| <= f_max, |T| <= T_max in the plant too (the NMPC always respects them)")
    p.add_argument("--mismatch", type=nonnegative_int, default=None, metavar="SEED",
                   help="plant parameters drawn within the Table 3.2 bounds with this seed (the NMPC keeps nominal)")
    p.add_argument("--pose-noise", type=_pose_noise, default=None, metavar="SIGMA_M,SIGMA_RAD",
                   help="camera-only measurement: noisy pose, velocities by differences")
    p.add_argument("--weight", action="append", metavar="NAME=VALUE",
                   help="cost weight q_<state>, r_<input>, rd_<input> or terminal (finite, >= 0)")
    p.add_argument("--speed", type=positive_float, default=0.2, metavar="M/S", help="target speed (default 0.2)")
    p.add_argument("--radius", type=positive_float, default=0.5, metavar="M", help="circle radius (default 0.5)")
    add_output_arguments(p)


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("usv-mpc", help="USV nonlinear MPC, Chapter 4 (Figs. 4.5-4.14)")
    p.add_argument("--target", default="setpoint", help="setpoint (with --case 1|2), line or circle")
    p.add_argument("--case", default=None, help="setpoint case 1 or 2 (Section 3.3.5)")
    p.add_argument("--solver", default="rti", help="rti (one SQP step per sample) or ipopt (converged)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S", help="simulated time")
    p.add_argument("--state-bound", action="append", metavar="NAME=LO,HI", help="bound a predicted state")
    p.add_argument("--input-set", choices=INPUT_SETS, default="limits",
                   help="input constraints: the limits <input>_max (default) or also the thrust table per propeller")
    p.add_argument("--drag", choices=("power", "linear"), default="power", help="plant and model drag (default power)")
    p.add_argument("--first-guess", choices=("los", "rest"), default="los",
                   help="feasible guess of the first solve: line-of-sight rollout (default) or zero input")
    _common(p)
    p.set_defaults(func=cmd_mpc)

    q = subparsers.add_parser("usv-mpc-compare", help="SMC (Chapter 3) vs NMPC (RTI, IPOPT) on the four experiments")
    q.add_argument("--smc-rate", type=positive_float, default=100.0, metavar="HZ",
                   help="control rate of the SMC (default 100, its Chapter 3 rate)")
    q.add_argument("--only", default=None, metavar="EXP", help="one experiment: setpoint1, setpoint2, line or circle")
    _common(q)
    q.set_defaults(func=cmd_compare)


def _validate(args):
    check_output_paths(args)
    if args.solver not in SOLVERS:
        raise ArgumentError("--solver", f"unknown solver {args.solver!r} ({', '.join(SOLVERS)})")
    if args.target not in TARGETS:
        raise ArgumentError("--target", f"unknown target {args.target!r} (known: {', '.join(TARGETS)})")


def cmd_mpc(args) -> int:
    _validate(args)
    weights = parse_weights(args.weight)
    bounds = parse_state_bounds(args.state_bound)
    ctl, plant, res, rep = run_mpc(args.target, args.case, args.horizon, args.dt, args.solver, args.qp, args.blocks,
                                   weights, args.rate, args.saturate, args.mismatch, args.pose_noise, args.duration,
                                   args.input_set, bounds, args.drag, args.speed, args.radius,
                                   progress=not args.quiet, first_guess=args.first_guess)
    if args.json:
        write_json_result(args.json, rep)
    if args.plot:
        plot_mpc(ctl, res, rep, args.plot)
    err = (f"RMS error {1000 * rep['rms_position_error']:.2f} mm, max {1000 * rep['max_position_error']:.2f} mm"
           if args.target != "setpoint" else
           f"final error {100 * rep['final_position_error']:.2f} cm, {rep['final_heading_error_deg']:.2f} deg")
    print(f"{rep['scenario']}: cost {rep['closed_loop_cost']:.4g}, {err}; solve median "
          f"{rep['solve_time_median_ms']:.2f} ms, p99 {rep['solve_time_p99_ms']:.2f} ms, max "
          f"{rep['solve_time_max_ms']:.2f} ms, first {rep['first_solve_ms']:.2f} ms; {rep['failures']} failures, "
          f"{rep['limit_hits']} limit hits, {rep['over_budget']} over the {rep['budget_ms']:.0f} ms budget")
    return exit_code(rep["converged"])     # 0 converged, 1 ran to the end without converging


def plot_mpc(ctl, res, rep, path):
    """Path with the target or setpoint, inputs with their bounds, position and heading errors."""
    v = ctl.ocp.vehicle
    fig, ax = new_figure(2, 2, figsize=(11, 8))
    a = ax[0, 0]
    Xr, _ = ctl.reference.at(res.t)
    if rep["target"] == "setpoint":
        a.plot(Xr[0, 0], Xr[0, 1], "r*", ms=12, label="setpoint")
    else:
        a.plot(Xr[:, 0], Xr[:, 1], "r--", label="target path")
    a.plot(res.x[:, 0], res.x[:, 1], label=f"USV, NMPC ({rep['solver']})")
    a.plot(res.x[0, 0], res.x[0, 1], "ko", label="start")
    a.set_xlabel("x (m)"), a.set_ylabel("y (m)"), a.set_aspect("equal", adjustable="datalim"), a.legend()
    a.set_title("path (Figs. 4.5, 4.7, 4.9, 4.12)")
    a = ax[0, 1]
    a.step(res.t, res.u[:, 0], where="post", label="surge force f (N)")
    a.step(res.t, res.u[:, 1] * 10, where="post", label="yaw moment T x 10 (N m)")
    a.axhline(v.u_upper[0], color="C0", ls=":", lw=0.8, label="f bounds")
    a.axhline(v.u_lower[0], color="C0", ls=":", lw=0.8)
    a.axhline(10 * v.u_upper[1], color="C1", ls=":", lw=0.8, label="T bounds x 10")
    a.axhline(10 * v.u_lower[1], color="C1", ls=":", lw=0.8)
    a.set_xlabel("time (s)"), a.legend(fontsize=8), a.set_title("control inputs (Figs. 4.6, 4.8, 4.11, 4.13)")
    a = ax[1, 0]
    err = np.hypot(res.x[:, 0] - Xr[:, 0], res.x[:, 1] - Xr[:, 1])
    a.semilogy(res.t, np.where(err > 0, err, np.nan), label="position error to the setpoint / target")
    a.set_xlabel("time (s)"), a.set_ylabel("position error (m)"), a.legend(fontsize=8)
    a.set_title("errors (Fig. 4.14)")
    a = ax[1, 1]
    st = res.info["solved"] > 0.5
    a.plot(res.t[st], 1e3 * res.info["solve_time"][st], ".", ms=3, label="solve time per sample")
    a.axhline(rep["budget_ms"], color="r", ls="--", lw=0.8, label="budget (dt)")
    a.set_yscale("log"), a.set_xlabel("time (s)"), a.set_ylabel("solve time (ms)"), a.legend(fontsize=8)
    fig.suptitle(f"{rep['scenario']}: closed-loop cost {rep['closed_loop_cost']:.4g}")
    save_figure(fig, path)


_EXP_NAMES = {"setpoint1": ("setpoint", "1"), "setpoint2": ("setpoint", "2"), "line": ("line", None),
              "circle": ("circle", None)}


#: setpoint runs last 40 s in the comparison: the Chapter 3 scenario's duration under the propeller limits
COMPARE_SETPOINT_DURATION = 40.0


def run_compare(horizon=20, dt=0.1, qp=DEFAULT_QP, blocks=None, weights=None, rate=None, mismatch=None,
                smc_rate=100.0, speed=0.2, radius=0.5, only=None, progress=False):
    """SMC, NMPC-RTI and NMPC-IPOPT on each experiment: the same plant (power-law drag (3.8)), the
    propeller limits in the plant, the same duration, scored with the same closed-loop cost."""
    exps = EXPERIMENTS if only is None else (_EXP_NAMES[only],)
    rows, runs = [], {}
    for target, case in exps:
        name = experiment_label(target, case)
        dur = COMPARE_SETPOINT_DURATION if target == "setpoint" else None
        smc_res, smc = run_smc(target, case, True, smc_rate, "power", mismatch, speed, radius, duration=dur,
                               weights=weights)
        out = {"experiment": name, "smc": smc}
        runs[name] = {"smc": smc_res}
        for solver in ("rti", "ipopt"):
            ctl, _, res, rep = run_mpc(target, case, horizon, dt, solver, qp, blocks, weights, rate, True, mismatch,
                                       None, dur, speed=speed, radius=radius, progress=progress)
            out[solver] = rep
            runs[name][solver] = res
            runs[name]["reference"] = ctl.reference
        out["rti_cost_vs_ipopt"] = out["rti"]["closed_loop_cost"] / out["ipopt"]["closed_loop_cost"] - 1.0
        out["smc_cost_vs_ipopt"] = smc["closed_loop_cost"] / out["ipopt"]["closed_loop_cost"] - 1.0
        rows.append(out)
    return rows, runs


def cmd_compare(args) -> int:
    check_output_paths(args)
    if args.only is not None and args.only not in _EXP_NAMES:
        raise ArgumentError("--only", f"unknown experiment {args.only!r} ({', '.join(_EXP_NAMES)})")
    rows, runs = run_compare(args.horizon, args.dt, args.qp, args.blocks, parse_weights(args.weight), args.rate,
                             args.mismatch, args.smc_rate, args.speed, args.radius, args.only, not args.quiet)
    if args.json:
        write_json_result(args.json, {"experiments": rows})
    if args.plot:
        plot_compare(runs, rows, args.plot)
    print("| experiment | controller | closed-loop cost | error | time per step median / p99 (ms) |")
    print("|---|---|---|---|---|")
    for r in rows:
        for key, lab in (("smc", "SMC (Ch. 3)"), ("rti", "NMPC RTI"), ("ipopt", "NMPC IPOPT")):
            d = r[key]
            if "rms_position_error" in d:
                err = f"RMS {1000 * d['rms_position_error']:.2f} mm, max {1000 * d['max_position_error']:.2f} mm"
            else:
                err = f"final {100 * d['final_position_error']:.2f} cm, {d['final_heading_error_deg']:.2f} deg"
            med = d.get("solve_time_median_ms", d.get("step_time_median_ms"))
            p99 = d.get("solve_time_p99_ms", d.get("step_time_p99_ms"))
            print(f"| {r['experiment']} | {lab} | {d['closed_loop_cost']:.4g} | {err} | {med:.3f} / {p99:.3f} |")
    return 0


def plot_compare(runs, rows, path):
    fig, ax = new_figure(2, 2, figsize=(11, 10))
    for a, (name, rr) in zip(ax.ravel(), runs.items()):
        ref = rr["reference"]
        if ref.kind == "setpoint":
            a.plot(*ref.setpoint[:2], "r*", ms=12, label="setpoint")
        else:
            t = rr["rti"].t
            Xr, _ = ref.at(t)
            a.plot(Xr[:, 0], Xr[:, 1], "r--", lw=0.8, label="target path")
        for key, lab, style in (("smc", "SMC (Ch. 3)", "-"), ("rti", "NMPC RTI", "-"), ("ipopt", "NMPC IPOPT", "--")):
            res = rr[key]
            a.plot(res.x[:, 0], res.x[:, 1], style, label=lab)
        a.set_title(name), a.set_xlabel("x (m)"), a.set_ylabel("y (m)")
        a.set_aspect("equal", adjustable="datalim"), a.legend(fontsize=8)
    for a in ax.ravel()[len(runs):]:
        a.set_visible(False)
    fig.suptitle("SMC vs NMPC, propeller limits in the plant")
    save_figure(fig, path)


__all__ = ["register_scenarios", "run_compare", "cmd_mpc", "cmd_compare"]
