"""``nhgen simulate robot-track | robot-coordinate | robot-avoid`` (thesis Chapter 2).

Each scenario reads its declaration from ``<trajectories>/<name>.toml``
(``--trajectory`` for another file) and the Kanayama gains from
``<controllers>/kanayama.toml`` (``--controller``) with the light loader
:mod:`nhgen.model.settings`, runs the simulated robot(s) of
:mod:`nhgen.sim.plants.robot` on the generated laws (no SymPy) and writes the
reported figures with ``--json`` and the plots with ``--plot``.

Exit code: 0 when the run converged (robot-track: the closed loop stays within
2 cm over the last 5 s; robot-coordinate: every reference on the ellipse and
held; robot-avoid: target reached), 1 when it did not, 2 for bad input.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ...errors import ArgumentError
from ...model.settings import load_kanayama, load_trajectory
from ..controllers.avoidance import AvoidanceSupervisor, Obstacle, assign_slots
from ..controllers.laws import LAW_SOURCE
from ..controllers.reference import Cycle, Ramp, ReferenceGenerator, Target
from ..loop import check_steps, reach_time, wrap_angle
from ..output import add_output_arguments, check_output_paths, exit_code, save_figure, write_json_result
from ..plants.robot import RobotConfig, simulate_robot

THESIS = {
    "robot-track": {"error_ratio": ">= 5", "open_loop_peak_cm": 10, "closed_loop_peak_cm": 2,
                    "high_slip_camera_error_cm": "up to about 40 (Fig. 2.9)"},
    "robot-coordinate": {"max_deviation_cm": 2},
    "robot-avoid": {"clearance": "positive (Fig. 2.12)"},
}


def _number(argument, text, kind=float):
    """Parse one numeric option; all checks are ours so that every bad value is ``nhgen: error: ARG: ...``."""
    try:
        return kind(text)
    except (TypeError, ValueError):
        what = "a whole number" if kind is int else "a number"
        raise ArgumentError(argument, f"expected {what}, got {text!r}") from None


def _positive(argument, text):
    v = _number(argument, text)
    if not (math.isfinite(v) and v > 0):
        raise ArgumentError(argument, f"must be positive and finite, got {text}")
    return v


#: reference gains each scenario accepts in ``--gain`` (TOML key ``gains.<name>``), besides kx, ky, ktheta
REFERENCE_GAINS = {"robot-track": ("k1", "k2"), "robot-coordinate": ("k1", "k2", "kappa"),
                   "robot-avoid": ("k",)}
KANAYAMA_GAINS = ("kx", "ky", "ktheta")        # the fields of the gains file (nhgen.model.settings)


def kanayama_gain_names() -> tuple[str, ...]:
    """The Kanayama gains the generated law takes, from the ``diffdrive/kanayama`` manifest."""
    from ..bundles import bundle
    names = tuple((bundle("diffdrive", "kanayama").data.get("controller") or {}).get("gains") or ())
    return tuple(n for n in KANAYAMA_GAINS if n in names) + tuple(n for n in names if n not in KANAYAMA_GAINS)
CAMERA_RATE = 20.0      # Hz; the control rate must be a whole multiple of it
MIN_SAMPLES = 10        # a run shorter than this many control periods has no meaningful figures
#: robot-track convergence: the closed-loop encoder error stays within this band over the last TRACK_HOLD s
TRACK_BAND = 0.02       # m, the thesis' closed-loop figure (about 2 cm)
TRACK_HOLD = 5.0        # s
#: floats recorded per control sample of one robot (t, state, measurement, inputs, logs, noise)
FLOATS_PER_STEP = 32


def _common(p, default, scenario):
    p.add_argument("--trajectory", default=default, metavar="NAME|FILE",
                   help=f"trajectory declaration (default: models/trajectories/{default}.toml)")
    p.add_argument("--controller", default=None, metavar="FILE", help="Kanayama gains file (default: the project's controllers/kanayama.toml)")
    p.add_argument("--rate", default="100", metavar="HZ",
                   help="control and encoder rate, a multiple of the 20 Hz camera (default 100)")
    p.add_argument("--duration", default=None, metavar="S",
                   help="override the declared duration (s)")
    p.add_argument("--gain", action="append", default=[], metavar="NAME=VALUE",
                   help="override a gain, repeatable: Kanayama kx, ky, ktheta; reference "
                        + ", ".join(REFERENCE_GAINS[scenario]))
    p.add_argument("--seed", "--noise-seed", dest="seed", default="1", metavar="N",
                   help="slip and camera noise seed, >= 0 (default 1)")
    p.add_argument("--feedback", choices=("encoder", "camera"), default="encoder",
                   help="pose fed back to the law: odometry (thesis) or odometry corrected by the camera")
    p.add_argument("--slip", choices=tuple(RobotConfig.SLIP), default="low",
                   help="wheel slip: none, low (rubber wheels, default) or high (plastic wheels, Figs. 2.8, 2.9)")
    add_output_arguments(p)


def _finite_positive(argument, name, v):
    if not (math.isfinite(v) and v > 0):
        raise ArgumentError(argument, f"{name} must be positive and finite, got {v:g}")


def apply_options(args, scenario):
    """Validate the shared options and apply ``--gain``: ``(spec, gains, rate)``; nothing is run yet.

    ``args.seed`` and ``args.duration`` are replaced by their validated values.
    """
    rate = _positive("--rate", args.rate)
    seed = _number("--seed", args.seed, int)
    if seed < 0:
        raise ArgumentError("--seed", f"must be >= 0 (a noise generator seed), got {seed}")
    args.seed = seed
    if args.duration is not None:
        args.duration = _positive("--duration", args.duration)
    spec = load_trajectory(args.trajectory)
    gains = load_kanayama(args.controller)
    ratio = rate / CAMERA_RATE
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ArgumentError("--rate", f"must be a whole multiple of the {CAMERA_RATE:g} Hz camera rate, got {rate:g}")
    dur = args.duration if args.duration is not None else spec["scenario.duration"]
    if dur * rate < MIN_SAMPLES:
        raise ArgumentError("--duration", f"must be at least {MIN_SAMPLES} control periods "
                                          f"({MIN_SAMPLES / rate:g} s at {rate:g} Hz), got {dur:g}")
    runs = {"robot-track": 3, "robot-coordinate": len(spec.get("coordination.robots", [])) or 1}.get(scenario, 1)
    check_steps(dur, rate, runs=runs, floats_per_step=FLOATS_PER_STEP)
    kan, ref = {}, {}
    kan_names = kanayama_gain_names()
    for item in args.gain:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep:
            raise ArgumentError("--gain", f"expected NAME=VALUE, got {item!r}")
        try:
            v = float(value)
        except ValueError:
            raise ArgumentError("--gain", f"{name}: not a number: {value!r}") from None
        if name in kan_names:
            _finite_positive("--gain", name, v)
            kan[name] = v
        elif name in REFERENCE_GAINS[scenario]:
            _finite_positive("--gain", name, v)
            if name == "kappa" and not v < 1:
                raise ArgumentError("--gain", f"kappa must lie in (0, 1) so every robot keeps its direction, got {v:g}")
            ref[f"gains.{name}" if name != "kappa" else "coordination.kappa"] = v
        else:
            raise ArgumentError("--gain", f"unknown gain {name!r} (allowed: "
                                          f"{', '.join(kan_names + REFERENCE_GAINS[scenario])})")
    if kan:
        gains = replace(gains, **kan)
    if ref:
        spec = replace(spec, values={**spec.values, **ref})
    return spec, gains, rate


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("robot-track", help="orbit past two obstacles: open vs closed loop, slip (Figs. 2.3-2.9)")
    _common(p, "tracking_demo", "robot-track")
    p.set_defaults(func=cmd_track)
    p = subparsers.add_parser("robot-coordinate", help="N robots join one ellipse at evenly spaced phases (Fig. 2.10)")
    _common(p, "coordination", "robot-coordinate")
    p.set_defaults(func=cmd_coordinate)
    p = subparsers.add_parser("robot-avoid", help="target tracking around obstacles with limit cycles (Fig. 2.12)")
    _common(p, "avoidance", "robot-avoid")
    p.add_argument("--obstacle", action="append", default=[], metavar="N:X,Y[,R]",
                   help="move obstacle N (1-based) to (X, Y), optionally with radius R (m); repeatable, e.g. "
                        "2:1,-0.1 (overrides obstacles.centres / radii)")
    p.add_argument("--obstacle-velocity", action="append", default=[], metavar="N:VX,VY",
                   help="constant velocity (m/s) of obstacle N (1-based), e.g. 2:0,-0.01; repeatable "
                        "(overrides obstacles.velocities)")
    p.set_defaults(func=cmd_avoid)


def _ramp(spec):
    return Ramp(period=spec.get("ramp.period", 5.0), floor=spec.get("ramp.floor", 0.01))


def _clearance(path, obstacles, t=None):
    """Minimum distance from ``path`` (N, >=2) to each obstacle's boundary (obstacles may move)."""
    out = []
    for o in obstacles:
        if t is None:
            c = np.array(o.centre)[None, :]
        else:
            c = np.array(o.centre)[None, :] + np.array(o.velocity)[None, :] * np.asarray(t)[:, None]
        out.append(float(np.min(np.hypot(path[:, 0] - c[:, 0], path[:, 1] - c[:, 1]) - o.radius)))
    return out


