"""Load and validate declarative vehicle models (``models/*.toml``).

The format is documented in ``docs/models.md``.  Loading never executes model
text: TOML is read with :mod:`tomllib` and expressions go through
:func:`nhgen.model.expr.parse_expr`.  Every problem is a :class:`ModelError`
naming the file and the key.
"""
from __future__ import annotations

import keyword
import math
import os
import stat
import tomllib
import unicodedata
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import sympy as sp

from .. import project as _project
from ..errors import ModelError
from .expr import CONSTANTS, FUNCTIONS, MAX_MAGNITUDE, parse_expr

TOP_KEYS = {"model", "states", "inputs", "parameters", "limits", "definitions", "equations",
            "variants", "transforms", "actuators", "checks",
            "camera"}   # [camera.leds]: read and validated by nhgen.model.leds
MODEL_KEYS = {"name", "title", "source", "description", "default_variant"}
VAR_KEYS = {"unit", "description", "range", "angle"}
PARAM_KEYS = {"value", "uncertainty", "unit", "source", "description", "positive"}
VARIANT_KEYS = {"description", "definitions", "parameters"}
TRANSFORM_KEYS = {"description", "variant", "reference", "new_inputs", "coordinates", "inverse",
                  "abbreviations", "equations"}
ACTUATOR_KEYS = {"description", "inputs", "map", "limits", "thrust_table"}
THRUST_TABLE_KEYS = {"description", "pwm", "thrust", "unit"}
CHECK_KEYS = {"system", "bracket_depth", "equilibrium", "expect_rank", "expect_brockett",
              "expect_accessible", "expect_strongly_accessible", "expect_rank_drop", "expect_growth"}
#: largest bracket depth of ``nhgen check`` (the search stops at full rank long before)
MAX_BRACKET_DEPTH = 12

# Declared limits on a model file (docs/models.md, "Limits and bad input").
#: size of a model, controller or trajectory file, in bytes
MAX_FILE_BYTES = 1_000_000
#: states of a model: the Lie-bracket and Groebner steps grow steeply with it
MAX_STATES = 16
#: inputs of a model
MAX_INPUTS = 16


@dataclass(frozen=True)
class Variable:
    """A state or an input."""

    name: str
    symbol: sp.Symbol
    unit: str = ""
    description: str = ""
    range: tuple[float, float] | None = None
    angle: bool = False


@dataclass(frozen=True)
class Parameter:
    """A physical parameter: nominal value, uncertainty bound, unit and source."""

    name: str
    symbol: sp.Symbol
    value: float
    uncertainty: float = 0.0
    unit: str = ""
    source: str = ""
    description: str = ""
    positive: bool = False


@dataclass(frozen=True)
class Transform:
    """A declared change of coordinates and inputs (e.g. the PFL of (3.9)-(3.17))."""

    name: str
    description: str
    variant: str | None
    reference: tuple[Variable, ...]          # setpoint symbols (xs, ys, psis)
    new_inputs: tuple[tuple[Variable, sp.Symbol], ...]   # (u_i, state whose derivative it is)
    coordinates: tuple[tuple[Variable, sp.Expr], ...]    # (z_i, expression in states)
    inverse: tuple[tuple[sp.Symbol, sp.Expr], ...]       # optional: state = expr(z)
    abbreviations: tuple[tuple[Parameter, sp.Expr], ...] # derived parameters, e.g. mr = m11/m22
    key: str = ""


