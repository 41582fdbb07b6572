"""Light loaders for run-time settings files, without SymPy.

The simulator reads three kinds of small declarative files at start-up.  None
of them holds an equation, so none needs SymPy: they are read with
:mod:`tomllib` and checked here, and every problem is a
:class:`~nhgen.errors.ModelError` naming the file and the key.

* :func:`load_trajectory` -- ``<trajectories>/<name>.toml`` (Chapter 2 scenario
  declarations: ellipse, target, obstacles, ramp, durations);
* :func:`load_kanayama` -- ``<controllers>/kanayama.toml`` (gains and period of
  the Kanayama law (2.6));
* :func:`controller_file_settings` -- the ``[gains]`` intervals and ``[hybrid]``
  tables of a sliding-mode controller file, for what a bundle manifest does not
  (yet) carry.

A value may be a number or a constant expression such as ``"30*pi/180"``;
:func:`constant` evaluates it with a small AST walker (numbers, ``+ - * / **``,
``pi``, ``E`` and a few elementary functions), bounded in length, depth and
magnitude like the model parser.
"""
from __future__ import annotations

import ast
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from ..errors import ArgumentError, ModelError

__all__ = ["read_toml", "constant", "TrajectorySpec", "load_trajectory", "KanayamaGains", "load_kanayama",
           "kanayama_file", "parse_interval", "controller_file_settings", "MAX_LENGTH", "MAX_DEPTH"]

MAX_LENGTH = 1000          # characters of one constant expression
MAX_DEPTH = 50             # nesting of one constant expression
MAX_MAGNITUDE = 1e300      # |value| of any intermediate result

_FUNCS = {"sin": math.sin, "cos": math.cos, "tan": math.tan, "atan": math.atan, "atan2": math.atan2,
          "asin": math.asin, "acos": math.acos, "sqrt": math.sqrt, "exp": math.exp, "log": math.log,
          "abs": abs, "Abs": abs}
_CONSTS = {"pi": math.pi, "E": math.e}
_BIN = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
        ast.Div: lambda a, b: a / b, ast.Pow: lambda a, b: a ** b}


def read_toml(path: Path) -> dict:
    """A TOML file as a dict; a missing, unreadable or malformed file is one ``ModelError``."""
    path = Path(path)
    try:
        if path.exists() and not path.is_file():
            raise ModelError(path, None, "not a regular file")
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ModelError(path, None, "no such file") from None
    except IsADirectoryError:
        raise ModelError(path, None, "is a directory") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(path, None, f"TOML syntax error: {exc}") from None
    except UnicodeDecodeError:
        raise ModelError(path, None, "not UTF-8 text") from None
    except PermissionError:
        raise ModelError(path, None, "cannot be read (permission denied)") from None
    if not data:
        raise ModelError(path, None, "empty file")
    return data


def constant(value, path, key) -> float:
    """A finite real number from a TOML number or a constant expression string."""
    if isinstance(value, bool):
        raise ModelError(path, key, "expected a number, got a boolean")
    if isinstance(value, (int, float)):
        v = float(value)
    elif isinstance(value, str):
        if len(value) > MAX_LENGTH:
            raise ModelError(path, key, f"expression longer than {MAX_LENGTH} characters")
        if "^" in value:
            raise ModelError(path, key, "'^' is not a power here; write '**'")
        try:
            tree = ast.parse(value.strip(), mode="eval")
        except SyntaxError:
            raise ModelError(path, key, f"not a constant expression: {value!r}") from None
        try:
            v = float(_eval(tree.body, 0, path, key))
        except (OverflowError, ZeroDivisionError, ValueError, TypeError) as exc:
            raise ModelError(path, key, f"cannot evaluate {value!r}: {exc}") from None
    else:
        raise ModelError(path, key, f"expected a number, got {type(value).__name__}")
    if isinstance(v, complex) or not math.isfinite(v):
        raise ModelError(path, key, f"must be a finite real number, got {value!r}")
    return v


def _eval(node, depth, path, key):
    if depth > MAX_DEPTH:
        raise ModelError(path, key, f"expression nested deeper than {MAX_DEPTH}")
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        out = node.value
    elif isinstance(node, ast.Name):
        if node.id not in _CONSTS:
            raise ModelError(path, key, f"unknown name {node.id!r} in a constant (known: {', '.join(_CONSTS)})")
        out = _CONSTS[node.id]
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _eval(node.operand, depth + 1, path, key)
        out = -v if isinstance(node.op, ast.USub) else v
    elif isinstance(node, ast.BinOp) and type(node.op) in _BIN:
        a, b = _eval(node.left, depth + 1, path, key), _eval(node.right, depth + 1, path, key)
        if isinstance(node.op, ast.Pow) and abs(b) > 64:
            raise ModelError(path, key, "exponent larger than 64 in a constant")
        out = _BIN[type(node.op)](float(a), float(b))
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _FUNCS \
            and not node.keywords:
        out = _FUNCS[node.func.id](*[float(_eval(a, depth + 1, path, key)) for a in node.args])
    else:
        raise ModelError(path, key, f"not a constant expression (only numbers, + - * / **, pi, E and "
                                    f"{', '.join(sorted(_FUNCS))})")
    if isinstance(out, complex) or not math.isfinite(out) or abs(out) > MAX_MAGNITUDE:
        raise ModelError(path, key, "constant expression is not a finite real number")
    return out