def _speed_check(runs, cfg, out):
    vmax = max(float(np.max(r.reference[:, 3])) for r in runs)
    out["max_reference_speed"] = vmax
    out["robot_speed_limit"] = cfg.r * cfg.w_max
    if vmax > cfg.r * cfg.w_max:
        import sys
        print(f"nhgen: warning: the reference reaches {vmax:.3f} m/s, above the robot's "
              f"{cfg.r * cfg.w_max:.3f} m/s; lengthen ramp.period", file=sys.stderr)


def _law_source():
    return {f"{m}/{b}": s for (m, b), s in sorted(LAW_SOURCE.items())}


# --------------------------------------------------------------------------- robot-track
def run_track(spec, gains, duration=None, seed=1, feedback="encoder", progress=True, rate=100.0, slip="low"):
    dur = duration or spec["scenario.duration"]
    start = tuple(spec["scenario.start"])
    R0 = spec["orbit.radius"]
    centre = tuple(spec["orbit.centre"])
    obstacles = [Obstacle(tuple(c), spec["orbit.obstacle_radius"]) for c in spec.get("orbit.obstacles", [])]
    d = spec.get("ellipse.direction", 1.0)

    def cycle(radius, Omega):
        return Cycle(a=radius, b=radius, direction=d, centre=centre, Omega=Omega,
                     k1=spec["gains.k1"], k2=spec["gains.k2"])

    cyc = cycle(R0, spec["rate.Omega"])
    if cyc.level(*start, 0.0) <= 0:
        raise ArgumentError("scenario.start", f"start {start} is inside the orbit: a limit-cycle reference "
                            "started inside converges from inside (documented), but this demo approaches from outside")
    cfg = RobotConfig.with_slip(slip, seed=seed, dt=1.0 / rate)
    runs = {}
    for name, closed in (("open_loop", False), ("closed_loop", True)):
        ref = ReferenceGenerator(start, cyc, _ramp(spec))
        runs[name] = simulate_robot(ref, dur, cfg, closed_loop=closed, feedback=feedback, gains=gains,
                                    heading=spec.get("scenario.heading"), label=f"robot-track {name}",
                                    progress=progress)
    # slip scenario: high slip, tighter orbit (Figs. 2.8, 2.9); the low-slip case is the closed loop above
    slip_cyc = cycle(spec.get("slip.radius", 0.3), spec.get("slip.Omega", 0.5))
    ref = ReferenceGenerator(start, slip_cyc, _ramp(spec))
    hcfg = RobotConfig.high_slip(seed=seed, dt=1.0 / rate)
    runs["high_slip"] = simulate_robot(ref, dur, hcfg, closed_loop=True, feedback=feedback, gains=gains,
                                       heading=spec.get("scenario.heading"), label="robot-track high-slip",
                                       progress=progress)
    out = {"thesis": THESIS["robot-track"], "duration": dur, "feedback": feedback, "rate": rate, "seed": seed,
           "slip": slip,
           "gains": {"kx": gains.kx, "ky": gains.ky, "ktheta": gains.ktheta,
                     "k1": spec["gains.k1"], "k2": spec["gains.k2"]}}
    for name, r in runs.items():
        enc = r.distance("encoder")
        tru = r.distance("true")
        cam = r.distance("camera")
        out[name] = {"max_error_encoder": float(enc.max()), "max_error_true": float(tru.max()),
                     "max_error_camera": float(cam.max()),
                     "max_encoder_true_gap": float(np.max(np.hypot(*(r.encoder[:, :2] - r.true[:, :2]).T))),
                     "final_encoder_true_gap": float(np.hypot(*(r.encoder[-1, :2] - r.true[-1, :2])))}
        if name != "high_slip":
            out[name]["min_clearance"] = _clearance(r.true, obstacles)
    cl = runs["closed_loop"]
    late = cl.t >= cl.t[-1] - TRACK_HOLD
    out["closed_loop"]["max_error_encoder_last_5s"] = float(cl.distance("encoder")[late].max())
    out["converged"] = bool(out["closed_loop"]["max_error_encoder_last_5s"] < TRACK_BAND)
    out["convergence_criterion"] = {"closed_loop_encoder_error_band_m": TRACK_BAND, "over_last_s": TRACK_HOLD}
    out["error_ratio_encoder"] = _ratio(out["open_loop"]["max_error_encoder"], out["closed_loop"]["max_error_encoder"])
    out["error_ratio_true"] = _ratio(out["open_loop"]["max_error_true"], out["closed_loop"]["max_error_true"])
    _speed_check(list(runs.values()), cfg, out)
    out["law_source"] = _law_source()
    return out, runs, obstacles


