"""``nhgen simulate robot-ekf`` and ``usv-ekf``: closed loops on the generated EKFs (docs/estimation.md).

Both print and record the TRUE pose error first, then what the estimator believed.

* ``robot-ekf``: exit code 0 when the true max error is within the issue's target (1 cm on
  ``--slip none|low``, 5 cm on ``--slip high``);
* ``usv-ekf``: exit code 0 when the setpoint run stays within 2 cm and 2 deg over its last 5 s,
  or the tracking run's RMS error after convergence is at most 1 cm;

1 when not, 2 for bad input.
"""
from __future__ import annotations

import math

from ..errors import ArgumentError

#: true max tracking error targets (m) per surface
TARGET = {"none": 0.01, "low": 0.01, "high": 0.05}
#: coordination: true max deviation after convergence (the thesis' "within 2 cm")
COORDINATION_TARGET = 0.02


def _int(argument, text, lo=0):
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise ArgumentError(argument, f"expected a whole number, got {text!r}") from None
    if v < lo:
        raise ArgumentError(argument, f"must be >= {lo}, got {v}")
    return v


def _float(argument, text, lo=0.0, hi=math.inf, open_lo=True):
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ArgumentError(argument, f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or (v <= lo if open_lo else v < lo) or v > hi:
        raise ArgumentError(argument, f"out of range, got {text}")
    return v


def register_scenarios(subparsers) -> None:
    from ..sim.output import add_output_arguments
    p = subparsers.add_parser("robot-ekf", help="robot tracking with slip on the EKF of encoders and the delayed "
                                                "camera (true pose error first)")
    p.add_argument("--task", choices=("track", "coordinate", "avoid"), default="track",
                   help="track: the tracking_demo orbit (Figs. 2.3-2.9); coordinate: robots on phase slots of "
                        "an ellipse (Fig. 2.10); avoid: target tracking around obstacles (Fig. 2.12) "
                        "(default track)")
    p.add_argument("--trajectory", default=None, metavar="NAME|FILE",
                   help="trajectory declaration (default: models/trajectories/tracking_demo.toml, or "
                        "coordination.toml / avoidance.toml with --task coordinate / avoid)")
    p.add_argument("--slip", choices=("none", "low", "high"), default="low",
                   help="wheel slip of the simulated robot; the filter assumes the slip declared for this "
                        "surface in models/estimators/diffdrive.toml (default low)")
    p.add_argument("--feedback", choices=("fused", "encoder", "camera"), default="fused",
                   help="pose fed to the Kanayama law: the EKF (default), the odometry alone, the camera alone")
    p.add_argument("--seed", default="1", metavar="N", help="slip and camera noise seed, >= 0 (default 1)")
    p.add_argument("--duration", default=None, metavar="S", help="override the declared duration (s)")
    p.add_argument("--dropout", default="0", metavar="P",
                   help="probability that a camera frame is lost, in [0, 1) (default 0)")
    add_output_arguments(p)
    p.set_defaults(func=cmd_robot_ekf)
    register_usv(subparsers)


def run(args) -> tuple[dict, dict]:
    from ..model.settings import load_kanayama, load_trajectory
    from .robot import simulate_tracking, summarise
    seed = _int("--seed", args.seed)
    duration = None if args.duration is None else _float("--duration", args.duration, lo=0.1, hi=3600.0)
    dropout = _float("--dropout", args.dropout, lo=0.0, hi=0.999, open_lo=False)
    kind = {"track": "tracking_demo", "coordinate": "coordination", "avoid": "avoidance"}[args.task]
    spec = load_trajectory(args.trajectory or kind)
    if spec.kind != kind:
        raise ArgumentError("--trajectory", f"expected a {kind} declaration, got kind {spec.kind!r}")
    gains = load_kanayama()
    from ..runtime import load_bundle
    surf = load_bundle("diffdrive", "ekf").data["estimator"].get("surface_slip", {})
    fp = {"enc_slip": surf[args.slip]} if args.slip in surf else {}
    if args.task == "avoid":
        from .robot import run_avoidance
        out, run_ = run_avoidance(spec, gains, slip=args.slip, feedback=args.feedback, seed=seed,
                                  duration=duration, progress=not args.quiet, filter_params=fp)
        out.update({"scenario": "robot-ekf avoid", "task": "avoid", "slip": args.slip, "feedback": args.feedback,
                    "seed": seed, "duration": float(run_["t"][-1]), "filter_slip": fp.get("enc_slip"),
                    "target": "positive true clearance to every obstacle, target reached",
                    "within_target": bool(min(out["true"]["min_clearance"]) > 0
                                          and out["time_to_target_reference"] is not None)})
        return out, run_
    if args.task == "coordinate":
        from .robot import run_coordination
        out, runs = run_coordination(spec, gains, slip=args.slip, feedback=args.feedback, seed=seed,
                                     duration=duration, progress=not args.quiet, filter_params=fp)
        dev = out["true"]["max_deviation_after_convergence"]
        out.update({"scenario": "robot-ekf coordinate", "task": "coordinate", "slip": args.slip,
                    "feedback": args.feedback, "seed": seed, "duration": float(runs[0]["t"][-1]),
                    "filter_slip": fp.get("enc_slip"), "target_max_deviation_true": COORDINATION_TARGET,
                    "within_target": bool(out["converged"] and dev is not None and dev <= COORDINATION_TARGET)})
        return out, runs
    run_ = simulate_tracking(spec, gains, slip=args.slip, feedback=args.feedback, seed=seed, duration=duration,
                             progress=not args.quiet, dropout=dropout, filter_params=fp)
    out = summarise(run_)
    target = TARGET[args.slip]
    out.update({"scenario": "robot-ekf", "task": "track", "slip": args.slip, "feedback": args.feedback, "seed": seed,
                "duration": float(run_["t"][-1]), "dropout": dropout, "filter_slip": fp.get("enc_slip"),
                "target_max_error_true": target,
                "within_target": bool(out["true"]["max_error"] <= target)})
    return out, run_


def plot(out, run_):
    import numpy as np
    from ..sim.output import new_figure
    fig, axes = new_figure(1, 2, figsize=(13.0, 5.5))
    ax, bx = axes[0]
    t, ref, true = run_["t"], run_["ref"], run_["true"]
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(true[:, 0], true[:, 1], "C0", lw=1.5, label="true pose")
    ax.plot(run_["est"][:, 0], run_["est"][:, 1], "C1", lw=1, label="EKF estimate")
    ax.plot(run_["odo"][:, 0], run_["odo"][:, 1], "C2", lw=1, label="encoder odometry (2.4)")
    cam = run_["cam"][::5]
    ax.plot(cam[:, 0], cam[:, 1], "C3.", ms=2, label="camera frames (delivered)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"robot-ekf, slip {out['slip']}, feedback {out['feedback']}")
    from .robot import tracking_error
    bx.plot(t, 100 * tracking_error(ref, true), "C0", label="true error")
    bx.plot(t, 100 * tracking_error(ref, run_["est"]), "C1", label="error believed by the EKF")
    bx.plot(t, 100 * np.hypot(*(run_["est"][:, :2] - true[:, :2]).T), "C4", label="EKF position error vs true")
    bx.plot(t, 100 * np.hypot(*run_["sigma"][:, :2].T), "C5:", label="EKF position sigma")
    bx.axhline(100 * out["target_max_error_true"], color="r", lw=0.8, label="target (true max error)")
    bx.set_xlabel("time (s)")
    bx.set_ylabel("distance (cm)")
    bx.legend(loc="best", fontsize=8)
    bx.set_title(f"true max {100 * out['true']['max_error']:.2f} cm; EKF believed "
                 f"{100 * out['belief']['ekf']['max_error']:.2f} cm")
    fig.suptitle(f"robot-ekf: TRUE max error {100 * out['true']['max_error']:.2f} cm "
                 f"(target {100 * out['target_max_error_true']:g} cm), {out['slip']} slip")
    return fig


def plot_coordination(out, runs):
    from ..sim.output import new_figure
    from .robot import tracking_error
    fig, axes = new_figure(1, 2, figsize=(13.0, 5.5))
    ax, bx = axes[0]
    for i, r in enumerate(runs):
        c = f"C{i}"
        ax.plot(r["ref"][:, 0], r["ref"][:, 1], c, ls="--", lw=0.8, label=f"robot {i + 1} reference")
        ax.plot(r["true"][:, 0], r["true"][:, 1], c, lw=1.5, label=f"robot {i + 1} true pose")
        bx.plot(r["t"], 100 * tracking_error(r["ref"], r["true"]), c, label=f"robot {i + 1} true deviation")
        bx.plot(r["t"], 100 * tracking_error(r["ref"], r["est"]), c, ls=":", label=f"robot {i + 1} believed (EKF)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=7)
    ax.set_title(f"robot-ekf coordinate, slip {out['slip']}, feedback {out['feedback']}")
    if out["convergence_time"] is not None:
        bx.axvline(out["convergence_time"], color="k", lw=0.8, label="references converged")
    bx.axhline(100 * COORDINATION_TARGET, color="r", lw=0.8, label="target (true max deviation)")
    bx.set_xlabel("time (s)")
    bx.set_ylabel("deviation from the reference (cm)")
    bx.legend(loc="best", fontsize=7)
    dev = out["true"]["max_deviation_after_convergence"]
    bx.set_title("true max deviation after convergence " + ("n/a" if dev is None else f"{100 * dev:.2f} cm"))
    fig.suptitle("robot-ekf coordinate: TRUE max deviation after convergence "
                 + ("n/a (not converged)" if dev is None else f"{100 * dev:.2f} cm")
                 + f" (target {100 * COORDINATION_TARGET:g} cm)")
    return fig


def plot_avoid(out, run_):
    import numpy as np
    from ..sim.output import new_figure
    fig, axes = new_figure(1, 1, figsize=(8.0, 6.5))
    ax = axes[0][0]
    ax.plot(run_["ref"][:, 0], run_["ref"][:, 1], "k--", lw=0.8, label="reference")
    ax.plot(run_["true"][:, 0], run_["true"][:, 1], "C0", lw=1.5, label="true pose")
    ax.plot(run_["est"][:, 0], run_["est"][:, 1], "C1", lw=0.8, label="EKF estimate")
    ax.plot(run_["odo"][:, 0], run_["odo"][:, 1], "C2", lw=0.8, label="encoder odometry (2.4)")
    a = np.linspace(0, 2 * np.pi, 100)
    for i, o in enumerate(out["obstacles"]):
        ax.fill(o["centre"][0] + o["radius"] * np.cos(a), o["centre"][1] + o["radius"] * np.sin(a),
                color="0.7", alpha=0.8, label=f"obstacle {i + 1} (at t = 0)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"slip {out['slip']}, feedback {out['feedback']}")
    fig.suptitle("robot-ekf avoid: TRUE min clearance "
                 + ", ".join(f"{100 * c:.1f} cm" for c in out["true"]["min_clearance"]))
    return fig


def cmd_robot_ekf(args) -> int:
    from ..sim.output import check_output_paths, exit_code, save_figure, write_json_result
    check_output_paths(args)
    out, run_ = run(args)
    if args.json is not None:
        write_json_result(args.json, out)
    if args.plot is not None:
        save_figure({"track": plot, "coordinate": plot_coordination, "avoid": plot_avoid}[out["task"]](out, run_),
                    args.plot)
    if out["task"] == "avoid":
        tr, b = out["true"], out["belief"]
        print(f"robot-ekf avoid ({out['slip']} slip, {out['feedback']} feedback): TRUE min clearance "
              + ", ".join(f"{100 * c:.1f} cm" for c in tr["min_clearance"])
              + f"; believed: EKF " + ", ".join(f"{100 * c:.1f} cm" for c in b["ekf"]["min_clearance"])
              + ", encoder " + ", ".join(f"{100 * c:.1f} cm" for c in b["encoder"]["min_clearance"])
              + f"; reference at the target at "
              + ("not reached" if out["time_to_target_reference"] is None else f"{out['time_to_target_reference']:.2f} s")
              + f"; frames gated {out['filter']['gated']}, resets {out['filter']['resets']}")
        return exit_code(out["within_target"])
    if out["task"] == "coordinate":
        def cm(v):
            return "n/a (not converged)" if v is None else f"{100 * v:.2f} cm"
        b = out["belief"]
        print(f"robot-ekf coordinate ({out['slip']} slip, {out['feedback']} feedback): TRUE max deviation after "
              f"convergence {cm(out['true']['max_deviation_after_convergence'])} (target "
              f"{100 * COORDINATION_TARGET:g} cm); believed: EKF {cm(b['ekf']['max_deviation_after_convergence'])}, "
              f"encoder {cm(b['encoder']['max_deviation_after_convergence'])}, camera "
              f"{cm(b['camera']['max_deviation_after_convergence'])}; phase spacing error over the last 10 s "
              f"{out['phase_spacing_error_last_10s']:.4f} rad; frames gated "
              f"{sum(r['filter']['gated'] for r in out['robots'])}, resets "
              f"{sum(r['filter']['resets'] for r in out['robots'])}")
        return exit_code(out["within_target"])
    b, f = out["belief"], out["filter"]
    print(f"robot-ekf ({out['slip']} slip, {out['feedback']} feedback): TRUE max error "
          f"{100 * out['true']['max_error']:.2f} cm (rms {100 * out['true']['rms_error']:.2f} cm, target "
          f"{100 * out['target_max_error_true']:g} cm); believed: EKF {100 * b['ekf']['max_error']:.2f} cm, "
          f"encoder {100 * b['encoder']['max_error']:.2f} cm, camera {100 * b['camera']['max_error']:.2f} cm; "
          f"EKF vs true max {100 * b['ekf']['max_position_error_vs_true']:.2f} cm; frames fused {f['fused']}, "
          f"gated {f['gated']}, stale {f['stale']}, non-finite {f['nonfinite']}, resets {f['resets']}")
    return exit_code(out["within_target"])


# --------------------------------------------------------------------------- usv-ekf
#: USV targets of the issue: setpoint within 2 cm / 2 deg over the last 5 s; tracking RMS after convergence
USV_TRACK_RMS = 0.01


def register_usv(subparsers) -> None:
    from ..sim.output import add_output_arguments
    p = subparsers.add_parser("usv-ekf", help="USV setpoint or tracking law on the EKF of the pose-only camera "
                                              "(velocities estimated; true pose error first)")
    p.add_argument("--task", choices=("setpoint", "track"), default="setpoint", help="law (default setpoint)")
    p.add_argument("--case", choices=("1", "2"), default="1", help="setpoint case of Section 3.3.5 (default 1)")
    p.add_argument("--target", choices=("line", "circle"), default="line", help="tracking target (default line)")
    p.add_argument("--drag", choices=("power", "linear"), default="power", help="plant drag (default power)")
    p.add_argument("--seed", default="0", metavar="N", help="camera noise seed, >= 0 (default 0)")
    p.add_argument("--duration", default=None, metavar="S",
                   help="simulated time (default: 40 s setpoint and line, 60 s circle)")
    add_output_arguments(p)
    p.set_defaults(func=cmd_usv_ekf)


def run_usv(args):
    from .usv import run_setpoint_ekf, run_track_ekf
    seed = _int("--seed", args.seed)
    duration = None if args.duration is None else _float("--duration", args.duration, lo=0.1, hi=3600.0)
    if args.task == "setpoint":
        rep, res, loop = run_setpoint_ekf(args.case, duration or 40.0, args.drag, noise_seed=seed,
                                          progress=not args.quiet)
        ok = rep["converged"]
        rep["target"] = "within 2 cm and 2 deg over the last 5 s"
    else:
        rep, res, loop = run_track_ekf(args.target, duration=duration, drag=args.drag, noise_seed=seed,
                                       progress=not args.quiet)
        ok = bool(rep["converged"] and rep["rms_position_error"] <= USV_TRACK_RMS)
        rep["target"] = f"RMS position error after convergence <= {100 * USV_TRACK_RMS:g} cm"
    rep.update({"task": args.task, "seed": seed, "within_target": bool(ok), "feedback": "ekf"})
    return rep, res, loop


def plot_usv(rep, res, loop):
    import numpy as np
    from ..sim.output import new_figure
    fig, axes = new_figure(1, 2, figsize=(13.0, 5.5))
    ax, bx = axes[0]
    N = len(res.t)
    est = loop.est[:N]
    ax.plot(res.x[:, 0], res.x[:, 1], "C0", label="true path")
    ax.plot(est[:, 0], est[:, 1], "C1", lw=0.8, label="EKF estimate")
    if rep["task"] == "setpoint":
        ax.plot(*rep["setpoint"][:2], "k*", ms=12, label="setpoint")
    else:
        ax.plot(res.info["xt"], res.info["yt"], "k--", lw=1, label="target path")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(rep["scenario"])
    for i, (name, c) in enumerate((("vx (m/s)", "C0"), ("vy (m/s)", "C2"), ("omega (rad/s)", "C3")), start=3):
        bx.plot(res.t, res.x[:, i], c, lw=1.5, label=f"true {name}")
        bx.plot(res.t, est[:, i], c, lw=0.7, ls=":", label=f"EKF {name}")
    bx.set_xlabel("time (s)")
    bx.set_ylabel("velocity (m/s, rad/s)")
    bx.legend(loc="best", fontsize=7, ncol=2)
    r = rep["rms_estimate_error_last_half"]
    bx.set_title(f"estimate RMS (last half): vx {100 * r['vx']:.2f} cm/s, omega {r['omega']:.4f} rad/s")
    if rep["task"] == "setpoint":
        key = (f"TRUE final error {100 * rep['final_position_error']:.2f} cm, "
               f"{rep['final_heading_error_deg']:.2f} deg")
    else:
        key = f"TRUE RMS error after convergence {100 * rep['rms_position_error']:.3f} cm"
    fig.suptitle(f"usv-ekf {rep['task']}: {key}")
    return fig


def cmd_usv_ekf(args) -> int:
    from ..sim.output import check_output_paths, exit_code, save_figure, write_json_result
    check_output_paths(args)
    rep, res, loop = run_usv(args)
    if args.json is not None:
        write_json_result(args.json, rep)
    if args.plot is not None:
        save_figure(plot_usv(rep, res, loop), args.plot)
    f, r = rep["filter"], rep["rms_estimate_error_last_half"]
    if args.task == "setpoint":
        head = (f"TRUE final error {100 * rep['final_position_error']:.2f} cm, {rep['final_heading_error_deg']:.2f} deg, "
                f"max over the last 5 s {100 * rep['max_position_error_final_window']:.2f} cm")
    else:
        head = f"TRUE RMS error after convergence {100 * rep['rms_position_error']:.3f} cm"
    label = rep["scenario"] if rep["scenario"].startswith("usv-ekf") else f"usv-ekf {rep['scenario']}"
    print(f"{label}: {head}; force-increment sign changes (last half) "
          f"{rep['force_increment_sign_changes_last_half']}; EKF RMS error (last half) vx {100 * r['vx']:.2f} cm/s, "
          f"vy {100 * r['vy']:.2f} cm/s, omega {r['omega']:.4f} rad/s; frames fused {f['fused']}, gated {f['gated']}, "
          f"resets {f['resets']}" + ("" if rep["within_target"] else f"; outside the target ({rep['target']})"))
    return exit_code(rep["within_target"])
