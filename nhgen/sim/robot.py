"""Simulated differential-drive robot with wheel slip, 100 Hz encoders and a 20 Hz camera.

What runs here is what is deployed: the reference ODEs, the Kanayama law,
the wheel inversion and the odometry are the *generated* numpy functions
(``generated/<model>/numpy/<bundle>.py``, loaded with
:func:`nhgen.codegen.load_numpy`).  If a bundle has not been generated yet
the same :class:`~nhgen.spec.ir.FunctionSpec` is lambdified instead
(same calling convention), and :data:`LAW_SOURCE` records which was used.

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
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import numpy as np
import sympy as sp

from ..errors import ArgumentError, SimulationError
from .common import SimResult, format_state, run_zoh, wrap_angle

#: status bit of the generated code: an input or output was NaN or infinite (nhgen.spec.ir)
STATUS_NONFINITE = 2

#: (model, bundle) -> "generated" or "lambdify"
LAW_SOURCE: dict[tuple[str, str], str] = {}


# --------------------------------------------------------------------------- generated laws
class LawFunction:
    """A generated function called with a name -> value mapping.

    ``f(values)`` packs each argument in its symbol order and returns
    ``(outputs..., status)`` as the generated scalar numpy code does.
    """

    def __init__(self, spec, fn):
        self.spec = spec
        self.fn = fn
        self.layout = [tuple(s.name for s in a.symbols) for a in spec.inputs]

    def __call__(self, values: Mapping[str, float]):
        try:
            args = [[values[n] for n in names] for names in self.layout]
        except KeyError as exc:
            raise KeyError(f"{self.spec.name}: no value for {exc.args[0]!r}") from None
        return self.fn(*args)

    def checked(self, values: Mapping[str, float], t: float, state=None):
        """Call, and stop the run on status 2 (NONFINITE): the generated code then returns its safe
        value (zeros), which must never be applied silently."""
        res = self(values)
        if int(res[-1]) & STATUS_NONFINITE:
            where = f"; state {format_state(state)}" if state is not None else ""
            bad = {k: v for k, v in values.items() if isinstance(v, float) and not math.isfinite(v)}
            raise SimulationError(f"t = {t:.3f} s: generated law {self.spec.name} returned status 2 "
                                  f"(NONFINITE){where}" + (f"; non-finite inputs {sorted(bad)}" if bad else ""))
        return res


def _lambdified(spec):
    from ..spec.functions import guard  # noqa: F401  (printed by its _numpycode)
    syms = [list(a.symbols) for a in spec.inputs]
    outs = [sp.Matrix(o.exprs) for o in spec.outputs]
    f = sp.lambdify(syms, outs, modules="numpy")

    def call(*args):
        res = f(*args)
        outs = [tuple(float(v) for v in np.asarray(r, dtype=float).ravel()) for r in res]
        ok = all(math.isfinite(v) for o in outs for v in o)
        return (*outs, 0 if ok else STATUS_NONFINITE)
    return call


@lru_cache(maxsize=None)
def law_functions(model: str, bundle: str) -> dict[str, LawFunction]:
    """Every function of bundle ``model/bundle`` as a :class:`LawFunction`."""
    from ..laws import registry
    spec = registry()[model][bundle]()
    mod = None
    try:
        from ..codegen import load_numpy
        mod = load_numpy(model, bundle)
    except Exception:           # not generated yet: same spec, lambdified
        mod = None
    out = {}
    for fs in spec.functions:
        fn = getattr(mod, fs.name, None) if mod is not None else None
        out[fs.name] = LawFunction(fs, fn if fn is not None else _lambdified(fs))
        LAW_SOURCE[(model, bundle)] = "generated" if fn is not None else "lambdify"
    return out


def law(model: str, bundle: str, name: str) -> LawFunction:
    return law_functions(model, bundle)[name]


# --------------------------------------------------------------------------- signals
def ramp_values(t: float, t0: float, period: float, final: float, floor: float) -> tuple[float, float, float]:
    """Generated ``gain_ramp`` (2.14), (2.15): ``(k, k', k'')``."""
    res = law("reference", "ramp", "gain_ramp").checked({"t": t, "t0": t0, "period": period, "final": final,
                                                   "floor": floor}, t)
    return tuple(res[0])


@dataclass
class Ramp:
    """Ramp settings shared by the gains and the orbit rate ((2.15): same ``t1``)."""
    period: float = 5.0
    floor: float = 0.01
    t0: float = 0.0

    def jet(self, t, final, name):
        k, k1, k2 = ramp_values(t, self.t0, self.period, final, self.floor)
        return {name: k, f"{name}_d1": k1, f"{name}_d2": k2}


@dataclass
class Cycle:
    """An elliptical limit cycle (2.18): semi-axes, orientation, direction, orbit rate, gains.

    The centre moves at ``centre_velocity`` and the ellipse rotates at ``phi_rate``.
    """
    a: float
    b: float
    phi: float = 0.0
    direction: float = 1.0
    centre: tuple[float, float] = (0.0, 0.0)
    centre_velocity: tuple[float, float] = (0.0, 0.0)
    phi_rate: float = 0.0
    Omega: float = 0.5
    k1: float = 0.8
    k2: float = 0.8

    def __post_init__(self):
        for name in ("a", "b", "Omega", "k1", "k2"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ArgumentError(name, f"must be positive, got {v}")
        if self.direction not in (1, -1, 1.0, -1.0):
            raise ArgumentError("direction", f"must be +1 or -1, got {self.direction}")

    def centre_at(self, t):
        return (self.centre[0] + self.centre_velocity[0] * t, self.centre[1] + self.centre_velocity[1] * t)

    def signals(self, t: float, ramp: Ramp) -> dict[str, float]:
        xo, yo = self.centre_at(t)
        v = {"xo": xo, "yo": yo, "xo_d1": self.centre_velocity[0], "yo_d1": self.centre_velocity[1],
             "phi": self.phi + self.phi_rate * t, "phi_d1": self.phi_rate,
             "a": self.a, "b": self.b, "d": float(self.direction)}
        for k in (2, 3):
            v[f"xo_d{k}"] = v[f"yo_d{k}"] = v[f"phi_d{k}"] = 0.0
        v.update(ramp.jet(t, self.k1, "k1"))
        v.update(ramp.jet(t, self.k2, "k2"))
        v.update(ramp.jet(t, self.Omega, "Omega"))
        return v

    def level(self, x, y, t):
        """``l`` of (2.18) at ``(x, y)``: positive outside, zero on the orbit."""
        xo, yo = self.centre_at(t)
        phi = self.phi + self.phi_rate * t
        c, s = math.cos(phi), math.sin(phi)
        xi1 = c * (x - xo) + s * (y - yo)
        xi2 = -s * (x - xo) + c * (y - yo)
        return (xi1 / self.a) ** 2 + (xi2 / self.b) ** 2 - 1.0

    def phase(self, x, y, t):
        xo, yo = self.centre_at(t)
        phi = self.phi + self.phi_rate * t
        c, s = math.cos(phi), math.sin(phi)
        xi1 = c * (x - xo) + s * (y - yo)
        xi2 = -s * (x - xo) + c * (y - yo)
        return math.atan2(xi2 / self.b, xi1 / self.a)


@dataclass
class Target:
    position: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    k1: float = 0.5
    k2: float = 0.5

    def __post_init__(self):
        for name in ("k1", "k2"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ArgumentError(name, f"must be positive, got {v}")

    def at(self, t):
        return (self.position[0] + self.velocity[0] * t, self.position[1] + self.velocity[1] * t)

    def signals(self, t, ramp: Ramp):
        xt, yt = self.at(t)
        v = {"xt": xt, "yt": yt, "xt_d1": self.velocity[0], "yt_d1": self.velocity[1]}
        for k in (2, 3):
            v[f"xt_d{k}"] = v[f"yt_d{k}"] = 0.0
        v.update(ramp.jet(t, self.k1, "k1"))
        v.update(ramp.jet(t, self.k2, "k2"))
        return v


# --------------------------------------------------------------------------- reference generators
class ReferenceGenerator:
    """Integrates a reference ODE (2.8) with RK4 at the control period; posture from (2.10), (2.11).

    ``mode`` is a :class:`Target` (target tracking), a :class:`Cycle` (limit
    cycle) or a ``(Cycle, slot)`` pair (coordinated cycle with phase-slot
    clock ``theta_s(t) = slot + d * integral(Omega)``); it may be switched at
    any sample (:meth:`switch`), which restarts the ramp when asked.
    """

    def __init__(self, start, mode, ramp: Ramp, kappa: float = 0.5):
        self.p = np.array(start, dtype=float)
        self.ramp = ramp
        self.kappa = kappa
        self.mode = mode
        self.slot_clock = 0.0       # integral of d*Omega since the slot was set
        self._theta_hold = None

    def switch(self, mode, t: float, restart_ramp: bool = True):
        self.mode = mode
        if restart_ramp:
            self.ramp = replace(self.ramp, t0=t)

    def _values(self, t, p, clock=None):
        m = self.mode
        if isinstance(m, Target):
            v = m.signals(t, self.ramp)
            bundle, prefix = "target_tracking", "target_tracking"
        elif isinstance(m, tuple):
            cyc, slot = m
            v = cyc.signals(t, self.ramp)
            v["theta_s"] = slot + (self.slot_clock if clock is None else clock)
            v["kappa"] = self.kappa
            bundle, prefix = "coordination", "coordinated_cycle"
        else:
            v = m.signals(t, self.ramp)
            bundle, prefix = "limit_cycle", "limit_cycle"
        v["x_r"], v["y_r"] = float(p[0]), float(p[1])
        return v, bundle, prefix

    def rate(self, t, p, clock=None):
        v, bundle, prefix = self._values(t, p, clock)
        return np.array(law("reference", bundle, f"{prefix}_rhs").checked(v, t, p)[0])

    def _clock_rate(self, t):
        m = self.mode
        if isinstance(m, tuple):
            cyc = m[0]
            return cyc.direction * self.ramp.jet(t, cyc.Omega, "Omega")["Omega"]
        return 0.0

    def posture(self, t):
        """``(d1, d2, theta_r, v_r, omega_r)`` at the current reference state."""
        v, bundle, prefix = self._values(t, self.p)
        d1, d2, post, status = law("reference", bundle, f"{prefix}_posture").checked(v, t, self.p)
        theta_r, v_r, omega_r = post
        if v_r < 1e-4:                 # stopped reference: hold the last heading
            theta_r = self._theta_hold if self._theta_hold is not None else theta_r
        self._theta_hold = theta_r
        return d1, d2, theta_r, v_r, omega_r

    def step(self, t, dt):
        """One RK4 step of the reference ODE (and of the slot clock)."""
        p, c = self.p, self.slot_clock
        f = self.rate
        cr = self._clock_rate
        k1 = f(t, p, c)
        c1 = cr(t)
        k2 = f(t + dt / 2, p + dt / 2 * k1, c + dt / 2 * c1)
        c2 = cr(t + dt / 2)
        k3 = f(t + dt / 2, p + dt / 2 * k2, c + dt / 2 * c2)
        k4 = f(t + dt, p + dt * k3, c + dt * c2)
        c4 = cr(t + dt)
        self.p = p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.slot_clock = c + dt / 6 * (c1 + 4 * c2 + c4)
        if not np.all(np.isfinite(self.p)):
            raise SimulationError(f"reference ODE diverged at t = {t:.3f} s")


# --------------------------------------------------------------------------- robot and sensors
@dataclass
class RobotConfig:
    """Plant, actuator and sensor model (own choices; see docs/robot.md)."""
    r: float = 0.028                 # nominal wheel radius (the controller's value), m
    l: float = 0.12                  # nominal track, m
    r_true: float = 0.028            # actual wheel radius, m
    l_true: float = 0.12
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
    from ..symbolic.robot_laws import load_kanayama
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
    inv = law("diffdrive", "kinematics", "wheel_rates") if "kinematics" in _bundles("diffdrive") else None
    d1, d2, th_r, v_r, w_r = reference.posture(0.0)
    th0 = th_r if heading is None else heading
    x0 = np.array([reference.p[0], reference.p[1], th0, 0.0, 0.0, 0.0, 0.0])
    cam_every = int(round(cfg.camera_period / dt))
    tick = 2 * math.pi / cfg.counts_per_rev
    st = {"odo": np.array(x0[:3]), "enc": (0.0, 0.0), "cam": np.array(x0[:3]), "est": np.array(x0[:3]),
          "ref": [], "enc_log": [], "cam_log": [], "t_ref": 0.0}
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
            wheels = ((v_r + cfg.l * w_r / 2) / cfg.r, (v_r - cfg.l * w_r / 2) / cfg.r) if inv is None else \
                inv.checked({"v": v_r, "omega": w_r, **params}, tt, fb)[0]
        st["ref"].append(ref)
        st["enc_log"].append(st["odo"].copy())
        st["cam_log"].append(st["cam"].copy())
        return np.array(wheels, dtype=float), {}

    def actuator(u):
        return np.clip(u, -cfg.w_max, cfg.w_max)

    def stop_fn(tt, x, info):
        return stop(tt, reference) if stop is not None else None

    res: SimResult = run_zoh(plant, controller, x0, duration, dt, measure=measure, actuator=actuator,
                             stop=stop_fn, state_names=("x", "y", "theta", "wR", "wL", "phiR", "phiL"),
                             label=label, progress=progress, method="RK23", rtol=1e-6, atol=1e-8)
    N = len(res.t)
    return RobotRun(res.t, res.x[:, :3], np.array(st["enc_log"])[:N], np.array(st["cam_log"])[:N],
                    np.array(st["ref"])[:N], res.u_cmd, {"stopped": res.stopped})


def _bundles(model):
    from ..laws import registry
    return registry().get(model, {})
