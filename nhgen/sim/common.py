"""Shared closed-loop simulation helpers (vehicle-independent).

Every ``nhgen simulate`` scenario is built from the same four pieces:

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
  (N, n), measured state ``y`` (N, n), commanded input ``u_cmd`` (N, m),
  applied input ``u`` (N, m) and per-sample controller diagnostics ``info``
  (name -> (N,) array).  ``u[k]`` is held on ``[t[k], t[k+1])``.
* :func:`add_output_arguments`, :func:`write_json_result`,
  :func:`save_figure`, :func:`new_figure` -- the ``--plot FILE`` and
  ``--json FILE`` options.  JSON goes through :func:`nhgen.fileio.write_json`
  (atomic, sorted keys; numpy scalars/arrays converted, non-finite values
  become ``null``).  Figures are drawn on a matplotlib ``Agg`` canvas (no
  display needed, no global pyplot state) and saved to a temporary sibling
  file that is moved into place with ``os.replace``, so a plot file is never
  half-written; the format follows the file suffix (``.png``, ``.pdf``,
  ``.svg``).
* small measurement helpers: :func:`reach_time` (first time after which a
  signal stays within a band), :func:`rms`, :func:`wrap_angle`,
  :class:`VelocityEstimator` (velocities from noisy pose samples by backward
  differences and a first-order low-pass, as on the experimental rigs).

Example::

    from nhgen.sim.common import run_zoh
    res = run_zoh(plant, controller, x0, t_final=20.0, dt=0.01,
                  measure=None, actuator=lambda u: np.clip(u, lo, hi),
                  state_names=("x", "y", "psi"), label="usv-setpoint")

with ``plant(t, x, u) -> xdot`` and ``controller(t, y, k) -> (u, info)``
(``info`` a dict of floats, may be empty) .
"""
from __future__ import annotations

import io
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy.integrate import solve_ivp

from ..errors import ArgumentError, SimulationError
from ..fileio import atomic_write_bytes, check_writable, write_json

__all__ = [
    "SimResult", "Progress", "run_zoh", "add_output_arguments", "write_json_result", "jsonable",
    "new_figure", "save_figure", "reach_time", "rms", "wrap_angle", "VelocityEstimator",
    "positive_float", "format_state", "check_output_paths",
]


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

    Raises :class:`SimulationError` (time, state) when the state or a
    commanded input becomes non-finite, when ``|x|`` exceeds ``max_state``,
    or when the integrator fails.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ArgumentError("dt", f"sample period must be positive, got {dt}")
    if not (t_final > 0 and math.isfinite(t_final)):
        raise ArgumentError("t_final", f"duration must be positive, got {t_final}")
    names = tuple(state_names)
    x = np.asarray(x0, dtype=float).copy()
    n_steps = int(round(t_final / dt))
    ts, xs, ys, ucs, us = [], [], [], [], []
    infos: dict[str, list[float]] = {}
    prog = Progress(label, t_final, enabled=progress)
    stopped = None
    for k in range(n_steps + 1):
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
        ts.append(t)
        xs.append(x.copy())
        ys.append(y)
        ucs.append(u_cmd)
        us.append(u)
        for key, val in (info or {}).items():
            infos.setdefault(key, [math.nan] * (len(ts) - 1)).append(float(val))
        for key in infos:
            if len(infos[key]) < len(ts):
                infos[key].append(math.nan)
        if stop is not None:
            reason = stop(t, x, info or {})
            if reason:
                stopped = reason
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
    return SimResult(np.array(ts), np.array(xs), np.array(ys), np.array(ucs), np.array(us),
                     {k: np.array(v) for k, v in infos.items()}, names, stopped)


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


# --------------------------------------------------------------------------- CLI output
def positive_float(text: str) -> float:
    """argparse ``type=`` for strictly positive finite floats."""
    import argparse
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text}")
    return v


def add_output_arguments(parser) -> None:
    """``--plot FILE``, ``--json FILE`` and ``--quiet`` (no progress on stderr)."""
    parser.add_argument("--plot", metavar="FILE", help="write the figures to FILE (.png, .pdf or .svg)")
    parser.add_argument("--json", metavar="FILE", help="write the reported figures to FILE as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress messages on stderr")


def jsonable(obj):
    """Convert numpy scalars/arrays (recursively) to JSON types; non-finite floats -> None."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def write_json_result(path, obj, argument: str = "--json") -> None:
    """Write ``obj`` (numpy allowed) as sorted JSON, atomically."""
    write_json(path, jsonable(obj), argument)


_PLOT_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}


def _plot_format(path, argument="--plot") -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in _PLOT_FORMATS:
        raise ArgumentError(argument, f"unsupported plot format {suffix or '(none)'!r} "
                                      f"(use {', '.join(sorted(_PLOT_FORMATS))})")
    return _PLOT_FORMATS[suffix]


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(10.0, 7.5), **kwargs):
    """A figure and its axes on an Agg canvas (headless, independent of pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kwargs)
    return fig, axes


def save_figure(fig, path, argument: str = "--plot", dpi: int = 120) -> None:
    """Render ``fig`` in memory, then write it atomically (:func:`nhgen.fileio.atomic_write_bytes`)."""
    fmt = _plot_format(path, argument)
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    atomic_write_bytes(path, buf.getvalue(), argument)


def check_output_paths(args) -> None:
    """Fail fast (before a long run) on a bad ``--plot`` suffix or an unwritable output path."""
    if getattr(args, "plot", None):
        _plot_format(args.plot)
        check_writable(args.plot, "--plot")
    if getattr(args, "json", None):
        check_writable(args.json, "--json")
