"""Simulated differential-drive robot with wheel slip, 100 Hz encoders and a 20 Hz camera.

What runs here is what is deployed: the reference ODEs, the Kanayama law,
the wheel inversion and the odometry are the generated numpy functions,
loaded through :mod:`nhgen.runtime` (:func:`nhgen.sim.controllers.laws.law`).
The nominal wheel radius and track the controller uses are the manifest's.

The plant (own modelling choices, documented in ``docs/robot.md``):

* state ``[x, y, theta, wR, wL, phiR, phiL]``: true pose, actual wheel
  rates, wheel angles;
* wheel-speed regulators: first-order lag ``tau_motor`` towards the
  commanded rate, steady-state gain mismatch per wheel, rate limit;
* ground motion: wheel ``i`` moves the chassis at ``r_true w_i (1 - s_i)``
  with slip ``s_i = s0 + s_turn |omega| + noise`` (noise held per sample);
* encoders: wheel angles quantised to ``counts_per_rev`` at 100 Hz; odometry
  (2.4) on the increments;
* camera: true pose plus Gaussian noise at 20 Hz, held between frames.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ...errors import ArgumentError
from ..bundles import bundle
from ..controllers.laws import law
from ..controllers.reference import ReferenceGenerator
from ..loop import SimResult, run_zoh, wrap_angle

__all__ = ["RobotConfig", "RobotRun", "simulate_robot", "nominal_geometry"]


def nominal_geometry() -> tuple[float, float]:
    """Nominal wheel radius r and track l (m) of the diffdrive model, from the odometry manifest."""
    p = bundle("diffdrive", "odometry").params()
    return p["r"], p["l"]


@dataclass
class RobotConfig:
    """Plant, actuator and sensor model (own choices; see docs/robot.md)."""
    r: float | None = None           # nominal wheel radius (the controller's value), m; None: the manifest's
    l: float | None = None           # nominal track, m; None: the manifest's
    r_true: float | None = None      # actual wheel radius, m; None: the nominal one
    l_true: float | None = None      # actual track, m; None: the nominal one
    tau_motor: float = 0.08          # wheel-speed regulator time constant, s
    gain_R: float = 0.995            # steady-state regulator gain, right wheel
    gain_L: float = 1.01
    w_max: float = 15.0              # wheel rate limit, rad/s
    slip0: float = 0.005             # longitudinal slip at rest
    slip_turn: float = 0.01          # extra slip per rad/s of yaw rate
    slip_noise: float = 0.003        # std of the per-sample slip noise
    counts_per_rev: int = 360        # encoder resolution (NXT: 1 degree)
    dt: float = 0.01                 # encoder and control period (100 Hz)
    camera_period: float = 0.05      # 20 Hz
    camera_sigma: float = 0.003      # m, LED detection noise
    camera_sigma_theta: float = 0.02  # rad
    seed: int = 1

    def __post_init__(self):
        if self.r is None or self.l is None:
            r, l = nominal_geometry()
            self.r = r if self.r is None else self.r
            self.l = l if self.l is None else self.l
        self.r_true = self.r if self.r_true is None else self.r_true
        self.l_true = self.l if self.l_true is None else self.l_true
        for name in ("r", "l", "r_true", "l_true", "tau_motor", "w_max", "dt", "camera_period"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ArgumentError(name, f"must be positive, got {v}")
        ratio = self.camera_period / self.dt
        if abs(ratio - round(ratio)) > 1e-9:
            raise ArgumentError("camera_period", "must be a whole number of control periods")

    @classmethod
    def high_slip(cls, **kw):
        """Plastic wheels on a slick surface (Figs. 2.8, 2.9)."""
        return cls(**{"slip0": 0.03, "slip_turn": 0.08, "slip_noise": 0.02, **kw})

    #: ``--slip`` presets: none (ideal ground), low (rubber, the default), high (plastic, Figs. 2.8, 2.9)
    SLIP = {"none": {"slip0": 0.0, "slip_turn": 0.0, "slip_noise": 0.0},
            "low": {"slip0": 0.005, "slip_turn": 0.01, "slip_noise": 0.003},
            "high": {"slip0": 0.03, "slip_turn": 0.08, "slip_noise": 0.02}}

    @classmethod
    def with_slip(cls, slip="low", **kw):
        if slip not in cls.SLIP:
            raise ArgumentError("--slip", f"expected one of {', '.join(cls.SLIP)}, got {slip!r}")
        return cls(**{**cls.SLIP[slip], **kw})


@dataclass
class RobotRun:
    """One robot's run: time, true pose, encoder pose, camera pose, reference and errors."""
    t: np.ndarray
    true: np.ndarray            # (N, 3)
    encoder: np.ndarray         # (N, 3) odometry (2.4)
    camera: np.ndarray          # (N, 3) held camera frames
    reference: np.ndarray       # (N, 5) x_r, y_r, theta_r, v_r, omega_r
    wheels_cmd: np.ndarray      # (N, 2)
    info: dict = field(default_factory=dict)

    def error(self, which="encoder"):
        """Robot-frame error (2.5) ``(ex, ey)`` of ``which`` pose against the reference, (N, 2)."""
        p = getattr(self, which)
        dx = self.reference[:, 0] - p[:, 0]
        dy = self.reference[:, 1] - p[:, 1]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)

    def distance(self, which="encoder"):
        return np.hypot(*self.error(which).T)


