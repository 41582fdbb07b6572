"""USV setpoint and tracking laws on the EKF estimate of the pose-only camera (no SymPy).

The plant is :class:`nhgen.sim.plants.usv.UsvPlant` (power-law drag (3.8) by default); the
camera sees the true pose plus Gaussian noise at the estimator's camera rate, delivered after
its declared latency; the filter ``usv/ekf`` (forward Euler of (3.1)-(3.8) with the applied
``f, T``) estimates ``vx, vy, omega`` that the laws need.  The laws and their supervisors are
those of ``nhgen simulate usv-setpoint`` / ``usv-track`` (:mod:`nhgen.sim.controllers.usv`).
"""
from __future__ import annotations

import math

import numpy as np

from ..sim.controllers.gains import ControllerSettings
from ..sim.controllers.usv import SetpointController, TrackingController, setpoint_bundle, target_path
from ..sim.loop import run_zoh, wrap_angle
from ..sim.plants.usv import STATE_NAMES, UsvPlant
from ..sim.scenarios.usv import setpoint_report, setpoint_setup, track_report
from .filter import DelayedEKF


class _Camera:
    """True pose + noise at the camera rate, delivered ``latency`` steps after exposure."""

    def __init__(self, every, latency, sigma, seed, n):
        rng = np.random.default_rng(seed)
        self.noise = rng.normal(size=(n, 3)) * [sigma[0], sigma[0], sigma[1]]
        self.every, self.latency, self.pending, self.n = every, latency, [], n

    def measure(self, t, x, dt):
        k = int(round(t / dt))
        if k % self.every == 0:
            z = x[:3] + self.noise[min(k, self.n - 1)]
            z[2] = float(wrap_angle(z[2]))
            self.pending.append((k + self.latency, k, z))
        return np.asarray(x, dtype=float)         # recorded only; the law sees the EKF


class _EkfLoop:
    """Controller wrapper: predict with the applied input, fuse delivered frames, run the law on the estimate."""

    def __init__(self, law, ekf, camera, actuator, dt, n):
        self.law, self.ekf, self.camera, self.actuator, self.dt = law, ekf, camera, actuator, dt
        self.u_applied = np.zeros(2)
        self.est = np.full((n, 6), np.nan)
        self.sigma = np.full((n, 6), np.nan)

    def __call__(self, t, y, k):
        if k > 0:
            self.ekf.predict(self.u_applied, t)
        while self.camera.pending and self.camera.pending[0][0] <= k:
            _, exposed, z = self.camera.pending.pop(0)
            self.ekf.camera(z, exposed, t)
        x = self.ekf.x.copy()
        u, info = self.law(t, x, k)
        self.u_applied = np.asarray(self.actuator(np.asarray(u, dtype=float)), dtype=float)
        if k < len(self.est):
            self.est[k], self.sigma[k] = x, self.ekf.sigma
        return u, info


def _setup_filter(start, dt, noise_seed, n, pose_noise):
    ekf = DelayedEKF("usv", [*start, 0.0, 0.0, 0.0])
    s = ekf.settings
    if abs(s["control_rate"] * dt - 1.0) > 1e-9:
        from ..errors import ArgumentError
        raise ArgumentError("--rate", f"the estimator is derived for {s['control_rate']:g} Hz "
                                      "(models/estimators/usv.toml rates.control)")
    cam = _Camera(int(s["camera_every"]), int(s["latency_steps"]), pose_noise, noise_seed, n)
    return ekf, cam


def _sign_changes(v) -> int:
    d = np.diff(np.asarray(v, dtype=float))
    d = d[np.abs(d) > 1e-9]
    return int(np.sum(np.signbit(d[1:]) != np.signbit(d[:-1])))


def _estimate_report(res, loop) -> dict:
    N = len(res.t)
    est, true = loop.est[:N], res.x
    err = est - true
    err[:, 2] = wrap_angle(err[:, 2])
    late = res.t >= res.t[-1] / 2
    names = ("x", "y", "psi", "vx", "vy", "omega")
    return {"rms_estimate_error_last_half": {n: float(np.sqrt(np.mean(err[late, i] ** 2))) for i, n in enumerate(names)},
            "filter": loop.ekf.report(),
            "force_increment_sign_changes": _sign_changes(res.u_cmd[:, 0]),
            "force_increment_sign_changes_last_half": _sign_changes(res.u_cmd[late, 0]),
            "moment_increment_sign_changes_last_half": _sign_changes(res.u_cmd[late, 1])}


def run_setpoint_ekf(case="1", duration=40.0, drag="power", saturate=False, noise_seed=0,
                     pose_noise=(0.002, 0.01), progress=True):
    setup = setpoint_setup(case, None, None, duration, None)
    dt = 0.01
    hybrid = ControllerSettings(setpoint_bundle(), None).hybrid
    gains = {"Ts": dt}
    if saturate:
        gains = {**hybrid.get("saturated_gains", {}), **gains}
    plant = UsvPlant(None, drag=drag, saturate=saturate, f_max=setup.f_max)
    lim_f, lim_T = (plant.f_max, plant.T_max) if saturate else (None, None)
    ctl = SetpointController(setup.start, setup.setpoint, lim_f, lim_T, gains, approach=saturate,
                             dwell=hybrid.get("dwell", 0.0))
    n = int(round(setup.duration / dt)) + 2
    ekf, cam = _setup_filter(setup.start, dt, noise_seed, n, pose_noise)
    loop = _EkfLoop(ctl, ekf, cam, plant.actuator, dt, n)
    x0 = np.array([*setup.start, 0.0, 0.0, 0.0])
    res = run_zoh(plant.rhs, loop, x0, setup.duration, dt, measure=lambda t, x: cam.measure(t, x, dt),
                  actuator=plant.actuator, state_names=STATE_NAMES, label=f"usv-ekf setpoint case {case}",
                  progress=progress)
    rep = setpoint_report(setup, ctl, plant, res)
    rep.update(_estimate_report(res, loop))
    rep["pose_noise"] = list(pose_noise)
    return rep, res, loop


def run_track_ekf(target="line", speed=0.2, radius=0.5, duration=None, drag="power", noise_seed=0,
                  pose_noise=(0.002, 0.01), progress=True):
    jet = target_path(target, speed, radius)
    start = (0.4, 0.5, math.radians(30.0)) if target == "line" else (1.0, 0.4, 0.0)
    duration = duration or (40.0 if target == "line" else 60.0)
    dt = 0.01
    plant = UsvPlant(None, drag=drag)
    ctl = TrackingController(jet, dt, 1000.0, 1000.0, None, False, True)
    n = int(round(duration / dt)) + 2
    ekf, cam = _setup_filter(start, dt, noise_seed, n, pose_noise)
    loop = _EkfLoop(ctl, ekf, cam, plant.actuator, dt, n)
    x0 = np.array([*start, 0.0, 0.0, 0.0])
    label = f"usv-ekf track {target}"
    res = run_zoh(plant.rhs, loop, x0, duration, dt, measure=lambda t, x: cam.measure(t, x, dt),
                  actuator=plant.actuator, state_names=STATE_NAMES, label=label, progress=progress)
    rep = track_report(label, target, plant, ctl, res)
    rep.update(_estimate_report(res, loop))
    rep["pose_noise"] = list(pose_noise)
    return rep, res, loop