@dataclass(frozen=True)
class Model:
    name: str
    path: Path
    title: str
    source: str
    states: tuple[Variable, ...]
    inputs: tuple[Variable, ...]
    parameters: Mapping[str, Parameter]
    limits: Mapping[str, Parameter]
    definitions: Mapping[str, sp.Expr]        # after substitution, in the current variant
    equations: Mapping[str, sp.Expr]          # state name -> time derivative (fully substituted)
    variants: Mapping[str, Mapping[str, Any]]
    variant: str | None
    transforms: Mapping[str, Transform]
    actuators: Mapping[str, Any]
    checks: Mapping[str, Any]
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)

    # -- convenience --------------------------------------------------------
    @property
    def x(self) -> sp.Matrix:
        return sp.Matrix([s.symbol for s in self.states])

    @property
    def u(self) -> sp.Matrix:
        return sp.Matrix([s.symbol for s in self.inputs])

    @property
    def rhs(self) -> sp.Matrix:
        """xdot = rhs(x, u) as a column, in state order."""
        return sp.Matrix([self.equations[s.name] for s in self.states])

    @property
    def parameter_symbols(self) -> tuple[sp.Symbol, ...]:
        return tuple(p.symbol for p in self.parameters.values())

    def nominal(self) -> dict[sp.Symbol, float]:
        return {p.symbol: p.value for p in self.parameters.values()}

    def symbol(self, name: str) -> sp.Symbol:
        for v in (*self.states, *self.inputs):
            if v.name == name:
                return v.symbol
        if name in self.parameters:
            return self.parameters[name].symbol
        raise KeyError(name)

    def with_variant(self, variant: str | None) -> "Model":
        """The same model with another variant's definitions (e.g. linear drag)."""
        if variant == self.variant:
            return self
        return _load(self.path, self.raw, variant)


def _symbol(name: str, real=True, positive=False) -> sp.Symbol:
    return sp.Symbol(name, real=real, positive=positive or None)


