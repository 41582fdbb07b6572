"""The shared closed loop of every ``nhgen simulate`` scenario (vehicle-independent).

* :func:`run_zoh` -- a fixed-rate sampled-data loop.  At each sample time
  ``t_k = k * dt`` the (optional) measurement model turns the true state into
  what the controller sees, the controller returns an input, an optional
  actuator model (saturation) turns it into the applied input, and the plant
  is integrated with :func:`scipy.integrate.solve_ivp` to ``t_{k+1}`` holding
  the applied input constant (zero-order hold).  The loop checks for
  non-finite or runaway states and lets the scenario stop the run at a
  singular set; either stop raises :class:`nhgen.errors.SimulationError`
  with the time, the state and the reason, never silently returns NaNs.
  Long runs report progress on stderr (:class:`Progress`).
* :class:`SimResult` -- sampled trajectory: ``t`` (N,), true state ``x``
  (N, n), measured state ``y`` (N, ny), commanded input ``u_cmd`` (N, m),
  applied input ``u`` (N, m) and per-sample controller diagnostics ``info``
  (name -> (N,) array).  ``u[k]`` is held on ``[t[k], t[k+1])``.
* Resource bounds: a run has at most :data:`MAX_STEPS` control steps and its
  recorded trajectory at most :data:`MAX_MEMORY` bytes; :func:`check_steps`
  refuses a ``--duration`` x ``--rate`` beyond them before anything runs.  The
  trajectory is stored in preallocated arrays, so its memory is known.
* Measurement helpers: :func:`reach_time` (first time after which a signal
  stays within a band), :func:`rms`, :func:`wrap_angle`,
  :class:`VelocityEstimator` (velocities from noisy pose samples by backward
  differences and a first-order low-pass, as on the experimental rigs).

Example::

    res = run_zoh(plant, controller, x0, t_final=20.0, dt=0.01,
                  actuator=lambda u: np.clip(u, lo, hi), state_names=("x", "y", "psi"))

with ``plant(t, x, u) -> xdot`` and ``controller(t, y, k) -> (u, info)``
(``info`` a dict of floats, may be empty).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy.integrate import solve_ivp

from ..errors import ArgumentError, SimulationError

__all__ = ["SimResult", "Progress", "run_zoh", "check_steps", "MAX_STEPS", "MAX_MEMORY", "MAX_RATE", "reach_time", "rms",
           "wrap_angle", "VelocityEstimator", "format_state", "not_reached"]

#: control steps of one run (duration x rate), e.g. 5000 s at 100 Hz
MAX_STEPS = 500_000
#: bytes of recorded trajectory over the runs of one scenario
MAX_MEMORY = 1 << 30
#: control rate, Hz: each step integrates the plant over one period, so a higher rate only costs time
MAX_RATE = 10_000.0


def check_steps(duration: float, rate: float, *, runs: int = 1, floats_per_step: int = 32,
                argument: str = "--duration") -> int:
    """Refuse a run longer than :data:`MAX_STEPS` control steps or :data:`MAX_MEMORY` bytes of trajectory.

    ``floats_per_step`` is what one sample records (time, state, measurement, inputs, diagnostics);
    ``runs`` the number of runs the scenario keeps.  Returns the number of steps of one run."""
    if not math.isfinite(rate) or rate > MAX_RATE:
        raise ArgumentError("--rate", f"{rate:g} Hz is above the limit of {MAX_RATE:g} Hz for a control loop")
    steps = duration * rate
    if not math.isfinite(steps) or steps > MAX_STEPS:
        raise ArgumentError(argument, f"{duration:g} s at {rate:g} Hz is {steps:.3g} control steps; the limit "
                                      f"is {MAX_STEPS} per run: shorten --duration or lower --rate")
    mem = runs * (steps + 1) * floats_per_step * 8
    if mem > MAX_MEMORY:
        raise ArgumentError(argument, f"{duration:g} s at {rate:g} Hz would record {mem / 2 ** 20:.0f} MiB of "
                                      f"trajectory over {runs} run(s); the limit is {MAX_MEMORY / 2 ** 20:.0f} MiB")
    return int(round(steps))


# --------------------------------------------------------------------------- results
@dataclass
class SimResult:
    """Sampled closed-loop trajectory (see the module docstring for shapes)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u_cmd: np.ndarray
    u: np.ndarray
    info: dict[str, np.ndarray] = field(default_factory=dict)
    state_names: tuple[str, ...] = ()
    stopped: str | None = None      # reason when the scenario stopped the run early (not an error)

    def column(self, name: str) -> np.ndarray:
        return self.x[:, self.state_names.index(name)]


