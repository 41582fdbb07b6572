"""``nhgen simulate robot-track | robot-coordinate | robot-avoid`` (thesis Chapter 2).

Each scenario reads its declaration from ``models/trajectories/<name>.toml``
(``--trajectory`` for another file), the Kanayama gains from
``models/controllers/kanayama.toml`` (``--controller``), runs the simulated
robot(s) of :mod:`nhgen.sim.robot` on the generated laws and writes the
reported figures with ``--json`` and the plots with ``--plot``.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ArgumentError
from ..symbolic.robot_laws import KANAYAMA_FILE, load_kanayama
from ..symbolic.trajectory import load_trajectory
from .avoidance import AvoidanceSupervisor, Obstacle, assign_slots
from .common import add_output_arguments, check_output_paths, new_figure, positive_float, save_figure, \
    write_json_result, wrap_angle
from .robot import LAW_SOURCE, Cycle, Ramp, ReferenceGenerator, RobotConfig, Target, simulate_robot

THESIS = {
    "robot-track": {"error_ratio": ">= 5", "open_loop_peak_cm": 10, "closed_loop_peak_cm": 2,
                    "high_slip_camera_error_cm": "up to about 40 (Fig. 2.9)"},
    "robot-coordinate": {"max_deviation_cm": 2},
    "robot-avoid": {"clearance": "positive (Fig. 2.12)"},
}


def _common(p, default):
    p.add_argument("--trajectory", default=default, metavar="NAME|FILE",
                   help=f"trajectory declaration (default: models/trajectories/{default}.toml)")
    p.add_argument("--controller", default=str(KANAYAMA_FILE), metavar="FILE", help="Kanayama gains file")
    p.add_argument("--duration", type=positive_float, default=None, help="override the declared duration (s)")
    p.add_argument("--seed", type=int, default=1, help="noise seed")
    p.add_argument("--feedback", choices=("encoder", "camera"), default="encoder",
                   help="pose fed back to the law: odometry (thesis) or odometry corrected by the camera")
    add_output_arguments(p)


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("robot-track", help="orbit past two obstacles: open vs closed loop, slip (Figs. 2.3-2.9)")
    _common(p, "tracking_demo")
    p.set_defaults(func=cmd_track)
    p = subparsers.add_parser("robot-coordinate", help="N robots join one ellipse at evenly spaced phases (Fig. 2.10)")
    _common(p, "coordination")
    p.set_defaults(func=cmd_coordinate)
    p = subparsers.add_parser("robot-avoid", help="target tracking around obstacles with limit cycles (Fig. 2.12)")
    _common(p, "avoidance")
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
def run_track(spec, gains, duration=None, seed=1, feedback="encoder", progress=True):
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
    cfg = RobotConfig(seed=seed)
    runs = {}
    for name, closed in (("open_loop", False), ("closed_loop", True)):
        ref = ReferenceGenerator(start, cyc, _ramp(spec))
        runs[name] = simulate_robot(ref, dur, cfg, closed_loop=closed, feedback=feedback, gains=gains,
                                    heading=spec.get("scenario.heading"), label=f"robot-track {name}",
                                    progress=progress)
    # slip scenario: high slip, tighter orbit (Figs. 2.8, 2.9); the low-slip case is the closed loop above
    slip_cyc = cycle(spec.get("slip.radius", 0.3), spec.get("slip.Omega", 0.5))
    ref = ReferenceGenerator(start, slip_cyc, _ramp(spec))
    hcfg = RobotConfig.high_slip(seed=seed)
    runs["high_slip"] = simulate_robot(ref, dur, hcfg, closed_loop=True, feedback=feedback, gains=gains,
                                       heading=spec.get("scenario.heading"), label="robot-track high-slip",
                                       progress=progress)
    out = {"thesis": THESIS["robot-track"], "duration": dur, "feedback": feedback}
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
    out["error_ratio_encoder"] = out["open_loop"]["max_error_encoder"] / out["closed_loop"]["max_error_encoder"]
    out["error_ratio_true"] = out["open_loop"]["max_error_true"] / out["closed_loop"]["max_error_true"]
    _speed_check(list(runs.values()), cfg, out)
    out["law_source"] = _law_source()
    return out, runs, obstacles


def _circle(ax, c, r, **kw):
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(c[0] + r * np.cos(th), c[1] + r * np.sin(th), **kw)


def cmd_track(args):
    check_output_paths(args)
    spec = load_trajectory(args.trajectory)
    gains = load_kanayama(args.controller)
    out, runs, obstacles = run_track(spec, gains, args.duration, args.seed, args.feedback, not args.quiet)
    if args.json:
        write_json_result(args.json, out)
    if args.plot:
        fig, ax = new_figure(2, 3, figsize=(15, 8.5))
        a = ax[0][0]
        r = runs["closed_loop"]
        a.plot(r.reference[:, 0], r.reference[:, 1], "k-", label="Reference")
        a.plot(runs["open_loop"].encoder[:, 0], runs["open_loop"].encoder[:, 1], "r--", label="Open loop (encoder)")
        a.plot(r.encoder[:, 0], r.encoder[:, 1], "b-.", label="Closed loop (encoder)")
        for o in obstacles:
            _circle(a, o.centre, o.radius, color="gray", ls="--")
        a.set_title("Figs. 2.3/2.4: paths from encoder signals")
        for j, name in enumerate(("open_loop", "closed_loop")):
            e = runs[name].error("encoder") * 100
            ax[0][1 + j].plot(runs[name].t, e[:, 0], label="ex")
            ax[0][1 + j].plot(runs[name].t, e[:, 1], label="ey")
            ax[0][1 + j].set_title(f"Fig. 2.5: {name.replace('_', ' ')} error (cm)")
            ax[0][1 + j].set_xlabel("time (s)")
        for j, (name, title) in enumerate((("closed_loop", "Fig. 2.6: low slip"), ("high_slip", "Fig. 2.8: high slip"))):
            rr = runs[name]
            b = ax[1][j]
            b.plot(rr.reference[:, 0], rr.reference[:, 1], "k-", label="Reference")
            b.plot(rr.encoder[:, 0], rr.encoder[:, 1], "b-.", label="Encoder")
            b.plot(rr.camera[:, 0], rr.camera[:, 1], "g.", ms=1.5, label="Camera")
            b.set_title(title)
        rr = runs["high_slip"]
        ec = rr.error("camera") * 100
        ax[1][2].plot(rr.t, ec[:, 0], label="ex")
        ax[1][2].plot(rr.t, ec[:, 1], label="ey")
        ax[1][2].set_title("Fig. 2.9: camera-based error with slip (cm)")
        for row in ax:
            for b in row:
                b.legend(fontsize=7)
        for b in (ax[0][0], ax[1][0], ax[1][1]):
            b.set_aspect("equal")
            b.set_xlabel("x (m)")
            b.set_ylabel("y (m)")
        save_figure(fig, args.plot)
    print(f"robot-track: max error open {100 * out['open_loop']['max_error_encoder']:.1f} cm, closed "
          f"{100 * out['closed_loop']['max_error_encoder']:.1f} cm (encoder), ratio {out['error_ratio_encoder']:.1f}; "
          f"high-slip camera error {100 * out['high_slip']['max_error_camera']:.1f} cm")
    return 0


# --------------------------------------------------------------------------- robot-coordinate
def coordination_cycle(spec):
    return Cycle(a=spec["ellipse.a"], b=spec["ellipse.b"], phi=spec.get("ellipse.phi", 0.0),
                 direction=spec.get("ellipse.direction", 1.0), centre=tuple(spec.get("ellipse.centre", (0, 0))),
                 centre_velocity=tuple(spec.get("ellipse.centre_velocity", (0, 0))),
                 phi_rate=spec.get("ellipse.phi_rate", 0.0), Omega=spec["rate.Omega"],
                 k1=spec["gains.k1"], k2=spec["gains.k2"])


def run_coordinate(spec, gains, duration=None, seed=1, feedback="encoder", progress=True,
                   level_band=0.02, phase_band=0.02):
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
        runs.append(simulate_robot(ref, dur, RobotConfig(seed=seed + i), feedback=feedback, gains=gains,
                                   heading=spec.get("scenario.heading"), label=f"robot-coordinate {i + 1}",
                                   progress=progress))
    t = runs[0].t
    n = len(runs)
    levels = np.array([[cyc.level(x, y, tt) for (x, y), tt in zip(r.reference[:, :2], r.t)] for r in runs])
    phases = np.array([[cyc.phase(x, y, tt) for (x, y), tt in zip(r.reference[:, :2], r.t)] for r in runs])
    # phase of robot i relative to robot 0 should be its slot difference
    spacing_err = np.array([wrap_angle(phases[i] - phases[0] - (slots[i] - slots[0])) for i in range(n)])
    conv = np.nonzero(np.any(np.abs(levels) > level_band, axis=0) | np.any(np.abs(spacing_err) > phase_band, axis=0))[0]
    k_conv = conv[-1] + 1 if conv.size else 0
    converged = k_conv < len(t)
    t_conv = float(t[k_conv]) if converged else math.nan
    sl = slice(k_conv, None)
    out = {"thesis": THESIS["robot-coordinate"], "duration": dur, "feedback": feedback,
           "slots_rad": slots, "starts": starts, "converged": bool(converged), "convergence_time": t_conv,
           "convergence_criterion": {"level_band": level_band, "phase_band_rad": phase_band},
           "robots": []}
    for i, r in enumerate(runs):
        enc = r.distance("encoder")
        tru = r.distance("true")
        out["robots"].append({
            "start": starts[i], "slot_rad": slots[i],
            "max_deviation_encoder_after_convergence": float(enc[sl].max()) if converged else None,
            "max_deviation_true_after_convergence": float(tru[sl].max()) if converged else None,
            "max_deviation_encoder": float(enc.max()), "max_deviation_true": float(tru.max()),
            "min_level_reference": float(levels[i].min()),
        })
    out["max_deviation_after_convergence"] = max((rb["max_deviation_encoder_after_convergence"] or math.nan)
                                                 for rb in out["robots"]) if converged else None
    out["max_phase_spacing_error_after_convergence"] = float(np.max(np.abs(spacing_err[:, sl]))) if converged else None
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
    spec = load_trajectory(args.trajectory)
    gains = load_kanayama(args.controller)
    out, runs, cyc, phases, slots = run_coordinate(spec, gains, args.duration, args.seed, args.feedback,
                                                   not args.quiet)
    if args.json:
        write_json_result(args.json, out)
    if args.plot:
        fig, ax = new_figure(1, 2, figsize=(13, 5.5))
        a = ax[0][0]
        th = np.linspace(0, 2 * np.pi, 300)
        c, s = math.cos(cyc.phi), math.sin(cyc.phi)
        ex, ey = cyc.a * np.cos(th), cyc.b * np.sin(th)
        a.plot(cyc.centre[0] + c * ex - s * ey, cyc.centre[1] + s * ex + c * ey, "k:", lw=0.8)
        for i, r in enumerate(runs):
            a.plot(r.reference[:, 0], r.reference[:, 1], "-", lw=0.8, label=f"reference {i + 1}")
            a.plot(r.encoder[:, 0], r.encoder[:, 1], "--", lw=0.8, label=f"encoder {i + 1}")
            marks = [int(round(tm / 0.01)) for tm in (0, 2, 4, 6) if tm / 0.01 < len(r.t)]
            a.plot(r.encoder[marks, 0], r.encoder[marks, 1], "o", ms=4)
        a.set_aspect("equal")
        a.set_title("Fig. 2.10: coordinated robots (markers every 2 s for 6 s)")
        a.legend(fontsize=7)
        b = ax[0][1]
        t = runs[0].t
        for i in range(1, len(runs)):
            b.plot(t, np.degrees(wrap_angle(phases[i] - phases[0])), label=f"phase {i + 1} - phase 1")
            b.axhline(math.degrees(wrap_angle(slots[i] - slots[0])), color="gray", ls=":")
        b.set_xlabel("time (s)")
        b.set_ylabel("deg")
        b.set_title("phase spacing on the ellipse")
        b.legend(fontsize=7)
        save_figure(fig, args.plot)
    dev = out["max_deviation_after_convergence"]
    print(f"robot-coordinate: converged at {out['convergence_time']:.1f} s; max deviation after convergence "
          f"{100 * dev:.2f} cm; min inter-robot distance {out['min_inter_robot_distance']:.3f} m"
          if dev is not None else "robot-coordinate: did not converge within the run")
    return 0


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


def run_avoid(spec, gains, duration=None, seed=1, feedback="encoder", progress=True, obstacle_velocities=None):
    dur = duration or spec["scenario.duration"]
    start = tuple(spec["scenario.start"])
    k = spec["gains.k"]
    target = Target(tuple(spec["target.position"]), tuple(spec.get("target.velocity", (0, 0))), k, k)
    cs = spec["obstacles.centres"]
    radii = spec.get("obstacles.radii", [0.15] * len(cs))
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

    run = simulate_robot(ref, dur, RobotConfig(seed=seed), feedback=feedback, gains=gains,
                         heading=spec.get("scenario.heading"), supervisor=sup, stop=stop,
                         label="robot-avoid", progress=progress)
    dist_enc = np.hypot(run.encoder[:, 0] - target.position[0], run.encoder[:, 1] - target.position[1])
    idx = np.nonzero(dist_enc < tol)[0]
    out = {"thesis": THESIS["robot-avoid"], "duration": dur, "feedback": feedback,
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
    spec = load_trajectory(args.trajectory)
    gains = load_kanayama(args.controller)
    vels = parse_obstacle_velocities(args.obstacle_velocity, len(spec["obstacles.centres"]))
    out, run, obstacles, target, sup = run_avoid(spec, gains, args.duration, args.seed, args.feedback,
                                                 not args.quiet, obstacle_velocities=vels)
    if args.json:
        write_json_result(args.json, out)
    if args.plot:
        fig, ax = new_figure(1, 1, figsize=(10, 5))
        a = ax[0][0]
        a.plot(run.reference[:, 0], run.reference[:, 1], "k-", label="Reference")
        a.plot(run.encoder[:, 0], run.encoder[:, 1], "b-.", label="Encoder")
        a.plot(run.camera[:, 0], run.camera[:, 1], "g.", ms=1.5, label="Camera")
        for i, o in enumerate(obstacles):
            _circle(a, o.centre, o.radius, color="gray")
            _circle(a, o.centre, o.radius + sup.margin, color="gray", ls=":")
            a.annotate(f"obstacle {i + 1}", o.centre, ha="center")
            if any(o.velocity):           # a moving obstacle: its track and its boundary at the end
                end = o.at(float(run.t[-1]))
                a.plot([o.centre[0], end[0]], [o.centre[1], end[1]], color="gray", lw=0.8)
                _circle(a, end, o.radius, color="gray", ls="--")
        for j, sw in enumerate(sup.switches):
            kk = int(round(sw["t"] / 0.01))
            if kk < len(run.t):
                a.plot(*run.reference[kk, :2], "rs")
                a.annotate(f"{j + 2}: {sw['to']}", run.reference[kk, :2], fontsize=7)
        a.plot(*target.position, "r*", ms=10)
        a.set_aspect("equal")
        a.set_title("Fig. 2.12: obstacle avoidance")
        a.legend(fontsize=7)
        save_figure(fig, args.plot)
    print(f"robot-avoid: min clearance {min(out['min_clearance_true']):.3f} m, target reached at "
          f"{out['time_to_target']} s, {len(out['switches'])} switch(es)")
    return 0
