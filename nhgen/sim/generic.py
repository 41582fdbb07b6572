"""``nhgen simulate FILE.toml``: the closed loop of any model and controller, declared as data.

A scenario file names a model and a controller of the project; the plant is the
generated ``<model>/dynamics`` bundle's ``rhs`` and the law the generated
``<model>/<controller>`` bundle, both loaded through :mod:`nhgen.runtime`
(no SymPy).  The loop holds the input for one control period (zero-order hold)
and integrates the plant with ``scipy.integrate.solve_ivp``; integral states of
the law are integrated with it.

Format (``[scenario]`` model, controller, duration (s), rate (Hz);
``[controller] gains`` overrides of the law's gains by name;
``[plant] saturate = true`` (the model's input limits ``<input>_max`` on the
plant, the law's ``<input>_lim`` gains set to them, and its integrals held
while an input is at its limit and its surface pushes further into it);
``[plant] mismatch`` factors on nominal parameters, or ``[plant] parameters``
absolute values, each within the model's declared uncertainty;
``[initial] state`` and optionally ``integrals = "zero"|"surface"``
(``surface``: the law's integral states start where its surfaces are zero,
solved from the generated law itself); ``[target]`` constant exogenous signals
(their derivatives are zero), or a path in closed form (below), or
``[setpoint]``; ``[report]`` per-surface ``tolerance``, ``hold`` (s) and, with a
path, ``tracking_tolerance`` (m)).  *Converged* means every surface (and, with
a path, the distance to the target) stays within its tolerance over the last
``hold`` seconds; the exit code is 0 when the run converged, 1 when it ran but
did not, 2 on bad input.

Target paths (``[target] path = ...``), with their time derivatives to any
order in closed form, filled into the law's target argument (a base signal
``xt`` and its derivatives ``xt_d1``, ``xt_d2``, ...; the path's two
coordinates go to the first two base signals, or to ``coordinates = [...]``):

* ``path = "line"``: ``origin = [x0, y0]`` (m), ``heading`` (deg), ``speed`` (m/s);
  ``p(t) = origin + speed t (cos heading, sin heading)``;
* ``path = "circle"``: ``centre = [cx, cy]`` (m), ``radius`` (m), ``speed`` (m/s),
  ``phase`` (deg, default -90: the start below the centre), ``direction = "ccw"|"cw"``;
  ``p(t) = c + r (cos(phase + w t), sin(phase + w t))``, ``w = +-speed/r``, and
  the k-th derivative is ``r w^k (cos(. + k pi/2), sin(. + k pi/2))``.

The hybrid setpoint law (Section 3.3.4): ``[controller] supervisor = "hybrid"``
(and ``approach = true`` for the approach start) runs the bundle's supervisor
(:class:`HybridSupervisor`) with its ``[hybrid]`` settings; ``[report]
position_tolerance`` (m) and ``heading_tolerance`` (deg) judge the pose against
the setpoint (then the surfaces are checked only with an explicit ``tolerance``).

Measurement noise: ``[measure] noise = { psi = 0.01, ... }`` (standard
deviations in the units of each state) and ``seed``: the law (and the
supervisor) see the state plus Gaussian noise (:class:`NoiseStreams`); the
plant and the report use the true state.

``follows = ["x", "y"]`` names the states that track the path (default: the
model's first two states); the report gives their distance to the target.
"""
from __future__ import annotations

import math
import re
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from ..errors import ArgumentError, ModelError, SimulationError
from .output import add_output_arguments, check_output_paths, exit_code, new_figure, save_figure, write_json_result

from .loop import MAX_RATE, MAX_STEPS  # noqa: E402  (the bounds of every simulation)
_SECTIONS = {"scenario", "controller", "plant", "initial", "measure", "target", "setpoint", "report"}