class Progress:
    """Progress on stderr for long runs: a line every ``every`` seconds of wall time.

    Silent for runs that finish quickly (nothing is printed before ``after``
    seconds of wall time) and when ``enabled`` is false.
    """

    def __init__(self, label: str, total: float, enabled: bool = True, every: float = 2.0,
                 after: float = 1.0, stream=None):
        self.label, self.total, self.enabled = label, float(total), enabled
        self.every, self.after = every, after
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.monotonic()
        self.last = self.t0
        self.printed = False

    def update(self, t: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < self.after or now - self.last < self.every:
            return
        self.last = now
        self.printed = True
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        print(f"nhgen: {self.label}: t = {t:.2f} / {self.total:.2f} s ({100 * frac:.0f}%)",
              file=self.stream, flush=True)

    def done(self) -> None:
        if self.enabled and self.printed:
            print(f"nhgen: {self.label}: done in {time.monotonic() - self.t0:.1f} s",
                  file=self.stream, flush=True)


def format_state(x: Sequence[float], names: Sequence[str] = ()) -> str:
    """``x=0.47 y=0.28 ...`` for error messages."""
    if names and len(names) == len(x):
        return " ".join(f"{n}={v:.4g}" for n, v in zip(names, x))
    return "[" + ", ".join(f"{v:.4g}" for v in x) + "]"


def not_reached(v, fmt: str = "{:.3f} s") -> str:
    """``fmt`` of a time, or ``"not reached"`` for None / NaN."""
    return "not reached" if v is None or not math.isfinite(v) else fmt.format(v)


# --------------------------------------------------------------------------- loop
def run_zoh(plant: Callable[[float, np.ndarray, np.ndarray], np.ndarray],
            controller: Callable[[float, np.ndarray, int], tuple[np.ndarray, Mapping[str, float]]],
            x0: Sequence[float], t_final: float, dt: float, *,
            measure: Callable[[float, np.ndarray], np.ndarray] | None = None,
            actuator: Callable[[np.ndarray], np.ndarray] | None = None,
            stop: Callable[[float, np.ndarray, Mapping[str, float]], str | None] | None = None,
            state_names: Sequence[str] = (), label: str = "simulate", progress: bool = True,
            method: str = "RK45", rtol: float = 1e-7, atol: float = 1e-9,
            max_state: float = 1e6) -> SimResult:
    """Fixed-rate sampled-data simulation with zero-order hold.

    ``controller(t_k, y_k, k)`` returns ``(u, info)``; ``measure(t_k, x_k)``
    (default: identity) is what the controller sees; ``actuator(u)`` (default:
    identity) is applied to the plant, e.g. propeller saturation.  ``stop(t,
    x, info)`` may return a string to end the run early (recorded in
    ``SimResult.stopped``) or raise :class:`SimulationError` itself.

    Raises :class:`ArgumentError` beyond :data:`MAX_STEPS`, and
    :class:`SimulationError` (time, state) when the state or a commanded
    input becomes non-finite, when ``|x|`` exceeds ``max_state``, or when the
    integrator fails.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ArgumentError("dt", f"sample period must be positive, got {dt}")
    if not (t_final > 0 and math.isfinite(t_final)):
        raise ArgumentError("t_final", f"duration must be positive, got {t_final}")
    names = tuple(state_names)
    x = np.asarray(x0, dtype=float).copy()
    n_steps = check_steps(t_final, 1.0 / dt)
    N = n_steps + 1
    T = np.arange(N) * dt
    X = Y = UC = U = None
    infos: dict[str, np.ndarray] = {}
    prog = Progress(label, t_final, enabled=progress)
    stopped = None
    last = N - 1
    for k in range(N):
        t = k * dt
        if not np.all(np.isfinite(x)) or np.max(np.abs(x)) > max_state:
            raise SimulationError(f"{label}: state diverged at t = {t:.3f} s: {format_state(x, names)}")
        y = x.copy() if measure is None else np.asarray(measure(t, x.copy()), dtype=float)
        u_cmd, info = controller(t, y, k)
        u_cmd = np.atleast_1d(np.asarray(u_cmd, dtype=float))
        if not np.all(np.isfinite(u_cmd)):
            raise SimulationError(f"{label}: controller returned a non-finite input {u_cmd.tolist()} "
                                  f"at t = {t:.3f} s, state {format_state(x, names)}")
        u = u_cmd.copy() if actuator is None else np.asarray(actuator(u_cmd.copy()), dtype=float)
        if X is None:
            X, Y = np.empty((N, x.size)), np.empty((N, y.size))
            UC, U = np.empty((N, u_cmd.size)), np.empty((N, u.size))
        X[k], Y[k], UC[k], U[k] = x, y, u_cmd, u
        for key, val in (info or {}).items():
            arr = infos.get(key)
            if arr is None:
                arr = infos[key] = np.full(N, math.nan)
            arr[k] = float(val)
        if stop is not None:
            reason = stop(t, x, info or {})
            if reason:
                stopped, last = reason, k
                break
        if k == n_steps:
            break
        sol = solve_ivp(lambda tt, xx: plant(tt, xx, u), (t, t + dt), x, method=method,
                        rtol=rtol, atol=atol)
        if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
            raise SimulationError(f"{label}: integration failed on [{t:.3f}, {t + dt:.3f}] s "
                                  f"({sol.message}); state {format_state(x, names)}, input {u.tolist()}")
        x = sol.y[:, -1]
        prog.update(t)
    prog.done()
    n = last + 1
    return SimResult(T[:n], X[:n], Y[:n], UC[:n], U[:n], {k: v[:n] for k, v in infos.items()}, names, stopped)


# --------------------------------------------------------------------------- measurement helpers
def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    a = np.asarray(a, dtype=float)
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    w = np.where(w == -np.pi, np.pi, w)
    return w if w.ndim else float(w)


def rms(v) -> float:
    v = np.asarray(v, dtype=float)
    return float(np.sqrt(np.mean(v ** 2))) if v.size else math.nan


def reach_time(t, s, band: float, t_min: float = 0.0) -> float:
    """First time ``>= t_min`` after which ``|s|`` stays ``<= band``; NaN if it never settles."""
    t = np.asarray(t, dtype=float)
    s = np.abs(np.asarray(s, dtype=float))
    outside = np.nonzero((s > band) & (t >= t_min))[0]
    if outside.size == 0:
        idx = np.nonzero(t >= t_min)[0]
        return float(t[idx[0]]) if idx.size else math.nan
    last = outside[-1]
    return float(t[last + 1]) if last + 1 < t.size else math.nan


class VelocityEstimator:
    """Body velocities from pose samples, as on a camera-only rig.

    Backward differences of ``(x, y, psi)`` at the sample period ``dt`` (with
    the heading difference wrapped), rotated into the body frame with the
    current heading, then a first-order low-pass with time constant ``tau``
    (``tau = 0``: no filter).  Returns ``(vx, vy, omega)`` in the body frame.
    """

    def __init__(self, dt: float, tau: float = 0.0):
        self.dt, self.tau = dt, tau
        self.prev = None
        self.v = np.zeros(3)

    def __call__(self, pose: Sequence[float]) -> np.ndarray:
        pose = np.asarray(pose, dtype=float)
        if self.prev is None:
            self.prev = pose
            return self.v.copy()
        dx, dy = pose[0] - self.prev[0], pose[1] - self.prev[1]
        dpsi = float(wrap_angle(pose[2] - self.prev[2]))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        raw = np.array([c * dx + s * dy, -s * dx + c * dy, dpsi]) / self.dt
        a = self.dt / (self.tau + self.dt) if self.tau > 0 else 1.0
        self.v = self.v + a * (raw - self.v)
        self.prev = pose
        return self.v.copy()
