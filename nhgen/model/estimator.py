"""Estimator declarations: ``<models>/estimators/<model>.toml`` (light loader, no SymPy).

One file per vehicle declares, as data, what its EKF assumes (docs/estimation.md)::

    [estimator]
    model = "diffdrive"             # the vehicle model file this filter runs on
    process = "odometry"            # "odometry" (2.4) on encoder increments, or "euler" (forward Euler)
    [rates]
    control = 100                   # Hz; encoders are read at every control step
    camera = 20                     # Hz; must divide the control rate
    [process]                       # odometry: slip (1) and sigma (rad per increment)
    slip = 0.02                     # euler: sigma = { <state> = std density, ... }
    sigma = 0.0015
    surface = { low = 0.02, high = 0.2 }   # optional: slip assumed per surface
    [camera]
    measures = ["x", "y", "theta"]  # model states the camera measures
    latency = 0.05                  # s, a whole number of control periods, at most `buffer`
    buffer = 0.1                    # s of stored filter history
    sigma = { x = 0.003, y = 0.003, theta = 0.02 }
    gate = 0.999                    # chi-square probability of the NIS gate
    relock = 20                     # frames gated in a row before the filter restarts from the camera (0: never)
    [initial]
    sigma = { x = 0.01, y = 0.01, theta = 0.03 }

Covariances are diagonal, given as standard deviations; a deviation that is
zero, negative or not finite would make the covariance not positive definite
and is refused.  Every error is one :class:`ModelError` naming the file and key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import ArgumentError, ModelError
from .settings import constant, read_toml

SECTIONS = {"estimator", "rates", "process", "camera", "initial"}
ESTIMATOR_KEYS = {"model", "description", "process"}
RATE_KEYS = {"control", "camera"}
CAMERA_KEYS = {"measures", "latency", "buffer", "sigma", "gate", "relock"}
INITIAL_KEYS = {"sigma"}
PROCESS_KINDS = {"odometry": {"slip", "sigma", "surface"}, "euler": {"sigma"}}
#: bounds on a declaration (resources: the history buffer and the rates)
MAX_BUFFER_STEPS = 1000
MAX_RATE = 10000.0


@dataclass(frozen=True)
class EstimatorSpec:
    model: str
    path: Path
    description: str
    process: str                          # "odometry" or "euler"
    states: tuple[str, ...]               # the model's states, in order
    angles: tuple[str, ...]               # states flagged angle = true
    control_rate: float                   # Hz
    camera_rate: float                    # Hz
    process_noise: dict                   # odometry: {"slip", "sigma", "surface"}; euler: {state: std density}
    measures: tuple[str, ...]
    camera_sigma: dict                    # measured state -> std
    latency: float                        # s
    buffer: float                         # s
    gate: float                           # chi-square probability
    relock: int                           # gated frames in a row before a restart from the camera (0: never)
    initial_sigma: dict                   # state -> std

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate

    @property
    def camera_every(self) -> int:
        """Control steps between camera frames."""
        return int(round(self.control_rate / self.camera_rate))

    @property
    def latency_steps(self) -> int:
        return int(round(self.latency * self.control_rate))

    @property
    def buffer_steps(self) -> int:
        return int(round(self.buffer * self.control_rate))

    @property
    def gate_threshold(self) -> float:
        """NIS threshold: the ``gate`` quantile of chi-square with one degree per measured state,
        ``2 P^-1(k/2, gate)`` (the formula of ``scipy.stats.chi2.ppf``, bit for bit; importing
        ``scipy.stats`` alone would add 0.4 s to every derive)."""
        from scipy.special import gammaincinv
        return float(2 * gammaincinv(len(self.measures) / 2, self.gate))


def _keys(table, allowed, path, where):
    if not isinstance(table, dict):
        raise ModelError(path, where, "expected a table")
    for k in table:
        if k not in allowed:
            raise ModelError(path, f"{where}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _positive(value, path, key) -> float:
    if value is None:
        raise ModelError(path, key, "missing")
    v = constant(value, path, key)
    if not v > 0:
        raise ModelError(path, key, f"must be positive, got {v}")
    return v


def _sigmas(table, names, path, key) -> dict:
    """One positive standard deviation per name (a diagonal covariance that is positive definite)."""
    if not isinstance(table, dict):
        raise ModelError(path, key, "expected a table of standard deviations, one per state "
                                    f"({', '.join(names)})")
    for k in table:
        if k not in names:
            raise ModelError(path, f"{key}.{k}", f"not one of the states {', '.join(names)}")
    out = {}
    for n in names:
        if n not in table:
            raise ModelError(path, f"{key}.{n}", "missing standard deviation")
        v = constant(table[n], path, f"{key}.{n}")
        if not v > 0:
            raise ModelError(path, f"{key}.{n}", f"standard deviation {v} makes the covariance not "
                                                 "positive definite (must be > 0)")
        out[n] = v
    return out


def _whole(value, step, path, key, what):
    n = value / step
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ModelError(path, key, f"{value:g} is not a whole number of {what} ({step:g})")
    return int(round(n))


def _model_states(model: str, path: Path) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """State names and angle states of the model file, read without SymPy."""
    from .. import project
    mpath = project.current().models / f"{model}.toml"
    if not mpath.is_file():
        raise ModelError(path, "estimator.model", f"no model file {mpath}")
    data = read_toml(mpath)
    states = data.get("states")
    if not isinstance(states, dict) or not states:
        raise ModelError(mpath, "states", "missing section")
    angles = tuple(k for k, v in states.items() if isinstance(v, dict) and v.get("angle") is True)
    return tuple(states), angles


def estimator_file(model: str) -> Path:
    from .. import project
    return project.current().models / "estimators" / f"{model}.toml"


def load_estimator(name_or_path: str | Path) -> EstimatorSpec:
    """Read and validate an estimator declaration (a model name, or a path to a file)."""
    s = str(name_or_path)
    path = Path(s) if (s.endswith(".toml") or "/" in s) else estimator_file(s)
    if not path.is_file() and not (s.endswith(".toml") or "/" in s):
        raise ArgumentError("model", f"no estimator declaration {path}")
    data = read_toml(path)
    for sec in data:
        if sec not in SECTIONS:
            raise ModelError(path, sec, f"unknown section (allowed: {', '.join(sorted(SECTIONS))})")
    for sec in SECTIONS:
        if sec not in data:
            raise ModelError(path, sec, "missing section")
    est = data["estimator"]
    _keys(est, ESTIMATOR_KEYS, path, "estimator")
    model = est.get("model")
    if not isinstance(model, str) or not model:
        raise ModelError(path, "estimator.model", "expected a model name")
    process = est.get("process")
    if process not in PROCESS_KINDS:
        raise ModelError(path, "estimator.process", f"expected one of {', '.join(sorted(PROCESS_KINDS))}, "
                                                    f"got {process!r}")
    states, angles = _model_states(model, path)

    rates = data["rates"]
    _keys(rates, RATE_KEYS, path, "rates")
    control = _positive(rates.get("control"), path, "rates.control")
    camera = _positive(rates.get("camera"), path, "rates.camera")
    if control > MAX_RATE:
        raise ModelError(path, "rates.control", f"above the limit of {MAX_RATE:g} Hz")
    if camera > control:
        raise ModelError(path, "rates.camera", f"{camera:g} Hz is faster than the control rate {control:g} Hz")
    ratio = control / camera
    if abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ModelError(path, "rates.camera", f"{camera:g} Hz is not a divisor of the control rate "
                                               f"{control:g} Hz")
    dt = 1.0 / control

    proc = data["process"]
    _keys(proc, PROCESS_KINDS[process], path, "process")
    if process == "odometry":
        if "x" not in states or len(states) != 3:
            raise ModelError(path, "estimator.process", "odometry needs a planar pose model (x, y, heading)")
        noise = {"slip": constant(proc.get("slip", 0.0), path, "process.slip"),
                 "sigma": _positive(proc.get("sigma"), path, "process.sigma")}
        if noise["slip"] < 0:
            raise ModelError(path, "process.slip", f"must be >= 0, got {noise['slip']}")
        surface = proc.get("surface", {})
        if not isinstance(surface, dict):
            raise ModelError(path, "process.surface", "expected a table: surface name = relative slip std")
        noise["surface"] = {str(k): _positive(v, path, f"process.surface.{k}") for k, v in surface.items()}
    else:
        noise = _sigmas(proc.get("sigma"), states, path, "process.sigma")

    cam = data["camera"]
    _keys(cam, CAMERA_KEYS, path, "camera")
    measures = cam.get("measures")
    if not isinstance(measures, list) or not measures or not all(isinstance(m, str) for m in measures):
        raise ModelError(path, "camera.measures", "expected a list of state names")
    for m in measures:
        if m not in states:
            raise ModelError(path, "camera.measures", f"{m!r} is not a state of {model} ({', '.join(states)})")
    if len(set(measures)) != len(measures):
        raise ModelError(path, "camera.measures", "a state is listed twice")
    latency = constant(cam.get("latency", 0.0), path, "camera.latency")
    if latency < 0:
        raise ModelError(path, "camera.latency", f"must be >= 0, got {latency}")
    buffer = constant(cam.get("buffer", latency), path, "camera.buffer")
    lat_steps = _whole(latency, dt, path, "camera.latency", "control periods")
    buf_steps = _whole(buffer, dt, path, "camera.buffer", "control periods")
    if buf_steps > MAX_BUFFER_STEPS:
        raise ModelError(path, "camera.buffer", f"{buf_steps} control steps, above the limit of {MAX_BUFFER_STEPS}")
    if lat_steps > buf_steps:
        raise ModelError(path, "camera.latency", f"{latency:g} s is longer than the buffer "
                                                 f"camera.buffer = {buffer:g} s")
    sig = _sigmas(cam.get("sigma"), tuple(measures), path, "camera.sigma")
    gate = constant(cam.get("gate", 0.999), path, "camera.gate")
    if not 0 < gate < 1:
        raise ModelError(path, "camera.gate", f"a probability in (0, 1), got {gate}")
    relock = cam.get("relock", 0)
    if isinstance(relock, bool) or not isinstance(relock, int) or not 0 <= relock <= MAX_BUFFER_STEPS:
        raise ModelError(path, "camera.relock", f"a whole number of frames in [0, {MAX_BUFFER_STEPS}], got {relock!r}")

    ini = data["initial"]
    _keys(ini, INITIAL_KEYS, path, "initial")
    initial = _sigmas(ini.get("sigma"), states, path, "initial.sigma")
    return EstimatorSpec(model, path, str(est.get("description", "")), process, states, angles, control, camera,
                         noise, tuple(measures), sig, latency, buffer, gate, relock, initial)