def _ratio(a, b):
    """``a / b``; None (JSON null) when ``b`` is zero (no closed-loop error to compare with)."""
    return a / b if b > 0 else None


def cmd_track(args):
    check_output_paths(args)
    spec, gains, rate = apply_options(args, "robot-track")
    out, runs, obstacles = run_track(spec, gains, args.duration, args.seed, args.feedback, not args.quiet, rate,
                                     args.slip)
    if args.json is not None:
        write_json_result(args.json, out)
    if args.plot is not None:
        from ..plots.robot import plot_track
        save_figure(plot_track(out, runs, obstacles), args.plot)
    ratio = out["error_ratio_encoder"]
    print(f"robot-track: max error open {100 * out['open_loop']['max_error_encoder']:.1f} cm, closed "
          f"{100 * out['closed_loop']['max_error_encoder']:.1f} cm (encoder), ratio "
          f"{'n/a' if ratio is None else f'{ratio:.1f}'}; true pose closed "
          f"{100 * out['closed_loop']['max_error_true']:.1f} cm; "
          f"high-slip camera error {100 * out['high_slip']['max_error_camera']:.1f} cm"
          + ("" if out["converged"] else f"; not converged (closed loop outside {100 * TRACK_BAND:g} cm "
                                         f"in the last {TRACK_HOLD:g} s)"))
    return exit_code(out["converged"])