def _num(v, file, key, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise ModelError(file, key, f"expected a finite {'positive ' if positive else ''}number, got {v!r}")
    return float(v)


def load_scenario(path: str | Path) -> dict:
    file = Path(path)
    if not file.is_file():
        raise ArgumentError("FILE", f"no scenario file {file}")
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(file, None, f"not valid TOML: {exc}") from None
    for k in data:
        if k not in _SECTIONS:
            raise ModelError(file, k, f"unknown section (known: {', '.join(sorted(_SECTIONS))})")
    sc = data.get("scenario")
    if not isinstance(sc, dict):
        raise ModelError(file, "scenario", "missing [scenario] table")
    for k in sc:
        if k not in ("name", "model", "controller", "duration", "rate"):
            raise ModelError(file, f"scenario.{k}", "unknown key")
    for k in ("model", "controller"):
        if not isinstance(sc.get(k), str):
            raise ModelError(file, f"scenario.{k}", "missing (a name)")
    duration = _num(sc.get("duration"), file, "scenario.duration", positive=True)
    rate = _num(sc.get("rate"), file, "scenario.rate", positive=True)
    if duration * rate > MAX_STEPS or rate > MAX_RATE:
        raise ModelError(file, "scenario.duration" if rate <= MAX_RATE else "scenario.rate",
                         f"{duration:g} s at {rate:g} Hz: the limits are {MAX_STEPS} control steps and "
                         f"{MAX_RATE:g} Hz")
    return {"file": file, "name": str(sc.get("name", file.stem)), "model": sc["model"],
            "controller": sc["controller"], "duration": duration, "rate": rate,
            "mismatch": dict((data.get("plant") or {}).get("mismatch") or {}),
            "parameters": dict((data.get("plant") or {}).get("parameters") or {}),
            "plant_keys": data.get("plant") or {},
            "initial": dict((data.get("initial") or {}).get("state") or {}),
            "initial_keys": dict(data.get("initial") or {}),
            "target": dict(data.get("target") or {}), "setpoint": dict(data.get("setpoint") or {}),
            "report": dict(data.get("report") or {}),
            "controller_keys": dict(data.get("controller") or {}),
            "measure_keys": dict(data.get("measure") or {})}


def _vector(names, given: dict, file, key, default=None):
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ModelError(file, f"{key}.{unknown[0]}", f"unknown name (known: {', '.join(names)})")
    out = []
    for n in names:
        if n in given:
            out.append(_num(given[n], file, f"{key}.{n}"))
        elif default is not None:
            out.append(default)
        else:
            raise ModelError(file, f"{key}.{n}", "missing")
    return np.array(out)


PATHS = ("line", "circle")
_PATH_KEYS = {"line": {"path", "origin", "heading", "speed", "coordinates", "follows"},
              "circle": {"path", "centre", "radius", "speed", "phase", "direction", "coordinates", "follows"}}
_DERIV = re.compile(r"^(.*)_d([0-9]+)$")


def _pair(v, file, key):
    if not isinstance(v, list) or len(v) != 2:
        raise ModelError(file, key, f"expected two numbers [x, y], got {v!r}")
    return tuple(_num(a, file, f"{key}[{i}]") for i, a in enumerate(v))


class PathJet:
    """A target path of the scenario file in closed form: ``jet(t)`` is the law's target vector
    (each coordinate and its time derivatives, in the order of the law's target symbols)."""

    def __init__(self, kind, coords, layout, origin=(0.0, 0.0), heading=0.0, speed=0.0, centre=(0.0, 0.0),
                 radius=1.0, phase=-math.pi / 2, omega=0.0):
        self.kind, self.coords, self.layout = kind, tuple(coords), tuple(layout)   # layout: (coord index, order)
        self.origin, self.heading, self.speed = origin, heading, speed
        self.centre, self.radius, self.phase, self.omega = centre, radius, phase, omega

    def derivative(self, t: float, k: int) -> tuple[float, float]:
        """k-th time derivative of the path position at time t."""
        if self.kind == "line":
            if k == 0:
                return (self.origin[0] + self.speed * t * math.cos(self.heading),
                        self.origin[1] + self.speed * t * math.sin(self.heading))
            if k == 1:
                return self.speed * math.cos(self.heading), self.speed * math.sin(self.heading)
            return 0.0, 0.0
        a = self.phase + self.omega * t + k * math.pi / 2
        g = self.radius * self.omega ** k
        base = self.centre if k == 0 else (0.0, 0.0)
        return base[0] + g * math.cos(a), base[1] + g * math.sin(a)

    def __call__(self, t: float) -> np.ndarray:
        cache = {}
        out = np.empty(len(self.layout))
        for j, (c, k) in enumerate(self.layout):
            if k not in cache:
                cache[k] = self.derivative(t, k)
            out[j] = cache[k][c]
        return out

    def position(self, t: float) -> tuple[float, float]:
        return self.derivative(t, 0)


def _target_path(file, tgt: dict, syms: list[str], states: list[str]):
    """(PathJet, indices of the follower states) from a ``[target] path = ...`` table."""
    kind = tgt.get("path")
    if kind not in PATHS:
        raise ModelError(file, "target.path", f"unknown path {kind!r} (known: {', '.join(PATHS)})")
    for k in tgt:
        if k not in _PATH_KEYS[kind]:
            raise ModelError(file, f"target.{k}", f"unknown key for a {kind} (known: "
                                                  f"{', '.join(sorted(_PATH_KEYS[kind]))})")
    bases = [s for s in syms if not _DERIV.match(s)]
    coords = tgt.get("coordinates", bases[:2])
    if (not isinstance(coords, list) or len(coords) != 2 or any(c not in bases for c in coords)):
        raise ModelError(file, "target.coordinates", f"expected two of the law's target signals {bases}, "
                                                     f"got {coords!r}")
    layout = []
    for s in syms:
        m = _DERIV.match(s)
        base, order = (m.group(1), int(m.group(2))) if m else (s, 0)
        if base not in coords:
            raise ModelError(file, f"target.{s}", f"the law's target signal {s} is not a coordinate of the path "
                                                  f"({', '.join(coords)})")
        layout.append((coords.index(base), order))
    follows = tgt.get("follows", states[:2])
    if not isinstance(follows, list) or len(follows) != 2 or any(f not in states for f in follows):
        raise ModelError(file, "target.follows", f"expected two states of the model {states}, got {follows!r}")
    speed = _num(tgt.get("speed"), file, "target.speed", positive=True)
    if kind == "line":
        jet = PathJet("line", coords, layout, origin=_pair(tgt.get("origin"), file, "target.origin"),
                      heading=math.radians(_num(tgt.get("heading", 0.0), file, "target.heading")), speed=speed)
    else:
        radius = _num(tgt.get("radius"), file, "target.radius", positive=True)
        direction = tgt.get("direction", "ccw")
        if direction not in ("ccw", "cw"):
            raise ModelError(file, "target.direction", f"expected \"ccw\" or \"cw\", got {direction!r}")
        jet = PathJet("circle", coords, layout, centre=_pair(tgt.get("centre"), file, "target.centre"),
                      radius=radius, phase=math.radians(_num(tgt.get("phase", -90.0), file, "target.phase")),
                      omega=(1.0 if direction == "ccw" else -1.0) * speed / radius)
    return jet, [states.index(f) for f in follows]


def wrap(a):
    """Angle wrapped to (-pi, pi]."""
    w = np.mod(np.asarray(a, dtype=float) + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


class HybridSupervisor:
    """The supervisor of the hybrid setpoint law (Section 3.3.4) on arrays of runs, shape (N, ...).

    The setpoint law's own supervisor, with the bundle's ``[hybrid]`` settings
    (``data.controller.hybrid`` of its manifest):

    * equal headings (``|z1| < z1_min`` at the start): first turn in place to
      ``psis +- perturbation``, towards the bearing of the setpoint, with the
      current position as setpoint; switch to the true setpoint within
      ``switch_tolerance x perturbation`` of that heading;
    * re-trigger: heading converged, ``|z5| < z5_switch``, lateral error
      ``|z3| > retrigger_z3`` (3.11) and the vessel settled (``|vx|, |vy| <
      settle_speed``): the equal-headings turn again, at most ``max_retriggers``;
    * approach (``approach = true``): run to ``(xs, ys, bearing)`` first, at most
      ``approach_legs`` legs, then to the setpoint within ``approach_radius``;
    * surge mode (:meth:`mode`): while ``|z5| < z5_switch`` the surge function of
      the bundle is used instead of the main law (3.26) (which divides by ``mr z5``).

    Phases per run: 0 approach, 1 perturb (equal-headings turn), 2 main.
    The state layout is the USV law's (x, y, psi, vx, vy, omega)."""

    def __init__(self, hybrid: dict, z5_switch: float, setpoint, x0, approach: bool = False):
        self.hy = hybrid
        self.z5s = float(z5_switch)
        self.sp = np.asarray(setpoint, dtype=float)
        x0 = np.atleast_2d(np.asarray(x0, dtype=float))
        N = x0.shape[0]
        self.z1_min = hybrid.get("z1_min", 0.05)
        self.phase = np.full(N, 2, dtype=np.int8)
        self.active = np.tile(self.sp, (N, 1))
        self.tol = np.zeros(N)
        self.retriggers = np.zeros(N, dtype=np.int64)
        self.legs = np.zeros(N, dtype=np.int64)
        xs, ys, psis = self.sp
        dist = np.hypot(xs - x0[:, 0], ys - x0[:, 1])
        R = hybrid.get("approach_radius", 0.03)
        app = np.full(N, bool(approach)) & (dist > R)
        self.phase[app] = 0
        self.active[app, 2] = np.arctan2(ys - x0[app, 1], xs - x0[app, 0])
        self._perturb(~app & (np.abs(wrap(x0[:, 2] - psis)) < self.z1_min) & (dist > 1e-3), x0)

    def _perturb(self, mask, y):
        if not mask.any():
            return
        xs, ys, psis = self.sp
        bearing = np.arctan2(ys - y[mask, 1], xs - y[mask, 0])
        delta = np.where(wrap(bearing - psis) >= 0, 1.0, -1.0) * self.hy.get("perturbation", 0.5)
        self.phase[mask] = 1
        self.active[mask, 0], self.active[mask, 1], self.active[mask, 2] = y[mask, 0], y[mask, 1], psis + delta
        self.tol[mask] = self.hy.get("switch_tolerance", 0.1) * np.abs(delta)

    def update(self, y) -> np.ndarray:
        """Advance the phases on the measured states y (N, 6); the law's setpoint argument (N, 3)."""
        hy, z5s, z1_min = self.hy, self.z5s, self.z1_min
        xs, ys, psis = self.sp
        v = hy.get("settle_speed", 0.005)
        ph0 = self.phase.copy()
        still = (np.abs(y[:, 3]) < v) & (np.abs(y[:, 4]) < v)
        A = ph0 == 0
        if A.any():
            dist = np.hypot(y[:, 0] - xs, y[:, 1] - ys)
            R = hy.get("approach_radius", 0.03)
            settled = still & (np.abs(y[:, 5]) < z5s) & (np.abs(wrap(y[:, 2] - self.active[:, 2])) < z1_min)
            leg = A & (dist >= R) & (self.legs < hy.get("approach_legs", 0)) & settled
            self.legs += leg
            self.active[leg, 2] = np.arctan2(ys - y[leg, 1], xs - y[leg, 0])
            main = A & ~leg & ((dist < R) | settled)
            self.phase[main] = 2
            self.active[main] = self.sp
            self._perturb(main & (np.abs(wrap(y[:, 2] - psis)) < z1_min), y)
        B = (ph0 == 1) & (np.abs(wrap(y[:, 2] - self.active[:, 2])) < self.tol)
        self.phase[B] = 2
        self.active[B] = self.sp
        z1 = wrap(y[:, 2] - psis)
        z3 = -(y[:, 0] - xs) * np.sin(y[:, 2]) + (y[:, 1] - ys) * np.cos(y[:, 2])      # (3.11)
        C = ((ph0 == 2) & (self.retriggers < hy.get("max_retriggers", 0)) & (np.abs(z1) < z1_min)
             & (np.abs(y[:, 5]) < z5s) & (np.abs(z3) > hy.get("retrigger_z3", 0.005)) & still)
        self.retriggers += C
        self._perturb(C, y)
        out = self.active.copy()
        # heading error wrapped to (-pi, pi] before it enters z1 (3.11)
        out[:, 2] = y[:, 2] - wrap(y[:, 2] - self.active[:, 2])
        return out

    def surge_mode(self, pivot) -> np.ndarray:
        """Rows in surge mode: ``|z5| < z5_switch`` (the hybrid law's switch)."""
        return np.abs(np.asarray(pivot)[..., 0]) < self.z5s


class NoiseStreams:
    """Gaussian measurement noise on the states the law sees, for N runs, each run from its own seed
    (``numpy.random.default_rng(seed)``).  Drawn in blocks of :attr:`BLOCK` steps per run, so a run's
    sequence is the same whether it is stepped alone (``nhgen simulate``) or with others (a study)."""

    BLOCK = 256

    def __init__(self, seeds, sigma):
        self.sigma = np.asarray(sigma, dtype=float)
        self.cols = np.nonzero(self.sigma > 0)[0]
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]
        self.block, self.buf = -1, None

    def sample(self, k: int) -> np.ndarray:
        """The additive noise (N, n) at control step k (steps visited in order)."""
        b = k // self.BLOCK
        if b != self.block:
            if b != self.block + 1:
                raise ValueError("noise blocks must be drawn in order")
            self.buf = np.stack([r.standard_normal((self.BLOCK, len(self.cols))) for r in self.rngs])
            self.block = b
        out = np.zeros((len(self.rngs), self.sigma.size))
        out[:, self.cols] = self.buf[:, k % self.BLOCK] * self.sigma[self.cols]
        return out


def windup(u, s, e, limits) -> np.ndarray:
    """Integrals to hold (conditional integration): integral i while input i is at its limit and
    surface i pushes further into it (sign of s_i = sign of its integrand), as in the thesis tracking
    runs (3.35), (3.44).  Arrays (N, ...); the first min(len) inputs pair with the integrals."""
    k = min(u.shape[1], e.shape[1])
    hold = np.zeros(e.shape, dtype=bool)
    hold[:, :k] = (np.abs(u[:, :k]) >= limits[:k] * (1 - 1e-9)) & (np.sign(s[:, :k]) == np.sign(e[:, :k]))
    return hold


def plant_parameters(sc: dict, plant_b) -> dict[str, float]:
    """The plant's parameters of a scenario: nominal, times ``[plant] mismatch`` factors or replaced by
    ``[plant] parameters`` values, each within the declared uncertainty (Table 3.2 for the USV)."""
    file = sc["file"]
    pp = plant_b.params()
    nominal = dict(pp)

    def check(k, value, key):
        unc = plant_b.symbols.get(k, {}).get("uncertainty", 0.0)
        if abs(value - nominal[k]) > unc * (1 + 1e-9) + 1e-15 * abs(nominal[k]):
            raise ModelError(file, key, f"{value:g} is outside the declared bounds {nominal[k]:g} +- {unc:g}")
        return value

    for k, fac in sc["mismatch"].items():
        if k not in pp:
            raise ModelError(file, f"plant.mismatch.{k}", f"unknown parameter (known: {', '.join(pp)})")
        fac = _num(fac, file, f"plant.mismatch.{k}", positive=True)
        pp[k] = check(k, nominal[k] * fac, f"plant.mismatch.{k}")
    for k, val in sc.get("parameters", {}).items():
        if k not in pp:
            raise ModelError(file, f"plant.parameters.{k}", f"unknown parameter (known: {', '.join(pp)})")
        if k in sc["mismatch"]:
            raise ModelError(file, f"plant.parameters.{k}", "also given in plant.mismatch")
        pp[k] = check(k, _num(val, file, f"plant.parameters.{k}"), f"plant.parameters.{k}")
    return pp


def prepare(sc: dict) -> dict:
    """Everything a run of the scenario needs, resolved and checked against the generated bundles:
    the runtime bundles, the plant's parameter vector, the initial state, the law's fixed arguments,
    the target path, the integral start and the report tolerances."""
    from .. import runtime

    file = sc["file"]
    for k in sc["plant_keys"]:
        if k not in ("mismatch", "parameters", "saturate"):
            raise ModelError(file, f"plant.{k}", "unknown key (known: mismatch, parameters, saturate)")
    for k in sc.get("initial_keys", {}):
        if k not in ("state", "integrals"):
            raise ModelError(file, f"initial.{k}", "unknown key (known: state, integrals)")
    try:
        plant_b = runtime.load_bundle(sc["model"], "dynamics")
        law_b = runtime.load_bundle(sc["model"], sc["controller"])
    except ArgumentError as exc:
        raise ModelError(file, "scenario", str(exc)) from None
    rhs = plant_b.function("rhs")
    law_name = next((f for f in law_b.functions if f.endswith("_law")), law_b.functions[0])
    law = law_b.function(law_name)
    states = plant_b.data["model"]["states"]
    angles = set(plant_b.data["model"].get("angles", []))
    pp = plant_parameters(sc, plant_b)
    pvec = tuple(pp[n] for n in plant_b.param_names)
    x0 = _vector(states, sc["initial"], file, "initial.state")
    # exogenous inputs of the law
    args = {a["name"]: a for a in law.inputs}
    fixed = {}
    path, follows = None, None
    if "target" in args:
        syms = args["target"]["symbols"]
        if "path" in sc["target"]:
            path, follows = _target_path(file, sc["target"], syms, states)
        else:
            bases = sorted({s for s in syms if not any(s.startswith(b + "_d") and s != b for b in syms if b != s)})
            tv = []
            for s in syms:
                if s in sc["target"]:
                    tv.append(_num(sc["target"][s], file, f"target.{s}"))
                elif any(s.startswith(b + "_d") for b in sc["target"]):
                    tv.append(0.0)      # derivatives of a constant target
                else:
                    raise ModelError(file, f"target.{s}", "missing")
            unknown = sorted(set(sc["target"]) - set(syms))
            if unknown:
                raise ModelError(file, f"target.{unknown[0]}", f"unknown signal (known: {', '.join(bases)})")
            fixed["target"] = tuple(tv)
    elif "path" in sc["target"]:
        raise ModelError(file, "target.path", f"the law {law_name} takes no target argument")
    if "setpoint" in args:
        fixed["setpoint"] = tuple(_vector(args["setpoint"]["symbols"], sc["setpoint"], file, "setpoint"))
    n_int = len(args["integrals"]["symbols"]) if "integrals" in args else 0
    start = sc.get("initial_keys", {}).get("integrals", "zero")
    if start not in ("zero", "surface"):
        raise ModelError(file, "initial.integrals", f"expected \"zero\" or \"surface\", got {start!r}")
    if start == "surface" and not n_int:
        raise ModelError(file, "initial.integrals", f"the law {law_name} has no integral states")
    gains = {}
    ctl_keys = dict(sc.get("controller_keys", {}))
    supervisor = ctl_keys.pop("supervisor", None)
    approach = ctl_keys.pop("approach", False)
    hybrid = None
    if supervisor is not None:
        hy = (law_b.data.get("controller") or {}).get("hybrid")
        if supervisor != "hybrid":
            raise ModelError(file, "controller.supervisor", f"unknown supervisor {supervisor!r} (known: hybrid)")
        surge = "surge_law"
        if not hy or "setpoint" not in args or surge not in law_b.functions:
            raise ModelError(file, "controller.supervisor", f"{sc['controller']} is not a hybrid setpoint law "
                                                            "(needs [hybrid] settings, a setpoint and surge_law)")
        z5s = (law_b.data["controller"].get("gains") or {}).get("z5_switch")
        if z5s is None:
            raise ModelError(file, "controller.supervisor", f"{sc['controller']} declares no z5_switch")
        if not isinstance(approach, bool):
            raise ModelError(file, "controller.approach", f"expected true or false, got {approach!r}")
        hybrid = {"settings": dict(hy), "z5_switch": float(z5s), "surge": law_b.function(surge),
                  "approach": approach}
    elif approach:
        raise ModelError(file, "controller.approach", "needs supervisor = \"hybrid\"")
    for k, v in ctl_keys.items():
        if k != "gains" or not isinstance(v, dict):
            raise ModelError(file, f"controller.{k}", "unknown key (known: gains, a table; supervisor; approach)")
        for g, val in v.items():
            if law_b.symbols.get(g, {}).get("kind") != "gain" or g not in law_b.param_names:
                known = [n for n in law_b.param_names if law_b.symbols.get(n, {}).get("kind") == "gain"]
                raise ModelError(file, f"controller.gains.{g}", f"not a gain of {sc['controller']} "
                                                                f"(gains: {', '.join(known)})")
            gains[g] = _num(val, file, f"controller.gains.{g}")
    noise, noise_seed = None, 0
    mk = dict(sc.get("measure_keys", {}))
    for k in mk:
        if k not in ("noise", "seed"):
            raise ModelError(file, f"measure.{k}", "unknown key (known: noise, seed)")
    if "noise" in mk:
        if not isinstance(mk["noise"], dict):
            raise ModelError(file, "measure.noise", "expected a table of standard deviations by state")
        sig = _vector(states, mk["noise"], file, "measure.noise", default=0.0)
        if np.any(sig < 0):
            raise ModelError(file, "measure.noise", "standard deviations must be >= 0")
        noise = sig
        seed = mk.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ModelError(file, "measure.seed", f"expected an integer >= 0, got {seed!r}")
        noise_seed = seed
    elif "seed" in mk:
        raise ModelError(file, "measure.seed", "needs measure.noise")
    # actuator limits: |u_i| <= <input>_max of the model (Section 3.3 experiments for the USV), applied to the
    # plant; the law's own bounds <input>_lim follow them (later equations see the applied input)
    saturate = sc["plant_keys"].get("saturate", False)
    if not isinstance(saturate, bool):
        raise ModelError(file, "plant.saturate", f"expected true or false, got {saturate!r}")
    limits = None
    if saturate:
        declared = plant_b.data.get("limits") or {}
        limits = []
        for n in plant_b.data["model"]["inputs"]:
            if f"{n}_max" not in declared:
                raise ModelError(file, "plant.saturate", f"the model declares no limit {n}_max for its input {n}")
            limits.append(float(declared[f"{n}_max"]))
            if f"{n}_lim" in law_b.param_names and f"{n}_lim" not in gains:
                gains[f"{n}_lim"] = limits[-1]
        limits = np.array(limits)
    law_params = law_b.param_vector(gains)
    snames = next(o["names"] for o in law.outputs if o["name"] == "surfaces")
    rep = dict(sc["report"])
    known = ("tolerance", "hold", "tracking_tolerance", "position_tolerance", "heading_tolerance")
    for k in rep:
        if k not in known:
            raise ModelError(file, f"report.{k}", f"unknown key (known: {', '.join(known)})")
    tol = _vector(snames, rep.get("tolerance", {}), file, "report.tolerance", default=0.01)
    sp_tol = None
    if "position_tolerance" in rep or "heading_tolerance" in rep:
        if "setpoint" not in args:
            raise ModelError(file, "report.position_tolerance", "needs a [setpoint]")
        sp_tol = (_num(rep.get("position_tolerance", math.inf), file, "report.position_tolerance", positive=True),
                  math.radians(_num(rep.get("heading_tolerance", math.inf) if rep.get("heading_tolerance") is not None
                                    else math.inf, file, "report.heading_tolerance", positive=True)))
        if "tolerance" not in rep:
            tol = np.full(len(snames), math.inf)     # a setpoint reached is judged on the pose alone
    hold = _num(rep.get("hold", 0.1 * sc["duration"]), file, "report.hold", positive=True)
    track_tol = None
    if "tracking_tolerance" in rep:
        if path is None:
            raise ModelError(file, "report.tracking_tolerance", "needs a [target] path")
        track_tol = _num(rep["tracking_tolerance"], file, "report.tracking_tolerance", positive=True)
    return {"plant_b": plant_b, "law_b": law_b, "rhs": rhs, "law": law, "law_name": law_name, "states": states,
            "angles": angles, "plant_params": pp, "pvec": pvec, "x0": x0, "fixed": fixed, "path": path,
            "follows": follows, "n_int": n_int, "gains": gains, "law_params": law_params, "hybrid": hybrid, "setpoint_tolerance": sp_tol, "limits": limits,
            "noise": noise, "noise_seed": noise_seed, "integrals_start": start, "surfaces": snames, "tol": tol,
            "hold": hold, "tracking_tolerance": track_tol, "inputs": plant_b.data["model"]["inputs"]}


def surface_integrals(call, law_fn, n_int: int, file) -> np.ndarray:
    """Integral states that put the law's surfaces at zero at the first sample.

    The surfaces are affine in the integral states (each integral enters its surface with a gain,
    e.g. (3.35), (3.44)); the map is read off the generated law (at I = 0 and unit I) and solved.
    ``call(I)`` evaluates the law's surfaces at integral states I."""
    s0 = np.asarray(call(np.zeros(n_int)), dtype=float)[:n_int]
    J = np.empty((n_int, n_int))
    for j in range(n_int):
        e = np.zeros(n_int)
        e[j] = 1.0
        J[:, j] = np.asarray(call(e), dtype=float)[:n_int] - s0
    try:
        I = np.linalg.solve(J, -s0)
    except np.linalg.LinAlgError:
        raise ModelError(file, "initial.integrals", "the surfaces do not depend on the integral states") from None
    check = np.asarray(call(I), dtype=float)[:n_int]
    if not np.all(np.abs(check) <= 1e-9 * (1 + np.abs(s0))):
        raise ModelError(file, "initial.integrals", "the surfaces are not affine in the integral states")
    return I


def run_scenario(sc: dict, progress=True) -> dict:
    file = sc["file"]
    P = prepare(sc)
    rhs, law, states, fixed, n_int = P["rhs"], P["law"], P["states"], P["fixed"], P["n_int"]
    pvec, x0, snames, tol, hold, path = P["pvec"], P["x0"], P["surfaces"], P["tol"], P["hold"], P["path"]
    plant_b = P["plant_b"]
    angles = P["angles"]
    if path is not None:
        fixed = dict(fixed, target=path(0.0))
    noise = NoiseStreams([P["noise_seed"]], P["noise"]) if P["noise"] is not None else None
    I0 = np.zeros(n_int)
    if P["integrals_start"] == "surface":
        st = tuple(x0 + noise.sample(0)[0]) if noise is not None else tuple(x0)
        I0 = surface_integrals(lambda I: law(**dict(fixed, state=st, integrals=tuple(I),
                                                    params=P["law_params"]))["surfaces"], law, n_int, file)

    H, sup, sp_tol = P["hybrid"], None, P["setpoint_tolerance"]
    if H is not None:
        sup = HybridSupervisor(H["settings"], H["z5_switch"], fixed["setpoint"], x0[None, :], H["approach"])
    target_sp = fixed.get("setpoint")
    HE = []
    dt = 1.0 / sc["rate"]
    nsteps = int(round(sc["duration"] * sc["rate"]))
    x = np.concatenate([x0, I0])
    T, X, U, S, status, E = [], [], [], [], [], []
    t0 = time.perf_counter()
    shown = -1
    for k in range(nsteps):
        t = k * dt
        if path is not None:
            fixed["target"] = tuple(path(t))
            pos = path.position(t)
            E.append(math.hypot(x[P["follows"][0]] - pos[0], x[P["follows"][1]] - pos[1]))
        meas = x[:len(states)] + noise.sample(k)[0] if noise is not None else x[:len(states)]
        call = dict(fixed, state=tuple(meas), params=P["law_params"])
        if n_int:
            call["integrals"] = tuple(x[len(states):])
        if sup is not None:
            call["setpoint"] = tuple(sup.update(meas[None, :])[0])
        if sp_tol is not None:
            E.append(math.hypot(x[0] - target_sp[0], x[1] - target_sp[1]))
            HE.append(abs(float(wrap(x[2] - target_sp[2]))))
        out = law(**call)
        if sup is not None and sup.surge_mode(np.asarray(out["pivot"], dtype=float)[None, :])[0]:
            out = H["surge"](**call)
        u = np.asarray(out["input"], dtype=float)
        if out["status"] == 2 or not np.all(np.isfinite(u)):
            raise SimulationError(f"{file}: the law returned non-finite input at t = {t:.2f} s "
                                  f"(state {np.round(x[:len(states)], 4).tolist()})")
        dint = np.asarray(out.get("integrands", ()), dtype=float)
        if P["limits"] is not None:
            if n_int:
                dint = dint * ~windup(u[None, :], np.asarray(out["surfaces"])[None, :], dint[None, :],
                                      P["limits"])[0]
            u = np.clip(u, -P["limits"], P["limits"])

        def f(_t, y):
            d = np.asarray(rhs.raw(tuple(y[:len(states)]), tuple(u), pvec)[0], dtype=float)
            return np.concatenate([d, dint]) if n_int else d
        sol = solve_ivp(f, (t, t + dt), x, rtol=1e-8, atol=1e-10)
        if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
            raise SimulationError(f"{file}: the plant integration failed at t = {t:.2f} s")
        T.append(t); X.append(x[:len(states)].copy()); U.append(u); S.append(np.asarray(out["surfaces"]))
        status.append(int(out["status"]))
        x = sol.y[:, -1]
        if progress and sys.stderr.isatty():
            pct = int(100 * (k + 1) / nsteps)
            if pct != shown and pct % 10 == 0:
                print(f"\rnhgen simulate: {sc['name']}: {pct}%", end="", file=sys.stderr)
                shown = pct
    if progress and sys.stderr.isatty():
        print(file=sys.stderr)
    T, X, U, S = np.array(T), np.array(X), np.array(U), np.array(S)
    last = T >= T[-1] - hold
    inside = np.all(np.abs(S) <= tol, axis=1)
    if path is not None and P["tracking_tolerance"] is not None:
        inside &= np.asarray(E) <= P["tracking_tolerance"]
    if sp_tol is not None:
        inside &= (np.asarray(E) <= sp_tol[0]) & (np.asarray(HE) <= sp_tol[1])
    converged = bool(np.all(inside[last]))
    reach = None
    for i in range(len(T)):
        if inside[i:].all():
            reach = float(T[i])
            break
    return {
        "scenario": sc["name"], "file": str(file), "model": sc["model"], "controller": sc["controller"],
        "duration_s": sc["duration"], "rate_hz": sc["rate"], "steps": nsteps, "mismatch": sc["mismatch"],
        "plant_parameters": dict(P["plant_params"]), "converged": converged, "reach_time_s": reach,
        "final_state": {n: float(v) for n, v in zip(states, X[-1])},
        "final_surfaces": {n: float(v) for n, v in zip(snames, S[-1])},
        "max_abs_input": {n: float(v) for n, v in zip(plant_b.data["model"]["inputs"], np.max(np.abs(U), axis=0))},
        "singular_steps": int(sum(1 for s in status if s == 1)),
        "wall_time_s": time.perf_counter() - t0,
        **({} if path is None else {"tracking_error_final_m": float(E[-1]),
                                    "tracking_error_max_hold_m": float(np.max(np.asarray(E)[last]))}),
        **({} if sp_tol is None else {"position_error_final_m": float(E[-1]),
                                      "position_error_max_hold_m": float(np.max(np.asarray(E)[last])),
                                      "heading_error_final_deg": math.degrees(HE[-1])}),
        **({} if sup is None else {"retriggers": int(sup.retriggers[0]), "approach_legs": int(sup.legs[0])}),
        "_series": {"t": T, "x": X, "u": U, "s": S, "states": states, "inputs": plant_b.data["model"]["inputs"],
                    "surfaces": snames, "tol": tol, "angles": angles,
                    "units": {n: plant_b.symbols.get(n, {}).get("unit", "") for n in
                              [*states, *plant_b.data["model"]["inputs"]]}},
    }


def plot_scenario(res: dict, path) -> None:
    s = res["_series"]
    t = s["t"]
    fig, axes = new_figure(3, 1, figsize=(8, 9), sharex=True)
    axes = axes[:, 0]
    for i, n in enumerate(s["states"]):
        unit = s["units"].get(n, "")
        axes[0].plot(t, s["x"][:, i], label=f"{n} ({unit})" if unit else n)
    axes[0].set_ylabel("state (units in legend)")
    axes[0].set_title(f"{res['scenario']}: {'converged' if res['converged'] else 'not converged'}, reach time "
                      + (f"{res['reach_time_s']:.2f} s" if res["reach_time_s"] is not None else "not reached"))
    for i, n in enumerate(s["inputs"]):
        unit = s["units"].get(n, "")
        axes[1].step(t, s["u"][:, i], where="post", label=f"{n} ({unit})" if unit else n)
    axes[1].set_ylabel("input (units in legend)")
    for i, n in enumerate(s["surfaces"]):
        line, = axes[2].plot(t, s["s"][:, i], label=n)
        if math.isfinite(s["tol"][i]):      # a setpoint judged on the pose alone has no surface tolerance
            axes[2].axhline(s["tol"][i], color=line.get_color(), ls=":", label=f"|{n}| tolerance")
            axes[2].axhline(-s["tol"][i], color=line.get_color(), ls=":")
    axes[2].set_ylabel("surface value (surface units)")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(loc="best", fontsize="small")
        ax.grid(True, alpha=0.3)
    save_figure(fig, path, dpi=100)


def cmd_scenario(args) -> int:
    check_output_paths(args)
    sc = load_scenario(args.file)
    res = run_scenario(sc, progress=not args.quiet)
    public = {k: v for k, v in res.items() if not k.startswith("_")}
    if args.json:
        write_json_result(args.json, public)
    if args.plot:
        plot_scenario(res, args.plot)
    reach = f"{res['reach_time_s']:.2f} s" if res["reach_time_s"] is not None else "not reached"
    print(f"{res['scenario']}: {'converged' if res['converged'] else 'NOT converged'}; reach time {reach}; "
          "final surfaces " + ", ".join(f"{k} = {v:.3g}" for k, v in res["final_surfaces"].items()))
    return exit_code(res["converged"])


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("scenario", help="run a scenario file (any model and controller; "
                                               "also `nhgen simulate FILE.toml`)")
    p.add_argument("file", metavar="FILE", help="scenario TOML file")
    add_output_arguments(p)
    p.set_defaults(func=cmd_scenario)