def _check_keys(table, allowed, path, where):
    for k in table:
        if k not in allowed:
            raise ModelError(path, f"{where}.{k}" if where else k,
                             f"unknown key (allowed: {', '.join(sorted(allowed))})")


# --------------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class TrajectorySpec:
    """A parsed ``<trajectories>/*.toml`` file: numbers only, validated."""

    name: str
    path: Path
    kind: str
    values: Mapping[str, object]     # section.key -> float, bool or list of floats
    raw: Mapping[str, object] = field(repr=False, default_factory=dict)

    def get(self, key, default=None):
        return self.values.get(key, default)

    def __getitem__(self, key):
        if key not in self.values:
            raise ModelError(self.path, key, "missing")
        return self.values[key]


#: key -> check; "pos" strictly positive, "nonneg", "dir" = +-1, "frac" in (0, 1), "any"
TRAJECTORY_KEYS = {
    "ellipse.a": "pos", "ellipse.b": "pos", "ellipse.phi": "any", "ellipse.direction": "dir",
    "ellipse.centre": "vec2", "ellipse.centre_velocity": "vec2", "ellipse.phi_rate": "any",
    "rate.Omega": "pos", "gains.k1": "pos", "gains.k2": "pos", "gains.k": "pos",
    "ramp.period": "pos", "ramp.floor": "frac",
    "coordination.kappa": "frac", "coordination.robots": "points",
    "target.position": "vec2", "target.velocity": "vec2", "target.tolerance": "pos",
    "scenario.duration": "pos", "scenario.start": "vec2", "scenario.heading": "any",
    "avoidance.margin": "nonneg", "avoidance.speed": "pos", "avoidance.restart_ramp": "bool",
    "obstacles.centres": "points", "obstacles.radii": "posvec", "obstacles.velocities": "points",
    "orbit.centre": "vec2", "orbit.radius": "pos", "orbit.obstacles": "points",
    "orbit.obstacle_radius": "pos", "slip.radius": "pos", "slip.Omega": "pos",
}
_SECTIONS = {k.split(".")[0] for k in TRAJECTORY_KEYS} | {"trajectory"}
_META = {"name", "kind", "source", "description"}
TRAJECTORY_KINDS = ("avoidance", "coordination", "limit_cycle", "target_tracking", "tracking_demo")
MAX_POINTS = 1000           # robots, obstacles or orbit obstacles in one file


def _check(kind, value, path, key):
    if kind == "bool":
        if not isinstance(value, bool):
            raise ModelError(path, key, "expected true or false")
        return value
    if kind in ("vec2", "posvec", "points"):
        if not isinstance(value, list):
            raise ModelError(path, key, "expected a list")
        if len(value) > MAX_POINTS:
            raise ModelError(path, key, f"more than {MAX_POINTS} entries")
        if kind == "vec2":
            if len(value) != 2:
                raise ModelError(path, key, "expected [x, y]")
            return [constant(v, path, key) for v in value]
        if kind == "posvec":
            out = [constant(v, path, key) for v in value]
            for v in out:
                if v <= 0:
                    raise ModelError(path, key, f"must be positive, got {v}")
            return out
        pts = []
        for p in value:
            if not isinstance(p, list) or len(p) != 2:
                raise ModelError(path, key, "expected a list of [x, y] points")
            pts.append([constant(v, path, key) for v in p])
        return pts
    v = constant(value, path, key)
    if kind == "pos" and not v > 0:
        raise ModelError(path, key, f"must be positive, got {v}")
    if kind == "nonneg" and v < 0:
        raise ModelError(path, key, f"must be >= 0, got {v}")
    if kind == "dir" and v not in (1.0, -1.0):
        raise ModelError(path, key, f"must be +1 (counter-clockwise) or -1 (clockwise), got {v}")
    if kind == "frac" and not 0 < v < 1:
        raise ModelError(path, key, f"must lie in (0, 1), got {v}")
    return v


def _project():
    from .. import project
    return project.current()