def check_keys(table, allowed, file, prefix):
    """Reject keys of ``table`` outside ``allowed``; errors name the file and ``prefix.key``."""
    if not isinstance(table, dict):
        raise ModelError(file, prefix, f"expected a table, got {type(table).__name__}")
    for k in table:
        if k not in allowed:
            raise ModelError(file, f"{prefix}.{k}" if prefix else k,
                             f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _string(value, file, key, required=False):
    if value is None:
        if required:
            raise ModelError(file, key, "missing")
        return ""
    if not isinstance(value, str):
        raise ModelError(file, key, f"expected a string, got {type(value).__name__}")
    return value


def _real(value, file, key):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ModelError(file, key, f"expected a number, got {type(value).__name__} {value!r}")
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:   # before float(): 10**400 overflows it
        shown = value if abs(value) < 10 ** 40 else f"of about 1e{int(math.log10(abs(value)))}"
        raise ModelError(file, key, f"magnitude {shown} is above the limit {MAX_MAGNITUDE:g}")
    if not math.isfinite(value):
        raise ModelError(file, key, f"must be finite, got {value!r}")
    if abs(value) > MAX_MAGNITUDE:
        raise ModelError(file, key, f"magnitude {value!r} is above the limit {MAX_MAGNITUDE:g}")
    return float(value)


def _range(value, file, key):
    if value is None:
        return None
    if not isinstance(value, list) or len(value) != 2:
        raise ModelError(file, key, "expected [low, high]")
    lo, hi = (_real(v, file, key) for v in value)
    if not lo < hi:
        raise ModelError(file, key, f"empty range [{lo}, {hi}]: low must be below high")
    return (lo, hi)


_RESERVED = set(FUNCTIONS) | set(CONSTANTS)


def check_name(name, file, key) -> str:
    """A declared name: an identifier that is no Python keyword and that NFKC leaves as it is."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ModelError(file, key, f"{name!r} is not a valid name")
    if keyword.iskeyword(name):
        raise ModelError(file, key, f"{name!r} is a Python keyword and cannot be a name")
    folded = unicodedata.normalize("NFKC", name)
    if folded != name:
        # Python reads identifiers in NFKC form: an expression would see {folded!r}.
        raise ModelError(file, key, f"{name!r} changes under Unicode NFKC normalisation "
                                    f"(to {folded!r}); write it as {folded!r}")
    return name


def _claim(name, file, key, taken: dict):
    check_name(name, file, key)
    if name in _RESERVED:
        raise ModelError(file, key, f"name {name!r} is reserved (a function or constant)")
    if name in taken:
        raise ModelError(file, key, f"duplicate name {name!r} (already declared at {taken[name]})")
    taken[name] = key


def _variables(table, file, section, taken, required=True):
    if table is None:
        if required:
            raise ModelError(file, section, "missing section: a model needs at least one entry")
        return ()
    if not isinstance(table, dict):
        raise ModelError(file, section, "expected a table")
    if required and not table:
        raise ModelError(file, section, "is empty: a model needs at least one entry")
    limit = {"states": MAX_STATES, "inputs": MAX_INPUTS}.get(section)
    if limit is not None and len(table) > limit:
        raise ModelError(file, section, f"{len(table)} entries, above the limit of {limit} "
                                        f"(nhgen.model.load.MAX_{section.upper()})")
    out = []
    for name, spec in table.items():
        key = f"{section}.{name}"
        _claim(name, file, key, taken)
        spec = {} if spec is None else spec
        check_keys(spec, VAR_KEYS, file, key)
        angle = spec.get("angle", False)
        if not isinstance(angle, bool):
            raise ModelError(file, f"{key}.angle", "expected true or false")
        out.append(Variable(name, _symbol(name), _string(spec.get("unit"), file, f"{key}.unit"),
                            _string(spec.get("description"), file, f"{key}.description"),
                            _range(spec.get("range"), file, f"{key}.range"), angle))
    return tuple(out)


def _parameters(table, file, section, taken):
    out = {}
    if table is None:
        return out
    if not isinstance(table, dict):
        raise ModelError(file, section, "expected a table")
    for name, spec in table.items():
        key = f"{section}.{name}"
        _claim(name, file, key, taken)
        if isinstance(spec, (int, float)) and not isinstance(spec, bool):
            spec = {"value": spec}
        check_keys(spec, PARAM_KEYS, file, key)
        if "value" not in spec:
            raise ModelError(file, f"{key}.value", "missing nominal value")
        value = _real(spec["value"], file, f"{key}.value")
        unc = _real(spec.get("uncertainty", 0.0), file, f"{key}.uncertainty")
        positive = spec.get("positive", False)
        if not isinstance(positive, bool):
            raise ModelError(file, f"{key}.positive", "expected true or false")
        if positive and value <= 0:
            raise ModelError(file, f"{key}.value", f"must be positive, got {value}")
        if unc < 0:
            raise ModelError(file, f"{key}.uncertainty", f"must be >= 0, got {unc}")
        if unc > abs(value):
            raise ModelError(file, f"{key}.uncertainty",
                             f"uncertainty {unc} is larger than the nominal value {value}")
        out[name] = Parameter(name, _symbol(name, positive=positive), value, unc,
                              _string(spec.get("unit"), file, f"{key}.unit"),
                              _string(spec.get("source"), file, f"{key}.source"),
                              _string(spec.get("description"), file, f"{key}.description"),
                              positive)
    return out


def _definitions(table, file, key, names, taken=None):
    """Parse ordered definitions; each may use the ones before it."""
    out = {}
    if table is None:
        return out
    if not isinstance(table, dict):
        raise ModelError(file, key, "expected a table of name = \"expression\"")
    scope = dict(names)
    for name, text in table.items():
        k = f"{key}.{name}"
        if taken is not None:
            _claim(name, file, k, taken)
        expr = parse_expr(text, scope, file, k)
        out[name] = expr
        scope[name] = expr
    return out


def _read_regular(path: Path) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most MAX_FILE_BYTES.

    It is opened non-blocking and checked with ``fstat`` on the open descriptor, so a
    FIFO or a device is refused without waiting on it.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise ModelError(path, None, "no such file") from None
    except OSError as exc:
        raise ModelError(path, None, f"cannot open: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ModelError(path, None, "is a directory, not a model file")
        if not stat.S_ISREG(st.st_mode):
            raise ModelError(path, None, "is not a regular file (a FIFO, socket or device); "
                                         "only regular files are read")
        if st.st_size > MAX_FILE_BYTES:
            raise ModelError(path, None, f"{st.st_size} bytes, above the limit of {MAX_FILE_BYTES}")
        chunks, size = [], 0
        while True:
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                break
            size += len(chunk)
            if size > MAX_FILE_BYTES:     # grew while being read
                raise ModelError(path, None, f"more than {MAX_FILE_BYTES} bytes")
            chunks.append(chunk)
        return b"".join(chunks)
    except OSError as exc:
        raise ModelError(path, None, f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def read_toml(path: Path) -> dict:
    """Read a TOML file; syntax errors name the file and line."""
    raw = _read_regular(Path(path))
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(path, None, f"TOML syntax error: {exc}") from None
    except UnicodeDecodeError:
        raise ModelError(path, None, "not UTF-8 text") from None
    except RecursionError:
        raise ModelError(path, None, "TOML nested too deeply to read") from None
    except ValueError as exc:      # e.g. an integer of more than 4300 digits
        raise ModelError(path, None, f"TOML value cannot be read: {exc}") from None
    if not data:
        raise ModelError(path, None, "empty model file")
    return data


def resolve_model_path(name_or_path: str | Path, argument="MODEL") -> Path:
    """A model name (``usv``) resolves to ``models/usv.toml``; a path is taken as is."""
    s = str(name_or_path)
    p = Path(s)
    if s.endswith(".toml") or "/" in s or p.exists() and p.is_file():
        if not p.exists():
            raise ModelError(p, None, "no such model file")
        return p
    models_dir = _project.current().models
    candidate = models_dir / f"{s}.toml"
    if not models_dir.is_dir():
        from ..errors import ArgumentError
        raise ArgumentError(argument, f"no models directory at {models_dir} (paths.models in "
                                      f"{_project.current().file})")
    if not candidate.exists():
        known = ", ".join(available_models()) or "none"
        from ..errors import ArgumentError
        raise ArgumentError(argument, f"unknown model {s!r} (known: {known})")
    return candidate


def available_models() -> list[str]:
    return sorted(p.stem for p in _project.current().models.glob("*.toml"))


def load_model(name_or_path: str | Path, variant: str | None = "default") -> Model:
    """Load, parse and validate a model; ``variant="default"`` uses ``model.default_variant``."""
    path = resolve_model_path(name_or_path)
    return _load(path, read_toml(path), variant)


def _load(path: Path, data: dict, variant: str | None) -> Model:
    file = path
    check_keys(data, TOP_KEYS, file, "")
    meta = data.get("model")
    if meta is None:
        raise ModelError(file, "model", "missing section [model] with at least 'name'")
    check_keys(meta, MODEL_KEYS, file, "model")
    name = check_name(_string(meta.get("name"), file, "model.name", required=True), file, "model.name")
    taken: dict[str, str] = {}
    states = _variables(data.get("states"), file, "states", taken)
    inputs = _variables(data.get("inputs"), file, "inputs", taken, required=False)
    params = _parameters(data.get("parameters"), file, "parameters", taken)
    limits = _parameters(data.get("limits"), file, "limits", taken)
    names = {v.name: v.symbol for v in (*states, *inputs)}
    names.update({p.name: p.symbol for p in (*params.values(), *limits.values())})

    variants = data.get("variants", {})
    if not isinstance(variants, dict):
        raise ModelError(file, "variants", "expected a table of variants")
    for vname, vspec in variants.items():
        check_keys(vspec, VARIANT_KEYS, file, f"variants.{vname}")
    if variant == "default":
        variant = meta.get("default_variant")
        if variant is not None:
            variant = _string(variant, file, "model.default_variant")
    if variant is not None and variant not in variants:
        raise ModelError(file, "model.default_variant" if variant == meta.get("default_variant") else "variant",
                         f"unknown variant {variant!r} (declared: {', '.join(sorted(variants)) or 'none'})")

    # Definitions, with the variant's overrides in place (same order, same names).
    defs_table = data.get("definitions", {})
    if not isinstance(defs_table, dict):
        raise ModelError(file, "definitions", "expected a table of name = \"expression\"")
    defs_table = dict(defs_table)
    if variant is not None:
        over = variants[variant].get("definitions", {})
        if not isinstance(over, dict):
            raise ModelError(file, f"variants.{variant}.definitions", "expected a table")
        for k in over:
            if k not in defs_table:
                raise ModelError(file, f"variants.{variant}.definitions.{k}",
                                 "overrides a definition that is not declared in [definitions]")
        defs_table.update(over)
    definitions = _definitions(defs_table, file, "definitions", names, taken)
    scope = {**names, **definitions}

    eq_table = data.get("equations")
    if eq_table is None:
        raise ModelError(file, "equations", "missing section: one equation per state")
    if not isinstance(eq_table, dict):
        raise ModelError(file, "equations", "expected a table of state = \"time derivative\"")
    state_names = [s.name for s in states]
    for k in eq_table:
        if k not in state_names:
            raise ModelError(file, f"equations.{k}", f"not a declared state (states: {', '.join(state_names)})")
    equations = {}
    for s in states:
        if s.name not in eq_table:
            raise ModelError(file, f"equations.{s.name}", "missing: every state needs an equation")
        equations[s.name] = parse_expr(eq_table[s.name], scope, file, f"equations.{s.name}")
    used = set().union(*(e.free_symbols for e in equations.values()))
    for i in inputs:
        if i.symbol not in used:
            raise ModelError(file, f"inputs.{i.name}", "appears in no equation: an input must act "
                                                        "on the dynamics (remove it or use it)")

    transforms = {}
    tr_table = data.get("transforms", {})
    if not isinstance(tr_table, dict):
        raise ModelError(file, "transforms", "expected a table")
    for tname, tspec in tr_table.items():
        transforms[tname] = _transform(tname, tspec, file, states, inputs, params, names, variants, taken)

    actuators = data.get("actuators", {})
    if actuators:
        check_keys(actuators, ACTUATOR_KEYS, file, "actuators")
        act_inputs = actuators.get("inputs", [])
        if not isinstance(act_inputs, list) or not all(isinstance(a, str) for a in act_inputs):
            raise ModelError(file, "actuators.inputs", "expected a list of names")
        act_taken = dict(taken)
        act_names = dict(names)
        for a in act_inputs:
            _claim(a, file, "actuators.inputs", act_taken)
            act_names[a] = _symbol(a)
        amap = actuators.get("map", {})
        if not isinstance(amap, dict):
            raise ModelError(file, "actuators.map", "expected a table input = \"expression\"")
        in_names = [i.name for i in inputs]
        for k in amap:
            if k not in in_names:
                raise ModelError(file, f"actuators.map.{k}", "not a declared input")
        if len(amap) != len(act_inputs):
            raise ModelError(file, "actuators.map",
                             f"not square: {len(amap)} inputs mapped from {len(act_inputs)} actuators")
        table = actuators.get("thrust_table")
        if table is not None:
            table = _thrust_table(table, file)
        actuators = {
            "thrust_table": table,
            "description": _string(actuators.get("description"), file, "actuators.description"),
            "inputs": tuple(act_names[a] for a in act_inputs),
            "map": {k: parse_expr(v, act_names, file, f"actuators.map.{k}") for k, v in amap.items()},
            "limits": actuators.get("limits", {}),
        }

    checks = _checks(data.get("checks", {}), file, states, inputs, transforms)
    _check_equilibrium_names(checks, states, inputs, transforms, file)
    return Model(name, path, _string(meta.get("title"), file, "model.title"),
                 _string(meta.get("source"), file, "model.source"), states, inputs, params, limits,
                 definitions, equations, variants, variant, transforms, actuators, checks, data)


def _checks(checks, file, states, inputs, transforms) -> dict:
    """The ``[checks]`` table of ``nhgen check`` (docs/check.md), validated."""
    check_keys(checks, CHECK_KEYS, file, "checks")

    def positive_int(key, limit=None):
        d = checks[key]
        if isinstance(d, bool) or not isinstance(d, int) or d < 1:
            raise ModelError(file, f"checks.{key}", f"expected a positive integer, got {d!r}")
        if limit is not None and d > limit:
            raise ModelError(file, f"checks.{key}", f"at most {limit} (the search stops at full rank), got {d}")

    if "bracket_depth" in checks:
        positive_int("bracket_depth", MAX_BRACKET_DEPTH)
    sysname = "model"
    if "system" in checks:
        sysname = _string(checks["system"], file, "checks.system")
        if sysname != "model" and sysname not in transforms:
            raise ModelError(file, "checks.system", f"unknown system {sysname!r} (use 'model' or a transform name)")
    if "equilibrium" in checks:
        eqm = checks["equilibrium"]
        if not isinstance(eqm, dict):
            raise ModelError(file, "checks.equilibrium", "expected a table name = value")
        ranges = {v.name: v.range for v in (*states, *inputs)} if sysname == "model" else {}
        for k, val in eqm.items():
            v = _real(val, file, f"checks.equilibrium.{k}")
            r = ranges.get(k)
            if r is not None and not r[0] <= v <= r[1]:
                raise ModelError(file, f"checks.equilibrium.{k}",
                                 f"{v:g} is outside the declared range [{r[0]:g}, {r[1]:g}]")
    if "expect_rank" in checks:
        positive_int("expect_rank")
    for key in ("expect_brockett", "expect_accessible", "expect_strongly_accessible"):
        if key in checks and not isinstance(checks[key], bool):
            raise ModelError(file, f"checks.{key}", "expected true or false")
    if "expect_rank_drop" in checks:
        drop = checks["expect_rank_drop"]
        if not isinstance(drop, list) or not all(isinstance(t, str) and t.strip() for t in drop):
            raise ModelError(file, "checks.expect_rank_drop",
                             'expected a list of equations such as ["x3 = 0", "z5 = 0 and z6 = 0"] ([] for nowhere)')
    if "expect_growth" in checks:
        g = checks["expect_growth"]
        if (not isinstance(g, list) or not g
                or not all(isinstance(r, int) and not isinstance(r, bool) and r >= 1 for r in g)):
            raise ModelError(file, "checks.expect_growth", f"expected a list of positive integers, got {g!r}")
        if any(b <= a for a, b in zip(g, g[1:])):
            raise ModelError(file, "checks.expect_growth", f"a growth vector increases strictly, got {g!r}")
    return checks


def _check_equilibrium_names(checks, states, inputs, transforms, file) -> None:
    """Every key of ``checks.equilibrium`` is a state or input of the analysed system."""
    eqm = checks.get("equilibrium")
    if not isinstance(eqm, dict):
        return
    system = checks.get("system", "model")
    if system in transforms:
        t = transforms[system]
        known = [z.name for z, _ in t.coordinates] + [u.name for u, _ in t.new_inputs]
        what = f"the states and inputs of transform {system!r}"
    else:
        known = [v.name for v in (*states, *inputs)]
        what = "the model's states and inputs"
    for k in eqm:
        if k not in known:
            raise ModelError(file, f"checks.equilibrium.{k}",
                             f"unknown name: not one of {what} ({', '.join(known)})")


def _thrust_table(table, file) -> dict:
    """Per-propeller static thrust against motor PWM: strictly increasing in both (Appendix B)."""
    key = "actuators.thrust_table"
    check_keys(table, THRUST_TABLE_KEYS, file, key)
    cols = {}
    for col in ("pwm", "thrust"):
        vals = table.get(col)
        if not isinstance(vals, list) or len(vals) < 2:
            raise ModelError(file, f"{key}.{col}", "expected a list of at least two numbers")
        cols[col] = [_real(v, file, f"{key}.{col}") for v in vals]
        if any(b <= a for a, b in zip(cols[col], cols[col][1:])):
            raise ModelError(file, f"{key}.{col}", "must be strictly increasing (the table is inverted)")
    if len(cols["pwm"]) != len(cols["thrust"]):
        raise ModelError(file, key, f"pwm has {len(cols['pwm'])} entries, thrust {len(cols['thrust'])}")
    if not (-100.0 <= cols["pwm"][0] and cols["pwm"][-1] <= 100.0):
        raise ModelError(file, f"{key}.pwm", "PWM duty must lie in [-100, 100]")
    return {"pwm": tuple(cols["pwm"]), "thrust": tuple(cols["thrust"]),
            "description": _string(table.get("description"), file, f"{key}.description"),
            "unit": _string(table.get("unit"), file, f"{key}.unit")}


def _nominal_value(expr, params, file, key) -> float:
    """The value of a derived parameter at the nominal parameters: a finite real number."""
    at = expr.subs({p.symbol: sp.Float(p.value) for p in params.values()})
    zero = [p.name for p in params.values() if p.value == 0 and p.symbol in expr.free_symbols]
    hint = f" ({', '.join(zero)} = 0)" if zero else ""
    if at.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
        raise ModelError(file, key, f"not finite at the nominal parameters{hint}: division by zero?")
    if at.free_symbols:
        raise ModelError(file, key, f"depends on {', '.join(sorted(map(str, at.free_symbols)))}, "
                                    "not only on parameters")
    re, im = at.evalf(15).as_real_imag()
    if not (re.is_Number and im.is_Number) or im != 0 or not re.is_finite:
        raise ModelError(file, key, f"value {sp.sstr(at.evalf(6))} at the nominal parameters{hint} "
                                    "is not a finite real number")
    if abs(re) > MAX_MAGNITUDE:
        raise ModelError(file, key, f"value {float(re):g} at the nominal parameters is above {MAX_MAGNITUDE:g}")
    return float(re)


def _transform(tname, spec, file, states, inputs, params, names, variants, taken) -> Transform:
    key = f"transforms.{tname}"
    check_keys(spec, TRANSFORM_KEYS, file, key)
    local_taken = dict(taken)
    variant = spec.get("variant")
    if variant is not None:
        variant = _string(variant, file, f"{key}.variant")
        if variant not in variants:
            raise ModelError(file, f"{key}.variant", f"unknown variant {variant!r}")
    ref = _variables(spec.get("reference", {}), file, f"{key}.reference", local_taken, required=False)
    scope = dict(names)
    scope.update({v.name: v.symbol for v in ref})
    state_syms = {s.name: s.symbol for s in states}
    new_in_table = spec.get("new_inputs")
    if not isinstance(new_in_table, dict) or not new_in_table:
        raise ModelError(file, f"{key}.new_inputs", "missing: a table u = \"state whose derivative it is\"")
    if len(new_in_table) != len(inputs):
        raise ModelError(file, f"{key}.new_inputs",
                         f"not square: {len(new_in_table)} new inputs for {len(inputs)} model inputs")
    new_inputs = []
    for uname, target in new_in_table.items():
        k = f"{key}.new_inputs.{uname}"
        _claim(uname, file, k, local_taken)
        if not isinstance(target, str) or target not in state_syms:
            raise ModelError(file, k, f"expected the name of a state, got {target!r}")
        new_inputs.append((Variable(uname, _symbol(uname)), state_syms[target]))
    coords_table = spec.get("coordinates")
    if not isinstance(coords_table, dict) or not coords_table:
        raise ModelError(file, f"{key}.coordinates", "missing: a table z = \"expression in the states\"")
    if len(coords_table) != len(states):
        raise ModelError(file, f"{key}.coordinates",
                         f"not square: {len(coords_table)} coordinates for {len(states)} states")
    coords = []
    for zname, text in coords_table.items():
        k = f"{key}.coordinates.{zname}"
        _claim(zname, file, k, local_taken)
        coords.append((Variable(zname, _symbol(zname)), parse_expr(text, scope, file, k)))
    zscope = dict(scope)
    zscope.update({z.name: z.symbol for z, _ in coords})
    inverse = []
    inv_table = spec.get("inverse", {})
    if not isinstance(inv_table, dict):
        raise ModelError(file, f"{key}.inverse", "expected a table state = \"expression in z\"")
    for sname, text in inv_table.items():
        k = f"{key}.inverse.{sname}"
        if sname not in state_syms:
            raise ModelError(file, k, "not a declared state")
        inverse.append((state_syms[sname], parse_expr(text, zscope, file, k)))
    if inverse and len(inverse) != len(states):
        raise ModelError(file, f"{key}.inverse", f"not square: gives {len(inverse)} of {len(states)} states")
    abbrevs = []
    ab_table = spec.get("abbreviations", {})
    if not isinstance(ab_table, dict):
        raise ModelError(file, f"{key}.abbreviations", "expected a table name = \"expression in parameters\"")
    for aname, text in ab_table.items():
        k = f"{key}.abbreviations.{aname}"
        _claim(aname, file, k, local_taken)
        expr = parse_expr(text, {p.name: p.symbol for p in params.values()}, file, k)
        value = _nominal_value(expr, params, file, k)
        abbrevs.append((Parameter(aname, _symbol(aname, positive=value > 0), value, 0.0, "", f"{key}.abbreviations"), expr))
    return Transform(tname, _string(spec.get("description"), file, f"{key}.description"), variant,
                     ref, tuple(new_inputs), tuple(coords), tuple(inverse), tuple(abbrevs), key)