# --------------------------------------------------------------------------- robot-coordinate
def coordination_cycle(spec):
    return Cycle(a=spec["ellipse.a"], b=spec["ellipse.b"], phi=spec.get("ellipse.phi", 0.0),
                 direction=spec.get("ellipse.direction", 1.0), centre=tuple(spec.get("ellipse.centre", (0, 0))),
                 centre_velocity=tuple(spec.get("ellipse.centre_velocity", (0, 0))),
                 phi_rate=spec.get("ellipse.phi_rate", 0.0), Omega=spec["rate.Omega"],
                 k1=spec["gains.k1"], k2=spec["gains.k2"])


def ellipse_distance(cyc, xy, t):
    """First-order distance of points ``xy`` (N, 2) to the ellipse (2.18) at times ``t``: ``|l| / |grad l|``."""
    t = np.asarray(t, dtype=float)
    xo = cyc.centre[0] + cyc.centre_velocity[0] * t
    yo = cyc.centre[1] + cyc.centre_velocity[1] * t
    phi = cyc.phi + cyc.phi_rate * t
    c, s = np.cos(phi), np.sin(phi)
    dx, dy = xy[:, 0] - xo, xy[:, 1] - yo
    xi1, xi2 = c * dx + s * dy, -s * dx + c * dy
    lvl = (xi1 / cyc.a) ** 2 + (xi2 / cyc.b) ** 2 - 1.0
    grad = 2.0 * np.hypot(xi1 / cyc.a ** 2, xi2 / cyc.b ** 2)
    return np.abs(lvl) / np.maximum(grad, 1e-12)