def load_trajectory(name_or_path: str | Path) -> TrajectorySpec:
    """Load and validate ``<trajectories>/<name>.toml`` (a name) or a file (a path)."""
    s = str(name_or_path)
    path = Path(s)
    if not (s.endswith(".toml") or "/" in s):
        folder = _project().trajectories
        path = folder / f"{s}.toml"
        if not path.exists():
            known = ", ".join(sorted(p.stem for p in folder.glob("*.toml"))) or "none"
            raise ArgumentError("--trajectory", f"unknown trajectory {s!r} (known: {known})")
    data = read_toml(path)
    meta = data.get("trajectory")
    if not isinstance(meta, dict):
        raise ModelError(path, "trajectory", "missing section [trajectory] with name and kind")
    _check_keys(meta, _META, path, "trajectory")
    kind = meta.get("kind")
    if kind not in TRAJECTORY_KINDS:
        raise ModelError(path, "trajectory.kind", f"expected one of {', '.join(TRAJECTORY_KINDS)}, got {kind!r}")
    values: dict[str, object] = {}
    for sec, table in data.items():
        if sec not in _SECTIONS:
            raise ModelError(path, sec, f"unknown section (allowed: {', '.join(sorted(_SECTIONS))})")
        if sec == "trajectory":
            continue
        if not isinstance(table, dict):
            raise ModelError(path, sec, "expected a table")
        for k, v in table.items():
            key = f"{sec}.{k}"
            if key not in TRAJECTORY_KEYS:
                allowed = sorted(x.split(".", 1)[1] for x in TRAJECTORY_KEYS if x.startswith(sec + "."))
                raise ModelError(path, key, f"unknown key (allowed: {', '.join(allowed)})")
            values[key] = _check(TRAJECTORY_KEYS[key], v, path, key)
    if "obstacles.centres" in values:
        n = len(values["obstacles.centres"])
        for k in ("obstacles.radii", "obstacles.velocities"):
            if k in values and len(values[k]) != n:
                raise ModelError(path, k, f"expected {n} entries (one per obstacle), got {len(values[k])}")
    return TrajectorySpec(str(meta.get("name") or path.stem), path, kind, values, data)


# --------------------------------------------------------------------------- Kanayama gains
@dataclass(frozen=True)
class KanayamaGains:
    """Gains of the Kanayama law (2.6) and the control period."""

    kx: float
    ky: float
    ktheta: float
    period: float
    path: Path


def kanayama_file() -> Path:
    """The project's Kanayama gains file, ``<controllers>/kanayama.toml``."""
    return _project().controllers / "kanayama.toml"


def load_kanayama(path: str | Path | None = None) -> KanayamaGains:
    """Read a Kanayama gains file; every gain and the period must be positive and finite."""
    path = Path(path) if path is not None else kanayama_file()
    data = read_toml(path)
    _check_keys(data, {"controller", "gains", "sampling"}, path, "")
    vals = {}
    for sec, keys in (("gains", ("kx", "ky", "ktheta")), ("sampling", ("period",))):
        table = data.get(sec)
        if not isinstance(table, dict):
            raise ModelError(path, sec, "missing section")
        _check_keys(table, set(keys), path, sec)
        for k in keys:
            key = f"{sec}.{k}"
            spec = table.get(k)
            if spec is None:
                raise ModelError(path, key, "missing")
            raw = spec.get("value") if isinstance(spec, dict) else spec
            if raw is None:
                raise ModelError(path, f"{key}.value", "missing")
            v = constant(raw, path, key)
            if not v > 0:
                raise ModelError(path, key, f"must be positive, got {v}")
            vals[k] = v
    return KanayamaGains(vals["kx"], vals["ky"], vals["ktheta"], vals["period"], path)


# --------------------------------------------------------------------------- controller files
_INTERVAL = re.compile(r"^\s*([\[(])\s*([^,]+?)\s*,\s*([^,]+?)\s*([\])])\s*$")


def parse_interval(text, path, key) -> tuple[float, float, bool, bool]:
    """``"(0, 1)"``, ``"[0, inf)"`` -> ``(lo, hi, lo_closed, hi_closed)``."""
    m = _INTERVAL.match(str(text))
    if not m:
        raise ModelError(path, key, f"malformed interval {text!r}; write e.g. \"(0, 1)\" or \"[0, inf)\"")
    try:
        lo, hi = (float(v) for v in (m.group(2), m.group(3)))
    except ValueError:
        raise ModelError(path, key, f"malformed interval bounds in {text!r}") from None
    return lo, hi, m.group(1) == "[", m.group(4) == "]"


def controller_file_settings(model: str, name: str) -> tuple[Path, dict, dict]:
    """``(file, {gain: interval}, hybrid)`` of the controller file ``[controller] name = <name>``
    for ``model`` in the project's controllers folder (raw TOML values of ``[hybrid]``)."""
    folder = _project().controllers
    for path in sorted(folder.glob("*.toml")):
        data = read_toml(path)
        ctl = data.get("controller")
        if not isinstance(ctl, dict) or ctl.get("name") != name or ctl.get("model") != model:
            continue
        gains = data.get("gains") or {}
        intervals = {}
        for g, spec in gains.items():
            if isinstance(spec, dict) and "interval" in spec:
                intervals[g] = parse_interval(spec["interval"], path, f"gains.{g}.interval")
        hybrid = data.get("hybrid") or {}
        if not isinstance(hybrid, dict):
            raise ModelError(path, "hybrid", "expected a table")
        return path, intervals, hybrid
    raise ArgumentError("--gain", f"no controller file for {model}/{name} in {folder}")