def simulate_robot(reference: ReferenceGenerator, duration: float, config: RobotConfig | None = None, *,
                   closed_loop: bool = True, feedback: str = "encoder", heading: float | None = None,
                   supervisor: Callable[[float, ReferenceGenerator], None] | None = None,
                   stop: Callable[[float, ReferenceGenerator], str | None] | None = None,
                   gains=None, label="robot", progress=True, camera_blend: float = 0.3) -> RobotRun:
    """Simulate one robot tracking ``reference``.

    ``closed_loop``: Kanayama law (2.6) + inversion (2.7) on the fed-back pose;
    otherwise the reference velocity is inverted directly (open loop).
    ``feedback``: ``"encoder"`` (odometry (2.4), as in the thesis) or
    ``"camera"`` (odometry corrected at each camera frame by blending
    ``camera_blend`` of the camera pose in).  ``supervisor(t, ref)`` runs at
    each sample before the reference posture is taken (obstacle switching);
    ``stop(t, ref)`` may end the run.  The robot starts at the reference's
    initial position with heading ``heading`` (default: the reference heading).
    """
    from ...model.settings import load_kanayama
    cfg = config or RobotConfig()
    if feedback not in ("encoder", "camera"):
        raise ArgumentError("--feedback", f"expected encoder or camera, got {feedback!r}")
    g = gains or load_kanayama()
    dt = cfg.dt
    rng = np.random.default_rng(cfg.seed)
    n = int(round(duration / dt)) + 2
    slip_noise = rng.normal(0.0, cfg.slip_noise, size=(n, 2))
    cam_noise = rng.normal(0.0, 1.0, size=(n, 3)) * [cfg.camera_sigma, cfg.camera_sigma, cfg.camera_sigma_theta]
    kan = law("diffdrive", "kanayama", "kanayama_wheels")
    odo = law("diffdrive", "odometry", "odometry_update")
    inv = law("diffdrive", "kinematics", "wheel_rates")        # (2.7)
    d1, d2, th_r, v_r, w_r = reference.posture(0.0)
    th0 = th_r if heading is None else heading
    x0 = np.array([reference.p[0], reference.p[1], th0, 0.0, 0.0, 0.0, 0.0])
    cam_every = int(round(cfg.camera_period / dt))
    tick = 2 * math.pi / cfg.counts_per_rev
    st = {"odo": np.array(x0[:3]), "enc": (0.0, 0.0), "cam": np.array(x0[:3]), "est": np.array(x0[:3]),
          "t_ref": 0.0}
    # logs preallocated for the whole run (bounded memory, nhgen.sim.loop.check_steps)
    ref_log, enc_log, cam_log = np.empty((n, 5)), np.empty((n, 3)), np.empty((n, 3))
    params = {"r": cfg.r, "l": cfg.l, "kx": g.kx, "ky": g.ky, "ktheta": g.ktheta}

    def plant(tt, x, u):
        k = min(int(tt / dt + 1e-9), n - 1)
        wR, wL = x[3], x[4]
        omega_est = cfg.r_true * (wR - wL) / cfg.l_true
        sR = cfg.slip0 + cfg.slip_turn * abs(omega_est) + slip_noise[k, 0]
        sL = cfg.slip0 + cfg.slip_turn * abs(omega_est) + slip_noise[k, 1]
        vR = cfg.r_true * wR * (1.0 - sR)
        vL = cfg.r_true * wL * (1.0 - sL)
        v = (vR + vL) / 2.0                      # (2.3) on the ground speeds
        w = (vR - vL) / cfg.l_true
        th = x[2]
        return np.array([v * math.cos(th), v * math.sin(th), w,
                         (cfg.gain_R * u[0] - wR) / cfg.tau_motor,
                         (cfg.gain_L * u[1] - wL) / cfg.tau_motor, wR, wL])

    def measure(tt, x):
        k = int(round(tt / dt))
        encR = math.floor(x[5] / tick) * tick     # quantised encoders
        encL = math.floor(x[6] / tick) * tick
        if k % cam_every == 0:
            c = x[:3] + cam_noise[min(k, n - 1)]
            st["cam"] = c
            st["cam_new"] = True
        else:
            st["cam_new"] = False
        return np.array([encR, encL])

    def controller(tt, y, k):
        # odometry (2.4) from the encoder increments
        dR, dL = y[0] - st["enc"][0], y[1] - st["enc"][1]
        st["enc"] = (y[0], y[1])
        pose, _ = odo.checked({"x": st["odo"][0], "y": st["odo"][1], "theta": st["odo"][2], "dphiR": dR,
                               "dphiL": dL, **params}, tt, st["odo"])
        st["odo"] = np.array(pose)
        if feedback == "camera":
            est_pose, _ = odo.checked({"x": st["est"][0], "y": st["est"][1], "theta": st["est"][2],
                                       "dphiR": dR, "dphiL": dL, **params}, tt, st["est"])
            est = np.array(est_pose)
            if st["cam_new"]:
                c = st["cam"]
                dth = float(wrap_angle(c[2] - est[2]))
                est = est + camera_blend * np.array([c[0] - est[0], c[1] - est[1], dth])
            st["est"] = est
            fb = est
        else:
            fb = st["odo"]
        # reference: advance to this sample (it was integrated on the previous period)
        if k > 0:
            reference.step(tt - dt, dt)
        if supervisor is not None:
            supervisor(tt, reference)
        _, _, th_r, v_r, w_r = reference.posture(tt)
        ref = (reference.p[0], reference.p[1], th_r, v_r, w_r)
        vals = {"x": fb[0], "y": fb[1], "theta": fb[2], "x_r": ref[0], "y_r": ref[1], "theta_r": th_r,
                "v_r": v_r, "omega_r": w_r, **params}
        if closed_loop:
            wheels, status = kan.checked(vals, tt, fb)
        else:
            wheels = inv.checked({"v": v_r, "omega": w_r, **params}, tt, fb)[0]
        ref_log[k], enc_log[k], cam_log[k] = ref, st["odo"], st["cam"]
        return np.array(wheels, dtype=float), {}

    def actuator(u):
        return np.clip(u, -cfg.w_max, cfg.w_max)

    def stop_fn(tt, x, info):
        return stop(tt, reference) if stop is not None else None

    res: SimResult = run_zoh(plant, controller, x0, duration, dt, measure=measure, actuator=actuator,
                             stop=stop_fn, state_names=("x", "y", "theta", "wR", "wL", "phiR", "phiL"),
                             label=label, progress=progress, method="RK23", rtol=1e-6, atol=1e-8)
    N = len(res.t)
    return RobotRun(res.t, res.x[:, :3], enc_log[:N].copy(), cam_log[:N].copy(), ref_log[:N].copy(), res.u_cmd,
                    {"stopped": res.stopped})