def phase_settle_prediction(e0, band, kappa, Omega):
    """Time for the slot phase error to fall from ``e0`` to ``band`` under ``e' = -kappa Omega sin e``.

    The solution is ``tan(e/2) = tan(e0/2) exp(-kappa Omega t)`` (Section 2.3, slot clock, k1 = k2).
    """
    e0 = abs(e0)
    if e0 <= band:
        return 0.0
    return math.log(math.tan(e0 / 2) / math.tan(band / 2)) / (kappa * Omega)


def run_coordinate(spec, gains, duration=None, seed=1, feedback="encoder", progress=True, rate=100.0, slip="low",
                   distance_band=0.01, hold=5.0, phase_band=0.02):
    """Fig. 2.10.  Convergence: every reference within ``distance_band`` of the ellipse and staying
    there (:func:`nhgen.sim.common.reach_time`) for at least ``hold`` s.  The phase spacing is a separate
    result: its error after convergence, and the time it settles within ``phase_band``."""
    dur = duration or spec["scenario.duration"]
    cyc = coordination_cycle(spec)
    starts = [tuple(p) for p in spec["coordination.robots"]]
    if len(starts) < 1:
        raise ArgumentError("coordination.robots", "needs at least one robot")
    for i, s in enumerate(starts):
        lvl = cyc.level(*s, 0.0)
        if lvl < -0.99:
            raise ArgumentError("coordination.robots", f"robot {i + 1} at {s} starts at the ellipse centre "
                                "(an equilibrium of (2.17) with no defined phase)")
    for i in range(len(starts)):
        for j in range(i + 1, len(starts)):
            if math.dist(starts[i], starts[j]) < 1e-3:
                raise ArgumentError("coordination.robots", f"robots {i + 1} and {j + 1} start at the same point")
    slots = assign_slots(starts, cyc)
    kappa = spec.get("coordination.kappa", 0.5)
    runs = []
    for i, (s, slot) in enumerate(zip(starts, slots)):
        ref = ReferenceGenerator(s, (cyc, slot), _ramp(spec), kappa=kappa)
        cfg_i = RobotConfig.with_slip(slip, seed=seed + i, dt=1.0 / rate)
        runs.append(simulate_robot(ref, dur, cfg_i, feedback=feedback, gains=gains, heading=spec.get("scenario.heading"),
                                   label=f"robot-coordinate {i + 1}", progress=progress))
    t = runs[0].t
    n = len(runs)
    levels = np.array([[cyc.level(x, y, tt) for (x, y), tt in zip(r.reference[:, :2], r.t)] for r in runs])
    phases = np.array([[cyc.phase(x, y, tt) for (x, y), tt in zip(r.reference[:, :2], r.t)] for r in runs])
    # phase of robot i relative to robot 0 should be its slot difference
    spacing_err = np.array([wrap_angle(phases[i] - phases[0] - (slots[i] - slots[0])) for i in range(n)])
    spacing_max = np.max(np.abs(spacing_err), axis=0)
    dist = np.max([ellipse_distance(cyc, r.reference[:, :2], r.t) for r in runs], axis=0)
    t_conv = reach_time(t, dist, distance_band)
    converged = math.isfinite(t_conv) and t[-1] - t_conv >= hold
    k_conv = int(np.searchsorted(t, t_conv - 1e-9)) if converged else len(t)
    sl = slice(k_conv, None)
    t_phase = reach_time(t, spacing_max, phase_band)
    phase_held = math.isfinite(t_phase) and t[-1] - t_phase >= hold
    out = {"thesis": THESIS["robot-coordinate"], "duration": dur, "feedback": feedback, "rate": rate,
           "seed": seed, "gains": {"kx": gains.kx, "ky": gains.ky, "ktheta": gains.ktheta,
                                   "k1": spec["gains.k1"], "k2": spec["gains.k2"], "kappa": kappa},
           "slots_rad": slots, "starts": starts, "converged": bool(converged),
           "convergence_time": t_conv if converged else None,
           "convergence_criterion": {"reference_distance_to_ellipse_m": distance_band, "min_hold_s": hold,
                                     "definition": "every reference stays within the band from this time "
                                                   "to the end, for at least min_hold_s"},
           "robots": []}
    for i, r in enumerate(runs):
        dev = {w: r.distance(w) for w in ("encoder", "camera", "true")}
        rb = {"start": starts[i], "slot_rad": slots[i], "min_level_reference": float(levels[i].min())}
        for w, d in dev.items():
            key = "max_deviation_true" if w == "true" else f"max_deviation_measured_{w}"
            rb[f"{key}_after_convergence"] = float(d[sl].max()) if converged else None
            rb[f"{key}_whole_run"] = float(d.max())
        out["robots"].append(rb)
    for w in ("measured_encoder", "measured_camera", "true"):
        key = f"max_deviation_{w}"
        out[key] = max(rb[f"{key}_after_convergence"] for rb in out["robots"]) if converged else None
    out["max_phase_spacing_error_after_convergence"] = float(spacing_max[sl].max()) if converged else None
    out["phase_spacing"] = {
        "band_rad": phase_band, "settle_time": t_phase if phase_held else None,
        "predicted_settle_time": (t_conv + phase_settle_prediction(float(spacing_max[k_conv]), phase_band, kappa,
                                                                   cyc.Omega)) if converged else None,
        "max_error_after_settle": float(spacing_max[int(np.searchsorted(t, t_phase - 1e-9)):].max())
        if phase_held else None,
        "max_error_last_10s": float(spacing_max[t >= t[-1] - 10.0].max())}
    dmin = math.inf
    for i in range(n):
        for j in range(i + 1, n):
            dmin = min(dmin, float(np.min(np.hypot(*(runs[i].true[:, :2] - runs[j].true[:, :2]).T))))
    out["min_inter_robot_distance"] = dmin if n > 1 else None
    ref_min = math.inf
    for i in range(n):
        for j in range(i + 1, n):
            ref_min = min(ref_min, float(np.min(np.hypot(*(runs[i].reference[:, :2] - runs[j].reference[:, :2]).T))))
    out["min_inter_reference_distance"] = ref_min if n > 1 else None
    _speed_check(runs, RobotConfig(), out)
    out["law_source"] = _law_source()
    return out, runs, cyc, phases, slots


