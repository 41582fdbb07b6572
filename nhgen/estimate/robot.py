"""Robot tracking on the EKF estimate (no SymPy): slip, 100 Hz encoders, a delayed 20 Hz camera.

The robot of :class:`nhgen.sim.plants.robot.RobotConfig` (wheel-speed regulators with gain
mismatch, slip ``s0 + s_turn |omega| + noise``, 1-degree encoders) follows the
``tracking_demo`` orbit (Section 2.1.4) with the Kanayama law (2.6)-(2.7) fed by one of:

* ``fused``   the EKF ``diffdrive/ekf`` (encoder odometry (2.4) + camera pose, delayed);
* ``encoder`` the odometry (2.4) alone, as in the thesis;
* ``camera``  the latest delivered camera frame alone (20 Hz, delayed, noisy).

The camera frame is the true pose plus Gaussian noise at its exposure; it reaches the
controller ``latency`` later (the estimator file's ``camera.latency``).  Every law and the
filter are generated code, loaded through :mod:`nhgen.runtime`.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ArgumentError
from ..runtime import load_bundle
from ..sim.controllers.reference import Cycle, Ramp, ReferenceGenerator
from ..sim.loop import run_zoh, wrap_angle
from ..sim.plants.robot import RobotConfig
from .filter import DelayedEKF

FEEDBACK = ("fused", "encoder", "camera")


def _orbit(spec, high_slip: bool):
    centre = tuple(spec["orbit.centre"])
    d = spec.get("ellipse.direction", 1.0)
    if high_slip:
        radius, Omega = spec.get("slip.radius", 0.3), spec.get("slip.Omega", 0.5)
    else:
        radius, Omega = spec["orbit.radius"], spec["rate.Omega"]
    return Cycle(a=radius, b=radius, direction=d, centre=centre, Omega=Omega,
                 k1=spec["gains.k1"], k2=spec["gains.k2"])


def simulate_tracking(spec, gains, *, slip="low", feedback="fused", seed=1, duration=None, rate=100.0,
                      camera_sigma=None, progress=True, label="robot-ekf", dropout=0.0, filter_params=None) -> dict:
    """One closed-loop run on the ``tracking_demo`` orbit; returns the time series and the filter report."""
    dur = float(duration or spec["scenario.duration"])
    start = tuple(spec["scenario.start"])
    ref = ReferenceGenerator(start, _orbit(spec, slip == "high"), Ramp(period=spec.get("ramp.period", 5.0),
                                                                        floor=spec.get("ramp.floor", 0.01)))
    return simulate(ref, start, spec.get("scenario.heading"), dur, gains, slip=slip, feedback=feedback, seed=seed,
                    rate=rate, camera_sigma=camera_sigma, progress=progress, label=label, dropout=dropout,
                    filter_params=filter_params)


def simulate(ref, start, heading, dur, gains, *, slip="low", feedback="fused", seed=1, rate=100.0,
             camera_sigma=None, progress=True, label="robot-ekf", dropout=0.0, filter_params=None,
             supervisor=None, stop=None) -> dict:
    """One robot following the reference generator ``ref`` from ``start`` (heading: the reference's if None).
    ``supervisor(t, ref)`` runs before each reference posture (obstacle switching); ``stop(t, ref)`` may end
    the run."""
    if feedback not in FEEDBACK:
        raise ArgumentError("--feedback", f"expected one of {', '.join(FEEDBACK)}, got {feedback!r}")
    cfg = RobotConfig.with_slip(slip, seed=seed, dt=1.0 / rate)
    if camera_sigma is not None:
        cfg.camera_sigma, cfg.camera_sigma_theta = camera_sigma
    dt = cfg.dt
    kan_b = load_bundle("diffdrive", "kanayama")
    kan = kan_b.function("kanayama_wheels").impl
    kan_p = kan_b.param_vector({"kx": gains.kx, "ky": gains.ky, "ktheta": gains.ktheta, "r": cfg.r, "l": cfg.l})
    odo_b = load_bundle("diffdrive", "odometry")
    odo = odo_b.function("odometry_update").impl
    odo_p = odo_b.param_vector({"r": cfg.r, "l": cfg.l})
    _, _, th_r, _, _ = ref.posture(0.0)
    th0 = th_r if heading is None else heading
    x0 = np.array([start[0], start[1], th0, 0.0, 0.0, 0.0, 0.0])
    ekf = DelayedEKF("diffdrive", x0[:3], params={"r": cfg.r, "l": cfg.l, **(filter_params or {})})
    est = ekf.settings
    if abs(est["control_rate"] - rate) > 1e-9:
        raise ArgumentError("--rate", f"the estimator is derived for {est['control_rate']:g} Hz "
                                      f"(models/estimators/diffdrive.toml rates.control); got {rate:g}")
    cam_every, lat = int(est["camera_every"]), int(est["latency_steps"])
    rng = np.random.default_rng(cfg.seed)
    n = int(round(dur / dt)) + 2
    slip_noise = rng.normal(0.0, cfg.slip_noise, size=(n, 2))
    cam_noise = rng.normal(0.0, 1.0, size=(n, 3)) * [cfg.camera_sigma, cfg.camera_sigma, cfg.camera_sigma_theta]
    drop = rng.random(n) < dropout
    tick = 2 * math.pi / cfg.counts_per_rev
    logs = {k: np.full((n, w), np.nan) for k, w in (("est", 3), ("odo", 3), ("cam", 3), ("ref", 5), ("sigma", 3))}
    st = {"enc": (0.0, 0.0), "odo": x0[:3].copy(), "cam": x0[:3].copy(), "pending": []}

    def plant(tt, x, u):
        k = min(int(tt / dt + 1e-9), n - 1)
        wR, wL = x[3], x[4]
        om = cfg.r_true * (wR - wL) / cfg.l_true
        sR = cfg.slip0 + cfg.slip_turn * abs(om) + slip_noise[k, 0]
        sL = cfg.slip0 + cfg.slip_turn * abs(om) + slip_noise[k, 1]
        vR, vL = cfg.r_true * wR * (1.0 - sR), cfg.r_true * wL * (1.0 - sL)
        v, w = (vR + vL) / 2.0, (vR - vL) / cfg.l_true          # (2.3) on the ground speeds
        return np.array([v * math.cos(x[2]), v * math.sin(x[2]), w, (cfg.gain_R * u[0] - wR) / cfg.tau_motor,
                         (cfg.gain_L * u[1] - wL) / cfg.tau_motor, wR, wL])

    def measure(tt, x):
        k = int(round(tt / dt))
        if k % cam_every == 0 and not drop[k]:                  # exposure now, delivery `lat` steps later
            z = x[:3] + cam_noise[min(k, n - 1)]
            z[2] = float(wrap_angle(z[2]))
            st["pending"].append((k + lat, k, z))
        return np.array([math.floor(x[5] / tick) * tick, math.floor(x[6] / tick) * tick])

    def controller(tt, y, k):
        inc = (y[0] - st["enc"][0], y[1] - st["enc"][1])
        st["enc"] = (y[0], y[1])
        pose, _ = odo(tuple(st["odo"]), inc, odo_p)[:2]
        st["odo"] = np.array(pose)
        ekf.predict(inc, tt)
        while st["pending"] and st["pending"][0][0] <= k:
            _, exposed, z = st["pending"].pop(0)
            ekf.camera(z, exposed, tt)
            st["cam"] = z
        fb = {"fused": ekf.x, "encoder": st["odo"], "camera": st["cam"]}[feedback]
        if k > 0:
            ref.step(tt - dt, dt)
        if supervisor is not None:
            supervisor(tt, ref)
        _, _, th_r, v_r, w_r = ref.posture(tt)
        r5 = (ref.p[0], ref.p[1], th_r, v_r, w_r)
        wheels, status = kan(tuple(float(v) for v in fb), r5, kan_p)
        logs["est"][k], logs["odo"][k], logs["cam"][k], logs["ref"][k] = ekf.x, st["odo"], st["cam"], r5
        logs["sigma"][k] = ekf.sigma
        return np.array(wheels, dtype=float), {}

    res = run_zoh(plant, controller, x0, dur, dt, measure=measure,
                  actuator=lambda u: np.clip(u, -cfg.w_max, cfg.w_max),
                  state_names=("x", "y", "theta", "wR", "wL", "phiR", "phiL"), label=label,
                  progress=progress, method="RK23", rtol=1e-6, atol=1e-8,
                  stop=None if stop is None else (lambda tt, x, info: stop(tt, ref)))
    N = len(res.t)
    out = {k: v[:N].copy() for k, v in logs.items()}
    out["t"], out["true"], out["filter"] = res.t, res.x[:, :3], ekf.report()
    return out


def tracking_error(ref, pose):
    """Robot-frame distance (2.5) of ``pose`` to the reference position, (N,)."""
    dx, dy = ref[:, 0] - pose[:, 0], ref[:, 1] - pose[:, 1]
    return np.hypot(dx, dy)


def summarise(run) -> dict:
    t, true, ref = run["t"], run["true"], run["ref"]
    err_true = tracking_error(ref, true)
    est_gap = np.hypot(*(run["est"][:, :2] - true[:, :2]).T)
    head_gap = np.abs(wrap_angle(run["est"][:, 2] - true[:, 2]))
    return {
        "true": {"max_error": float(err_true.max()), "rms_error": float(np.sqrt(np.mean(err_true ** 2))),
                 "final_error": float(err_true[-1])},
        "belief": {
            "ekf": {"max_error": float(tracking_error(ref, run["est"]).max()),
                    "max_position_error_vs_true": float(est_gap.max()),
                    "rms_position_error_vs_true": float(np.sqrt(np.mean(est_gap ** 2))),
                    "max_heading_error_vs_true": float(head_gap.max()),
                    "final_sigma_xy": float(np.hypot(*run["sigma"][-1, :2]))},
            "encoder": {"max_error": float(tracking_error(ref, run["odo"]).max()),
                        "max_position_error_vs_true": float(np.hypot(*(run["odo"][:, :2] - true[:, :2]).T).max())},
            "camera": {"max_error": float(tracking_error(ref, run["cam"]).max())},
        },
        "filter": run["filter"],
    }


def run_coordination(spec, gains, *, slip="low", feedback="fused", seed=1, duration=None, progress=True,
                     filter_params=None, distance_band=0.01, hold=5.0) -> tuple[dict, list]:
    """Fig. 2.10 on the EKF: each robot on its phase slot of the ellipse (Section 2.3), as in
    ``robot-coordinate``; the deviation is the true pose's distance to its reference after the
    references have converged to the ellipse (within ``distance_band``, held for ``hold`` s)."""
    from ..sim.controllers.avoidance import assign_slots
    from ..sim.loop import reach_time
    from ..sim.scenarios.robot import coordination_cycle, ellipse_distance
    dur = float(duration or spec["scenario.duration"])
    cyc = coordination_cycle(spec)
    starts = [tuple(p) for p in spec["coordination.robots"]]
    slots = assign_slots(starts, cyc)
    kappa = spec.get("coordination.kappa", 0.5)
    ramp = Ramp(period=spec.get("ramp.period", 5.0), floor=spec.get("ramp.floor", 0.01))
    runs = []
    for i, (s0, slot) in enumerate(zip(starts, slots)):
        ref = ReferenceGenerator(s0, (cyc, slot), ramp, kappa=kappa)
        runs.append(simulate(ref, s0, spec.get("scenario.heading"), dur, gains, slip=slip, feedback=feedback,
                             seed=seed + i, progress=progress, label=f"robot-ekf coordinate {i + 1}",
                             filter_params=filter_params))
    t = runs[0]["t"]
    dist = np.max([ellipse_distance(cyc, r["ref"][:, :2], r["t"]) for r in runs], axis=0)
    t_conv = reach_time(t, dist, distance_band)
    converged = bool(math.isfinite(t_conv) and t[-1] - t_conv >= hold)
    sl = slice(int(np.searchsorted(t, t_conv - 1e-9)) if converged else len(t), None)
    phases = np.array([[cyc.phase(x, y, tt) for (x, y), tt in zip(r["ref"][:, :2], r["t"])] for r in runs])
    spacing = np.max(np.abs([wrap_angle(phases[i] - phases[0] - (slots[i] - slots[0])) for i in range(len(runs))]),
                     axis=0)
    robots = []
    for r in runs:
        s = summarise(r)
        dev = {k: tracking_error(r["ref"], r[k]) for k in ("true", "est", "odo", "cam")}
        robots.append({"max_deviation_true": float(dev["true"][sl].max()) if converged else None,
                       "max_deviation_believed_ekf": float(dev["est"][sl].max()) if converged else None,
                       "max_deviation_believed_encoder": float(dev["odo"][sl].max()) if converged else None,
                       "max_deviation_believed_camera": float(dev["cam"][sl].max()) if converged else None,
                       "filter": s["filter"]})
    pick = (lambda k: max(rb[k] for rb in robots)) if converged else (lambda k: None)
    out = {"true": {"max_deviation_after_convergence": pick("max_deviation_true")},
           "belief": {w: {"max_deviation_after_convergence": pick(f"max_deviation_believed_{w}")}
                      for w in ("ekf", "encoder", "camera")},
           "converged": converged, "convergence_time": float(t_conv) if converged else None,
           "max_phase_spacing_error_after_convergence": float(spacing[sl].max()) if converged else None,
           "phase_spacing_error_last_10s": float(spacing[t >= t[-1] - 10.0].max()),
           "slots_rad": list(slots), "robots": robots,
           "min_inter_robot_distance_true": float(min(
               np.min(np.hypot(*(runs[i]["true"][:, :2] - runs[j]["true"][:, :2]).T))
               for i in range(len(runs)) for j in range(i + 1, len(runs)))) if len(runs) > 1 else None}
    return out, runs


def run_avoidance(spec, gains, *, slip="low", feedback="fused", seed=1, duration=None, progress=True,
                  filter_params=None) -> tuple[dict, dict]:
    """Fig. 2.12 on the EKF: target tracking around the declared obstacles by limit cycles, as in
    ``robot-avoid`` (its supervisor); the clearance is that of the TRUE pose to each obstacle's boundary."""
    from ..sim.controllers.avoidance import AvoidanceSupervisor, Obstacle
    from ..sim.controllers.reference import Target
    dur = float(duration or spec["scenario.duration"])
    start = tuple(spec["scenario.start"])
    k = spec["gains.k"]
    target = Target(tuple(spec["target.position"]), tuple(spec.get("target.velocity", (0, 0))), k, k)
    cs = [tuple(c) for c in spec["obstacles.centres"]]
    radii = list(spec.get("obstacles.radii", [0.15] * len(cs)))
    vels = [tuple(v) for v in spec.get("obstacles.velocities", [[0.0, 0.0]] * len(cs))]
    obstacles = [Obstacle(c, r, v) for c, r, v in zip(cs, radii, vels)]
    sup = AvoidanceSupervisor(target, obstacles, margin=spec.get("avoidance.margin", 0.05),
                              speed=spec.get("avoidance.speed", 0.1), k=k,
                              restart_ramp=spec.get("avoidance.restart_ramp", True))
    sup.check_start(start)
    tol = spec.get("target.tolerance", 0.01)
    ref = ReferenceGenerator(start, target, Ramp(period=spec.get("ramp.period", 5.0),
                                                 floor=spec.get("ramp.floor", 0.01)))
    reached = {}

    def stop(t, r):
        if math.dist(r.p, target.at(t)) < tol and "t" not in reached:
            reached["t"] = t
        return "target reached" if "t" in reached and t >= reached["t"] + 2.0 else None

    run = simulate(ref, start, spec.get("scenario.heading"), dur, gains, slip=slip, feedback=feedback, seed=seed,
                   progress=progress, label="robot-ekf avoid", filter_params=filter_params, supervisor=sup,
                   stop=stop)
    t = run["t"]

    def clearance(path):
        out = []
        for o in obstacles:
            c = np.array(o.centre)[None, :] + np.array(o.velocity)[None, :] * t[:, None]
            out.append(float(np.min(np.hypot(path[:, 0] - c[:, 0], path[:, 1] - c[:, 1]) - o.radius)))
        return out

    d_true = np.hypot(run["true"][:, 0] - target.position[0], run["true"][:, 1] - target.position[1])
    idx = np.nonzero(d_true < 2 * tol)[0]
    out = {"true": {"min_clearance": clearance(run["true"]),
                    "time_to_target_2tol": float(t[idx[0]]) if idx.size else None,
                    "final_distance_to_target": float(d_true[-1])},
           "belief": {"ekf": {"min_clearance": clearance(run["est"])},
                      "encoder": {"min_clearance": clearance(run["odo"])}},
           "time_to_target_reference": reached.get("t"), "tolerance": tol,
           "switches": sup.switches, "filter": run["filter"],
           "obstacles": [{"centre": list(o.centre), "radius": o.radius} for o in obstacles]}
    return out, run
