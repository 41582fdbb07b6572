"""``nhgen simulate robot-ekf``: robot tracking on the generated EKF (docs/estimation.md).

Prints and records the TRUE pose error first, then what the estimator, the encoders and the
camera believed.  Exit code 0 when the true max error is within the target of the issue
(1 cm on ``--slip none|low``, 5 cm on ``--slip high``), 1 when not, 2 for bad input.
"""
from __future__ import annotations

import math

from ..errors import ArgumentError

#: true max tracking error targets (m) per surface
TARGET = {"none": 0.01, "low": 0.01, "high": 0.05}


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
    p.add_argument("--trajectory", default="tracking_demo", metavar="NAME|FILE",
                   help="trajectory declaration (default: models/trajectories/tracking_demo.toml)")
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


def run(args) -> tuple[dict, dict]:
    from ..model.settings import load_kanayama, load_trajectory
    from .robot import simulate_tracking, summarise
    seed = _int("--seed", args.seed)
    duration = None if args.duration is None else _float("--duration", args.duration, lo=0.1, hi=3600.0)
    dropout = _float("--dropout", args.dropout, lo=0.0, hi=0.999, open_lo=False)
    spec = load_trajectory(args.trajectory)
    if spec.kind != "tracking_demo":
        raise ArgumentError("--trajectory", f"expected a tracking_demo declaration, got kind {spec.kind!r}")
    gains = load_kanayama()
    from ..runtime import load_bundle
    surf = load_bundle("diffdrive", "ekf").data["estimator"].get("surface_slip", {})
    fp = {"enc_slip": surf[args.slip]} if args.slip in surf else {}
    run_ = simulate_tracking(spec, gains, slip=args.slip, feedback=args.feedback, seed=seed, duration=duration,
                             progress=not args.quiet, dropout=dropout, filter_params=fp)
    out = summarise(run_)
    target = TARGET[args.slip]
    out.update({"scenario": "robot-ekf", "slip": args.slip, "feedback": args.feedback, "seed": seed,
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
    return fig


def cmd_robot_ekf(args) -> int:
    from ..sim.output import check_output_paths, exit_code, save_figure, write_json_result
    check_output_paths(args)
    out, run_ = run(args)
    if args.json is not None:
        write_json_result(args.json, out)
    if args.plot is not None:
        save_figure(plot(out, run_), args.plot)
    b, f = out["belief"], out["filter"]
    print(f"robot-ekf ({out['slip']} slip, {out['feedback']} feedback): TRUE max error "
          f"{100 * out['true']['max_error']:.2f} cm (rms {100 * out['true']['rms_error']:.2f} cm, target "
          f"{100 * out['target_max_error_true']:g} cm); believed: EKF {100 * b['ekf']['max_error']:.2f} cm, "
          f"encoder {100 * b['encoder']['max_error']:.2f} cm, camera {100 * b['camera']['max_error']:.2f} cm; "
          f"EKF vs true max {100 * b['ekf']['max_position_error_vs_true']:.2f} cm; frames fused {f['fused']}, "
          f"gated {f['gated']}, stale {f['stale']}, non-finite {f['nonfinite']}, resets {f['resets']}")
    return exit_code(out["within_target"])