def cmd_coordinate(args):
    check_output_paths(args)
    spec, gains, rate = apply_options(args, "robot-coordinate")
    out, runs, cyc, phases, slots = run_coordinate(spec, gains, args.duration, args.seed, args.feedback,
                                                   not args.quiet, rate, args.slip)
    if args.json is not None:
        write_json_result(args.json, out)
    if args.plot is not None:
        from ..plots.robot import plot_coordinate
        save_figure(plot_coordinate(out, runs, cyc, phases, slots), args.plot)
    if out["converged"]:
        ph = out["phase_spacing"]
        print(f"robot-coordinate: references on the ellipse (1 cm) from {out['convergence_time']:.1f} s; max "
              f"deviation after it: measured {100 * out['max_deviation_measured_encoder']:.2f} cm (encoder), "
              f"{100 * out['max_deviation_measured_camera']:.2f} cm (camera), true "
              f"{100 * out['max_deviation_true']:.2f} cm ({args.feedback} feedback); phase spacing within "
              f"{ph['band_rad']:g} rad "
              + (f"from {ph['settle_time']:.1f} s" if ph["settle_time"] is not None else "not reached (and held)")
              + ("" if out["min_inter_robot_distance"] is None
                 else f"; min inter-robot distance {out['min_inter_robot_distance']:.3f} m"))
    else:
        print("robot-coordinate: not converged: the references did not reach the ellipse (1 cm) and stay "
              "there within the run")
    return exit_code(out["converged"])


# --------------------------------------------------------------------------- robot-avoid
def parse_obstacle_velocities(items, n):
    """``["N:VX,VY", ...]`` -> ``{index: (vx, vy)}`` (0-based), for ``--obstacle-velocity``."""
    out = {}
    for item in items:
        try:
            idx, vel = item.split(":")
            i = int(idx) - 1
            vx, vy = (float(v) for v in vel.split(","))
        except ValueError:
            raise ArgumentError("--obstacle-velocity", f"expected N:VX,VY, got {item!r}") from None
        if not 0 <= i < n:
            raise ArgumentError("--obstacle-velocity", f"obstacle {i + 1} does not exist (there are {n})")
        if not (math.isfinite(vx) and math.isfinite(vy)):
            raise ArgumentError("--obstacle-velocity", f"velocity must be finite, got {item!r}")
        out[i] = (vx, vy)
    return out


def parse_obstacles(items, n):
    """``["N:X,Y[,R]", ...]`` -> ``{index: (x, y, r or None)}`` (0-based), for ``--obstacle``."""
    out = {}
    for item in items:
        try:
            idx, pos = item.split(":")
            i = int(idx) - 1
            vals = [float(v) for v in pos.split(",")]
            if len(vals) not in (2, 3):
                raise ValueError
        except ValueError:
            raise ArgumentError("--obstacle", f"expected N:X,Y or N:X,Y,R, got {item!r}") from None
        if not 0 <= i < n:
            raise ArgumentError("--obstacle", f"obstacle {i + 1} does not exist (there are {n})")
        if not all(math.isfinite(v) for v in vals):
            raise ArgumentError("--obstacle", f"coordinates must be finite, got {item!r}")
        if len(vals) == 3 and not vals[2] > 0:
            raise ArgumentError("--obstacle", f"radius must be positive, got {item!r}")
        out[i] = (vals[0], vals[1], vals[2] if len(vals) == 3 else None)
    return out


def run_avoid(spec, gains, duration=None, seed=1, feedback="encoder", progress=True, obstacle_velocities=None,
              rate=100.0, obstacles_override=None, slip="low"):
    dur = duration or spec["scenario.duration"]
    start = tuple(spec["scenario.start"])
    k = spec["gains.k"]
    target = Target(tuple(spec["target.position"]), tuple(spec.get("target.velocity", (0, 0))), k, k)
    cs = [list(c) for c in spec["obstacles.centres"]]
    radii = list(spec.get("obstacles.radii", [0.15] * len(cs)))
    for i, (x, y, rad) in (obstacles_override or {}).items():
        cs[i] = [x, y]
        if rad is not None:
            radii[i] = rad
    vels = [tuple(v) for v in spec.get("obstacles.velocities", [[0.0, 0.0]] * len(cs))]
    for i, v in (obstacle_velocities or {}).items():
        vels[i] = v
    obstacles = [Obstacle(tuple(c), r, tuple(v)) for c, r, v in zip(cs, radii, vels)]
    sup = AvoidanceSupervisor(target, obstacles, margin=spec.get("avoidance.margin", 0.05),
                              speed=spec.get("avoidance.speed", 0.1), k=k,
                              restart_ramp=spec.get("avoidance.restart_ramp", True))
    sup.check_start(start)
    tol = spec.get("target.tolerance", 0.01)
    ref = ReferenceGenerator(start, target, _ramp(spec))
    reached = {}

    def stop(t, r):
        if math.dist(r.p, target.at(t)) < tol and "t" not in reached:
            reached["t"] = t
        return "target reached" if "t" in reached and t >= reached["t"] + 2.0 else None

    run = simulate_robot(ref, dur, RobotConfig.with_slip(slip, seed=seed, dt=1.0 / rate), feedback=feedback,
                         gains=gains,
                         heading=spec.get("scenario.heading"), supervisor=sup, stop=stop,
                         label="robot-avoid", progress=progress)
    dist_enc = np.hypot(run.encoder[:, 0] - target.position[0], run.encoder[:, 1] - target.position[1])
    idx = np.nonzero(dist_enc < tol)[0]
    out = {"thesis": THESIS["robot-avoid"], "duration": dur, "feedback": feedback, "rate": rate, "seed": seed,
           "slip": slip, "gains": {"kx": gains.kx, "ky": gains.ky, "ktheta": gains.ktheta, "k": k},
           "obstacles": [{"centre": list(o.centre), "radius": o.radius} for o in obstacles],
           "min_clearance_true": _clearance(run.true, obstacles, run.t),
           "min_clearance_encoder": _clearance(run.encoder, obstacles, run.t),
           "min_clearance_reference": _clearance(run.reference, obstacles, run.t),
           "cycle_radius_margin": sup.margin,
           "time_to_target_reference": reached.get("t"),
           "time_to_target": float(run.t[idx[0]]) if idx.size else None,
           "final_distance_true": float(math.dist(run.true[-1, :2], target.at(run.t[-1]))),
           "switches": sup.switches, "tolerance": tol,
           "obstacle_velocities": [list(o.velocity) for o in obstacles]}
    _speed_check([run], RobotConfig(), out)
    out["law_source"] = _law_source()
    return out, run, obstacles, target, sup


def cmd_avoid(args):
    check_output_paths(args)
    spec, gains, rate = apply_options(args, "robot-avoid")
    n = len(spec["obstacles.centres"])
    vels = parse_obstacle_velocities(args.obstacle_velocity, n)
    where = parse_obstacles(args.obstacle, n)
    out, run, obstacles, target, sup = run_avoid(spec, gains, args.duration, args.seed, args.feedback,
                                                 not args.quiet, obstacle_velocities=vels, rate=rate,
                                                 obstacles_override=where, slip=args.slip)
    if args.json is not None:
        write_json_result(args.json, out)
    if args.plot is not None:
        from ..plots.robot import plot_avoid
        save_figure(plot_avoid(out, run, obstacles, target, sup), args.plot)
    modes = ", ".join(f"{sw['to']} @ {sw['t']:.2f} s" for sw in out["switches"])
    ttt = out["time_to_target"]
    print(f"robot-avoid: min clearance {min(out['min_clearance_true']):.3f} m (true pose), target "
          + ("not reached" if ttt is None else f"reached at {ttt:.2f} s") + f"; modes: {modes}")
    return exit_code(ttt is not None)
