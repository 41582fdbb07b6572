"""nxtOSEK application descriptions (models/nxt/*.toml) and app generation.

An app description names the controller bundles it uses (copied from
``generated/<model>/c/``), the float variables of the app, the order in which
the generated functions are called in each command mode, the drive (per-wheel
speed loop for the robot, thrust->PWM table for the USV) and the task periods.
:func:`render_app` turns it into the files of an nxtOSEK app, all rendered in
memory first; :func:`write_app` writes them atomically.

The thesis' NXT software (Appendix C) is lost; the structure here is this
project's own (docs/nxt.md).
"""
from __future__ import annotations

import functools
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import jinja2

from .. import project as _project
from ..resources import templates_dir
from ..errors import ArgumentError, ModelError, NhgenError

NXT_TEMPLATES = templates_dir("nxt")   # package data: found in a wheel as in a checkout
STUB_INCLUDE = NXT_TEMPLATES / "stub"
HOST_DIR = NXT_TEMPLATES / "host"
#: the one translation unit that includes every bundle source of an app (nh_laws.c.j2)
LAWS_UNIT = "nh_laws.c"

PORTS = {"A": "NXT_PORT_A", "B": "NXT_PORT_B", "C": "NXT_PORT_C"}
#: task priorities: control preempts communication, which preempts background
TASK_PRIORITY = {"Control": 3, "Comm": 2, "Background": 1}
from .protocol import MAX_COMMAND_FLOATS, MAX_TELEMETRY_FLOATS  # noqa: E402  (the packet limits)
from .protocol import VERSION as PROTOCOL_VERSION  # noqa: E402

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class AppError(NhgenError):
    """A problem with an app description or the controller code it uses."""


@dataclass
class Call:
    name: str
    function: str
    #: in the generated C's order: a list of variables is a ``const float[]``
    #: argument, a string names a parameter block passed by pointer
    inputs: list
    outputs: list[list[str]]
    modes: list[str]
    always: bool


@dataclass
class App:
    """A validated app description."""

    name: str
    source: Path
    doc: str
    period_ms: int
    comm_period_ms: int
    telemetry_period_ms: int
    link_timeout_ms: int
    #: no valid frame for this long: the app closes the Bluetooth connection and re-inits the slave
    reconnect_ms: int
    bt_pin: str
    stacks: dict[str, int]
    timing: dict[str, float]
    bundles: list[tuple[str, str]]
    params: list[dict]
    vars: list[dict]
    calls: list[Call]
    modes: list[dict]
    drive: dict
    motors: list[dict]
    telemetry: list[str]
    settable_vars: list[str] = field(default_factory=list)
    #: hybrid law (Section 3.3.4): {"main", "surge", "pivot", "switch", "dwell", "controller"} or None
    hybrid: dict | None = None
    #: start-up: "run-button" (nxtOSEK's default: the tasks start when RUN is pressed) or
    #: "auto" (NO_RUN_ENTER_STOP_EXIT: the tasks start at power-on)
    start: str = "run-button"
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def source_text(self) -> str:
        return display_path(self.source)

    @property
    def hybrid_dwell_steps(self) -> int:
        """The dwell in whole control steps: a mode may change once this many steps have run in it."""
        return int(math.ceil(self.hybrid["dwell"] / (self.period_ms / 1000.0) - 1e-9))

    @property
    def hybrid_modes(self) -> list[str]:
        return next(c.modes for c in self.calls if c.name == self.hybrid["main"])

    @property
    def resolved(self) -> bool:
        return all(p["fields"] is not None for p in self.params)

    # ---- derived tables shared by the C templates and the Python host ----
    @property
    def param_table(self) -> list[dict]:
        """Settable parameters, in the index order used by PARAM_SET."""
        if not self.resolved:
            raise AppError(f"{self.source_text}: parameter blocks not resolved against the controller headers "
                           "(run `nhgen derive` for the app's models)")
        fields: list[tuple[str, str]] = [(p["var"], f) for p in self.params for f, _ in p["fields"]]
        fields += [("V", v) for v in self.settable_vars]
        counts: dict[str, int] = {}
        for _, f in fields:
            counts[f] = counts.get(f, 0) + 1
        anyf = (*f32_bounds(-math.inf, math.inf, False, False), "any finite value")
        table = [
            {"name": f if counts[f] == 1 else f"{var}.{f}", "lvalue": f"{var}.{f}", "block": var, "field": f,
             "default": self._default(var, f), "limits": self._limits(var, f) or anyf}
            for var, f in fields
        ]
        if self.drive["kind"] == "speed_loop":
            for k in ("ff", "kp", "ki", "alpha"):
                lim = (*f32_bounds(0.0, 1.0, False, True), "drive.speed_loop.alpha: (0, 1]") if k == "alpha" else anyf
                table.append({"name": f"speed_{k}", "lvalue": f"nh_speed_{k}", "block": None, "field": k,
                              "default": self.drive["speed_loop"][k], "limits": lim})
        return table

    def _limits(self, var: str, f: str):
        if var == "V":
            return None
        return next(p for p in self.params if p["var"] == var).get("limits", {}).get(f)

    def _default(self, var: str, f: str) -> float:
        if var == "V":
            return next(v["init"] for v in self.vars if v["name"] == f)
        return dict(next(p for p in self.params if p["var"] == var)["fields"])[f]

    @property
    def max_sets(self) -> int:
        return max([len(m["sets"]) for m in self.modes] + [1])

    @property
    def tasks(self) -> list[dict]:
        return [
            {"name": "Control", "priority": TASK_PRIORITY["Control"], "stack": self.stacks["control"], "autostart": False},
            {"name": "Comm", "priority": TASK_PRIORITY["Comm"], "stack": self.stacks["comm"], "autostart": False},
            {"name": "Background", "priority": TASK_PRIORITY["Background"], "stack": self.stacks["background"],
             "autostart": True},
        ]

    @property
    def alarms(self) -> list[dict]:
        return [
            {"name": "AlarmControl", "task": "Control", "cycle": self.period_ms},
            {"name": "AlarmComm", "task": "Comm", "cycle": self.comm_period_ms},
        ]

    @property
    def headers(self) -> list[str]:
        return [f"{b}.h" for _, b in self.bundles]

    @property
    def bundle_sources(self) -> list[str]:
        """The controller bundles' .c files, compiled only through :data:`LAWS_UNIT`."""
        return [f"{b}.c" for _, b in self.bundles]

    @property
    def sources(self) -> list[str]:
        """What the Makefile compiles (``TARGET_SOURCES``): the bundle sources only as the one
        translation unit :data:`LAWS_UNIT`, so that the nh_math.h functions and tables they
        share (``static`` in every unit) are linked once."""
        return [f"{self.name}_app.c", "nh_app.c", "nh_proto.c", LAWS_UNIT]

    def manifest(self) -> dict:
        """What the host needs to talk to this app (written as nhgen_app.json)."""
        return {
            "app": self.name,
            "protocol_version": PROTOCOL_VERSION,
            "period_ms": self.period_ms,
            "link_timeout_ms": self.link_timeout_ms,
            "reconnect_ms": self.reconnect_ms,
            "telemetry_period_ms": self.telemetry_period_ms,
            "modes": [{"name": m["name"], "id": m["id"], "sets": m["sets"]} for m in self.modes],
            # lo, hi: the closed float32 bounds the NXT checks every PARAM_SET value against
            "params": [{"index": i, "name": p["name"], "default": p["default"], "block": p["block"],
                        "field": p["field"], "lo": p["limits"][0], "hi": p["limits"][1], "bounds": p["limits"][2]}
                       for i, p in enumerate(self.param_table)],
            "telemetry": self.telemetry,
            "motors": [m["port"] for m in self.motors],
            "vars": [v["name"] for v in self.vars],
        }


# --------------------------------------------------------------------------- loading
def app_path(app: str | Path) -> Path:
    """``robot`` -> models/nxt/robot.toml; a path to a .toml is used as is."""
    p = Path(app)
    if p.suffix == ".toml":
        if not p.is_file():
            raise ArgumentError("--app", f"no app description {p}")
        return p
    if not _IDENT.match(str(app)):
        raise ArgumentError("--app", f"unknown app {app!r}")
    apps_dir = _project.current().apps
    p = apps_dir / f"{app}.toml"
    if not p.is_file():
        known = ", ".join(sorted(q.stem for q in apps_dir.glob("*.toml"))) or "none"
        raise ArgumentError("--app", f"unknown app {app!r} (known: {known})")
    return p


def _req(d: dict, key: str, typ, file: Path, where: str):
    if key not in d:
        raise ModelError(file, f"{where}{key}", "missing")
    v = d[key]
    if typ is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, typ) or isinstance(v, bool) and typ is not bool:
        raise ModelError(file, f"{where}{key}", f"expected {typ.__name__}, got {type(v).__name__}")
    return v


def _ident(name, file, key) -> str:
    if not isinstance(name, str) or not _IDENT.match(name):
        raise ModelError(file, key, f"{name!r} is not a C identifier")
    return name


def _model(name: str, file: Path, key: str):
    from ..model import load_model
    try:
        return load_model(name)
    except NhgenError as exc:
        raise ModelError(file, key, f"model {name!r}: {exc}") from None


def _controller_gains(name: str, file: Path, key: str) -> dict[str, float]:
    """Gain values of a controller file in models/controllers/ (the SMC loader of
    nhgen.symbolic.smc, or the Kanayama gains file of (2.6))."""
    if not _IDENT.match(name):
        raise ModelError(file, key, f"{name!r} is not a controller name")
    try:
        if name == "kanayama":
            from ..model.settings import load_kanayama
            g = load_kanayama()
            return {"kx": g.kx, "ky": g.ky, "ktheta": g.ktheta}
        return {n: float(g.value) for n, g in _controller(name).gains.items()}
    except NhgenError as exc:
        raise ModelError(file, key, f"controller {name!r}: {exc}") from None


def _controller(name: str):
    from ..symbolic.smc import resolve_controller_path
    path = Path(resolve_controller_path(name))
    return _controller_cached(str(path), path.stat().st_mtime_ns if path.exists() else 0)


@functools.lru_cache(maxsize=8)
def _controller_cached(path: str, mtime: int):
    from ..symbolic.smc import load_controller
    return load_controller(path)


def _derived_value(text: str, model, raw: dict, file: Path, key: str, period_ms: int | None = None) -> float:
    """An app value derived from the model file at deploy time:
    ``limits.NAME`` is a limit of the model; ``thrust_table`` is the symmetric
    surge force both propellers can give in either direction, 2 min(max thrust,
    -min thrust) of the model's [actuators.thrust_table] (reverse thrust is the
    smaller one), so that the law's force limit never asks for more than the
    table can give (docs/nxt.md); ``period`` is the app's control period in
    seconds (the sample time ``Ts`` of the sampled finite-time law (3.26))."""
    if text == "period":
        if period_ms is None:
            raise ModelError(file, key, "'period' needs the app's period_ms")
        return period_ms / 1000.0
    if model is None:
        raise ModelError(file, key, f"{text!r} needs the block's model")
    if text.startswith("limits."):
        lim = model.limits.get(text[len("limits."):])
        if lim is None:
            raise ModelError(file, key, f"models/{model.name}.toml has no limit {text[7:]!r}")
        return float(lim.value)
    if text == "thrust_table":
        t = model.actuators.get("thrust_table")
        if not t:
            raise ModelError(file, key, f"models/{model.name}.toml declares no [actuators.thrust_table]")
        return 2.0 * min(max(t["thrust"]), -min(t["thrust"]))
    raise ModelError(file, key, f"{text!r}: expected a number, 'limits.NAME', 'thrust_table' or 'period'")


def display_path(p: Path) -> str:
    """A path as written into generated files: relative to the repository, so that
    the output does not depend on where the tree is checked out."""
    root = _project.current().root
    try:
        return Path(p).resolve().relative_to(root).as_posix()
    except ValueError:
        return Path(p).name


START_MODES = ("run-button", "auto")
#: task stacks in bytes; Background 512 B as nxtOSEK's samples (its Bluetooth path needs about
#: 250 to 300 B with the interrupt frames, docs/nxt.md); every one is proven at deploy time
STACK_DEFAULTS = {"control": 1024, "comm": 768, "background": 512}


def load_app(app: str | Path, period_ms: int | None = None, generated: Path | None = None,
             start: str | None = None, telemetry_period_ms: int | None = None) -> App:
    """Parse and validate an app description; every error names the file and key.
    The parameter blocks are resolved against the controller headers of
    ``generated`` (default generated/) when they exist; render_app resolves them
    again against the tree it copies from."""
    file = app_path(app)
    try:
        raw = tomllib.loads(file.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(file, None, f"invalid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ModelError(file, None, f"not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except OSError as exc:
        raise ModelError(file, None, f"cannot be read: {exc.strerror or exc}") from None
    a = raw.get("app")
    if not isinstance(a, dict):
        raise ModelError(file, "app", "missing [app] table")
    name = _ident(_req(a, "name", str, file, "app."), file, "app.name")
    per = _req(a, "period_ms", int, file, "app.")
    if period_ms is not None:
        per = int(period_ms)
        if per < 1:
            raise ArgumentError("--period", f"{per} ms: the control period must be at least 1 ms (the counter tick)")
    comm = _req(a, "comm_period_ms", int, file, "app.")
    tele = _req(a, "telemetry_period_ms", int, file, "app.")
    if telemetry_period_ms is not None:
        tele = int(telemetry_period_ms)
        if not 1 <= tele <= 10000:
            raise ArgumentError("--telemetry-period", f"{tele} ms is outside 1..10000")
    timeout = _req(a, "link_timeout_ms", int, file, "app.")
    for key, v in (("period_ms", per), ("comm_period_ms", comm), ("telemetry_period_ms", tele)):
        if not 1 <= v <= 10000:
            raise ModelError(file, f"app.{key}", f"{v} ms is outside 1..10000")
    if timeout + per + comm > 200:
        raise ModelError(file, "app.link_timeout_ms",
                         f"link timeout {timeout} ms + control period {per} ms + comm period {comm} ms "
                         "exceeds the 200 ms stop requirement")
    start_mode = a.get("start", "run-button")
    if start_mode not in START_MODES:
        raise ModelError(file, "app.start", f"{start_mode!r}: expected one of {', '.join(START_MODES)}")
    if start is not None:
        if start not in START_MODES:
            raise ArgumentError("--start", f"{start!r}: expected one of {', '.join(START_MODES)}")
        start_mode = start
    reconnect = a.get("reconnect_ms", 400)
    if isinstance(reconnect, bool) or not isinstance(reconnect, int) or not timeout < reconnect <= 10000:
        raise ModelError(file, "app.reconnect_ms", f"{reconnect!r}: a whole number of ms above link_timeout_ms "
                                                   f"({timeout}) and at most 10000")
    pin = _req(a, "bt_pin", str, file, "app.")
    if not re.fullmatch(r"[0-9]{1,16}", pin):
        raise ModelError(file, "app.bt_pin", "must be 1 to 16 digits")
    stacks = a.get("stack_bytes", {})
    if not isinstance(stacks, dict) or any(k not in STACK_DEFAULTS for k in stacks):
        raise ModelError(file, "app.stack_bytes", f"expected a table with keys {', '.join(STACK_DEFAULTS)}")
    stacks = {k: stacks.get(k, d) for k, d in STACK_DEFAULTS.items()}
    for k, v in stacks.items():
        if isinstance(v, bool) or not isinstance(v, int) or not 128 <= v <= 8192 or v % 8:
            raise ModelError(file, f"app.stack_bytes.{k}", f"{v!r}: a multiple of 8 bytes in 128..8192")
    timing = raw.get("timing", {})
    if not isinstance(timing, dict):
        raise ModelError(file, "timing", "expected a table")
    if "cycles_per_instruction" in timing:
        raise ModelError(file, "timing.cycles_per_instruction", "no longer used: the cycles are counted per "
                         "instruction from the ARM7TDMI timings (docs/nxt.md); remove the key")
    for k in timing:
        if k not in ("cpu_hz", "max_utilisation", "code_in_flash"):
            raise ModelError(file, f"timing.{k}", "unknown key (allowed: cpu_hz, max_utilisation, code_in_flash)")
    timing = {
        "cpu_hz": float(timing.get("cpu_hz", 48e6)),
        "max_utilisation": float(timing.get("max_utilisation", 0.5)),
        # an RXE image runs from SRAM; a ROM image would fetch its code from flash
        "code_in_flash": bool(timing.get("code_in_flash", False)),
    }
    if not (1e6 <= timing["cpu_hz"] <= 1e9 and 0.0 < timing["max_utilisation"] <= 1.0):
        raise ModelError(file, "timing", "cpu_hz must be 1e6..1e9 and max_utilisation in (0, 1]")

    bundles = []
    for i, b in enumerate(raw.get("bundle", [])):
        bundles.append((_ident(_req(b, "model", str, file, f"bundle[{i}]."), file, f"bundle[{i}].model"),
                        _ident(_req(b, "name", str, file, f"bundle[{i}]."), file, f"bundle[{i}].name")))
    if not bundles:
        raise ModelError(file, "bundle", "an app needs at least one controller bundle")

    params = []
    for var, p in raw.get("params", {}).items():
        _ident(var, file, f"params.{var}")
        typ = _ident(_req(p, "type", str, file, f"params.{var}."), file, f"params.{var}.type")
        for k in p:
            if k not in ("type", "model", "controller", "values", "bounds"):
                raise ModelError(file, f"params.{var}.{k}", "unknown key (allowed: type, model, controller, values, "
                                                            "bounds)")
        bounds_kind = p.get("bounds", "declared")
        if bounds_kind not in ("declared", "cascade"):
            raise ModelError(file, f"params.{var}.bounds", f"{bounds_kind!r}: expected 'declared' (each field's "
                             "declared interval) or 'cascade' (and the cascade's search box of the tuned gains)")
        if bounds_kind == "cascade" and "controller" not in p:
            raise ModelError(file, f"params.{var}.bounds", "'cascade' needs the block's controller")
        # Values come from their one source, read at deploy time: the model file's
        # parameters, the controller file's gains, and only then the app's own values.
        available: dict[str, float] = {}
        origin: dict[str, str] = {}
        #: admissible interval of each field (lo, hi, lo_closed, hi_closed, where it is declared):
        #: a positive model parameter (0, inf), a gain its declared interval, else any finite value
        intervals: dict[str, tuple] = {}
        model = None
        cname = None
        if "model" in p:
            model = _model(_req(p, "model", str, file, f"params.{var}."), file, f"params.{var}.model")
            for n, par in model.parameters.items():
                available[n], origin[n] = float(par.value), f"models/{model.name}.toml"
                if par.positive:
                    intervals[n] = (0.0, math.inf, False, False, f"models/{model.name}.toml parameters.{n} (positive)")
        if "controller" in p:
            cname = _req(p, "controller", str, file, f"params.{var}.")
            for n, v in _controller_gains(cname, file, f"params.{var}.controller").items():
                available[n], origin[n] = v, f"models/controllers/{cname}.toml"
            if cname != "kanayama":
                for n, g in _controller(cname).gains.items():
                    intervals[n] = (*(float(x) for x in g.interval[:2]), *g.interval[2:],
                                    f"models/controllers/{cname}.toml gains.{n}.interval")
        vals = p.get("values", {})
        if not isinstance(vals, dict):
            raise ModelError(file, f"params.{var}.values", "expected a table")
        own = []
        for f, v in vals.items():
            _ident(f, file, f"params.{var}.values.{f}")
            if isinstance(v, str):
                v = _derived_value(v, model, raw, file, f"params.{var}.values.{f}", per)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ModelError(file, f"params.{var}.values.{f}", "must be a finite number")
            available[f], origin[f] = float(v), "app"
            own.append(f)
        if not available:
            raise ModelError(file, f"params.{var}", "no values: give model, controller or values")
        # a block of the app's own values only is complete as given (checked against the struct later)
        own_only = "model" not in p and "controller" not in p
        for f in own:
            iv = intervals.get(f)
            if iv is not None and not _inside(available[f], iv):
                raise ModelError(file, f"params.{var}.values.{f}", f"{available[f]:g} is outside the interval "
                                                                   f"declared in {iv[4]}")
        params.append({"var": var, "type": typ, "available": available, "origin": origin, "own": own,
                       "fields": list(available.items()) if own_only else None, "intervals": intervals,
                       "bounds": bounds_kind, "controller": cname})

    rv = raw.get("vars", {})
    if not isinstance(rv, dict) or not rv:
        raise ModelError(file, "vars", "missing [vars] table")
    vars_ = []
    for k, v in rv.items():
        _ident(k, file, f"vars.{k}")
        if k in ("T", "t"):
            raise ModelError(file, f"vars.{k}", "T and t are set by the app (period, time in mode)")
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ModelError(file, f"vars.{k}", "initial value must be a number")
        vars_.append({"name": k, "init": float(v)})
    vars_ += [{"name": "T", "init": per / 1000.0}, {"name": "t", "init": 0.0}]
    varnames = {v["name"] for v in vars_}

    def _vars(lst, key):
        if not isinstance(lst, list):
            raise ModelError(file, key, "expected a list of variable names")
        for j, n in enumerate(lst):
            if n not in varnames:
                raise ModelError(file, f"{key}[{j}]", f"unknown variable {n!r}")
        return list(lst)

    modes = []
    for i, m in enumerate(raw.get("mode", [])):
        mname = _ident(_req(m, "name", str, file, f"mode[{i}]."), file, f"mode[{i}].name")
        mid = _req(m, "id", int, file, f"mode[{i}].")
        if not 1 <= mid <= 255:
            raise ModelError(file, f"mode[{i}].id", "must be 1..255")
        sets = _vars(m.get("sets", []), f"mode[{i}].sets")
        if len(sets) > MAX_COMMAND_FLOATS:
            raise ModelError(file, f"mode[{i}].sets", f"at most {MAX_COMMAND_FLOATS} floats fit a 126-byte packet")
        on_start = [(k, v) for k, v in m.get("on_start", {}).items()]
        for k, v in on_start:
            _vars([k, v], f"mode[{i}].on_start.{k}")
        integ = [(k, v) for k, v in m.get("integrate", {}).items()]
        for k, v in integ:
            _vars([k, v], f"mode[{i}].integrate.{k}")
        modes.append({"name": mname, "id": mid, "sets": sets, "on_start": on_start, "integrate": integ})
    if not modes:
        raise ModelError(file, "mode", "an app needs at least one command mode")
    if len({m["id"] for m in modes}) != len(modes) or len({m["name"] for m in modes}) != len(modes):
        raise ModelError(file, "mode", "mode names and ids must be unique")
    mode_names = {m["name"] for m in modes}

    pvars = {p["var"] for p in params}
    calls = []
    for i, c in enumerate(raw.get("call", [])):
        where = f"call[{i}]."
        cm = c.get("modes", [])
        always = cm == "always"
        if not always:
            for j, n in enumerate(cm):
                if n not in mode_names:
                    raise ModelError(file, f"{where}modes[{j}]", f"unknown mode {n!r}")
        inputs = []
        for j, x in enumerate(_req(c, "inputs", list, file, where)):
            if isinstance(x, str):
                if x not in pvars:
                    raise ModelError(file, f"{where}inputs[{j}]", f"unknown parameter block {x!r}")
                inputs.append(x)
            else:
                inputs.append(_vars(x, f"{where}inputs[{j}]"))
        calls.append(Call(
            name=_ident(_req(c, "name", str, file, where), file, where + "name"),
            function=_ident(_req(c, "function", str, file, where), file, where + "function"),
            inputs=inputs,
            outputs=[_vars(x, f"{where}outputs[{j}]") for j, x in enumerate(_req(c, "outputs", list, file, where))],
            modes=[] if always else list(cm), always=always))

    d = raw.get("drive")
    if not isinstance(d, dict):
        raise ModelError(file, "drive", "missing [drive] table")
    kind = d.get("kind")
    motors = []
    if kind == "speed_loop":
        for j, w in enumerate(d.get("wheel", [])):
            port = w.get("port")
            if port not in PORTS:
                raise ModelError(file, f"drive.wheel[{j}].port", f"{port!r} is not one of A, B, C")
            _vars([w.get("measured"), w.get("setpoint"), w.get("increment")], f"drive.wheel[{j}]")
            motors.append({"port": port, "port_macro": PORTS[port], "measured": w["measured"],
                           "setpoint": w["setpoint"], "increment": w["increment"]})
        sl = d.get("speed_loop", {})
        drive = {"kind": kind, "speed_loop": {k: float(_req(sl, k, float, file, "drive.speed_loop."))
                                              for k in ("ff", "kp", "ki", "alpha")}}
        if not 0.0 < drive["speed_loop"]["alpha"] <= 1.0:
            raise ModelError(file, "drive.speed_loop.alpha", "filter coefficient must be in (0, 1]")
    elif kind == "thrust_table":
        for j, w in enumerate(d.get("propeller", [])):
            port = w.get("port")
            if port not in PORTS:
                raise ModelError(file, f"drive.propeller[{j}].port", f"{port!r} is not one of A, B, C")
            _vars([w.get("thrust")], f"drive.propeller[{j}].thrust")
            motors.append({"port": port, "port_macro": PORTS[port], "thrust": w["thrust"]})
        if "thrust_table" in d and "model" in d:
            raise ModelError(file, "drive.thrust_table", "give either drive.model (the model's "
                             "[actuators.thrust_table]) or drive.thrust_table, not both")
        if "model" in d:
            # the propellers' table of the vessel model (one source: models/<model>.toml)
            m = _model(_req(d, "model", str, file, "drive."), file, "drive.model")
            t = m.actuators.get("thrust_table")
            if not t:
                raise ModelError(file, "drive.model", f"models/{m.name}.toml declares no [actuators.thrust_table]")
            t = {"thrust_n": list(t["thrust"]), "pwm": list(t["pwm"])}
            where = f"models/{m.name}.toml actuators.thrust_table."
        else:
            t = d.get("thrust_table", {})
            where = "drive.thrust_table."
        thrust = [float(x) for x in _req(t, "thrust_n", list, file, where)]
        pwm = [float(x) for x in _req(t, "pwm", list, file, where)]
        if len(thrust) != len(pwm) or len(thrust) < 2:
            raise ModelError(file, "drive.thrust_table", "thrust_n and pwm need the same length, at least 2")
        if any(b <= a for a, b in zip(thrust, thrust[1:])):
            raise ModelError(file, "drive.thrust_table.thrust_n", "must be strictly increasing")
        if any(b < a for a, b in zip(pwm, pwm[1:])) or any(abs(p) > 100 for p in pwm):
            raise ModelError(file, "drive.thrust_table.pwm", "must be non-decreasing and within -100..100")
        drive = {"kind": kind, "table_thrust": thrust, "table_pwm": pwm}
    else:
        raise ModelError(file, "drive.kind", f"{kind!r} is not 'speed_loop' or 'thrust_table'")
    if not motors:
        raise ModelError(file, "drive", "no motors declared")
    if len({m["port"] for m in motors}) != len(motors):
        raise ModelError(file, "drive", "two motors on one port")

    tel = _vars(raw.get("telemetry", {}).get("vars", []), "telemetry.vars")
    if len(tel) > MAX_TELEMETRY_FLOATS:
        raise ModelError(file, "telemetry", f"at most {MAX_TELEMETRY_FLOATS} floats fit a telemetry packet")

    settable = _vars(a.get("settable_vars", []), "app.settable_vars")

    hybrid = None
    hy = raw.get("hybrid")
    if hy is not None:
        # The mode switch of the hybrid setpoint law (Section 3.3.4): the surge-mode law replaces
        # the main one while |pivot| < z5_switch, with a minimum dwell time in each mode.  The
        # threshold is a gain of the controller file and the dwell its [hybrid] table's, read here.
        for k in hy:
            if k not in ("controller", "main", "surge", "pivot", "mode_var", "heading"):
                raise ModelError(file, f"hybrid.{k}", "unknown key (allowed: controller, main, surge, pivot, "
                                 "mode_var, heading)")
        cname = _req(hy, "controller", str, file, "hybrid.")
        try:
            ctl = _controller(cname)
        except NhgenError as exc:
            raise ModelError(file, "hybrid.controller", f"controller {cname!r}: {exc}") from None
        # the threshold is the gain [hybrid.switch] names, the dwell [hybrid] dwell
        sw = ctl.hybrid.get("switch")
        if not isinstance(sw, dict) or sw.get("threshold") not in ctl.gains or "dwell" not in ctl.hybrid:
            raise ModelError(file, "hybrid.controller", f"{cname}: needs a [hybrid.switch] table (the generated "
                                                        "mode switch) naming a threshold gain, and [hybrid] dwell")
        threshold = sw["threshold"]
        names = {c.name: c for c in calls}
        main_c, surge_c = (names.get(_req(hy, k, str, file, "hybrid.")) for k in ("main", "surge"))
        if main_c is None or surge_c is None:
            raise ModelError(file, "hybrid", "main and surge must name calls")
        if main_c.outputs != surge_c.outputs or main_c.modes != surge_c.modes:
            raise ModelError(file, "hybrid", "the main and surge calls need the same outputs and modes")
        _vars([_req(hy, "pivot", str, file, "hybrid."), _req(hy, "mode_var", str, file, "hybrid.")], "hybrid")
        heading = hy.get("heading")
        if heading is not None and (len(_vars(heading, "hybrid.heading")) != 2):
            raise ModelError(file, "hybrid.heading", "expected [heading, setpoint heading]")
        hybrid = {"controller": cname, "main": main_c.name, "surge": surge_c.name, "pivot": hy["pivot"],
                  "mode_var": hy["mode_var"], "heading": heading, "switch": float(ctl.gains[threshold].value),
                  "dwell": float(ctl.hybrid["dwell"]),
                  # the mode switch is the generated one ([hybrid.switch] of the controller file),
                  # the same code the simulation runs: nh_<model>_<bundle>_hybrid_step
                  "step_fn": f"nh_{ctl.model.name}_{ctl.name}_hybrid_step"}
        if not hybrid["dwell"] >= 0.0 or not hybrid["switch"] > 0.0:
            raise ModelError(file, "hybrid.controller", f"{cname}: {threshold} must be > 0 and dwell >= 0")

    res = App(name=name, settable_vars=settable, hybrid=hybrid, start=start_mode, source=file, doc=str(a.get("doc", "")), period_ms=per, comm_period_ms=comm,
               telemetry_period_ms=tele, link_timeout_ms=timeout, reconnect_ms=reconnect, bt_pin=pin, stacks=stacks, timing=timing,
               bundles=bundles, params=params, vars=vars_, calls=calls, modes=modes, drive=drive,
               motors=motors, telemetry=tel, raw=raw)
    gen = Path(generated) if generated is not None else _project.current().generated
    try:
        resolve_params(res, _c_headers(gen, res), gen)
    except AppError:
        pass        # no generated laws yet: render_app reports it
    return res


# --------------------------------------------------------------------------- controller C
_DOUBLE_PATTERNS = [
    (re.compile(r"\bdouble\b"), "uses the type double"),
    (re.compile(r"\b(sin|cos|tan|atan2|atan|asin|acos|exp|log|pow|sqrt|fabs|floor|ceil|fmod|hypot)\s*\("),
     "calls a double-precision math function"),
    (re.compile(r"(?<![\w.])(\d+\.\d*|\.\d+)([eE][-+]?\d+)?(?![\w.])"), "has an unsuffixed (double) literal"),
    (re.compile(r"(?<![\w.])\d+[eE][-+]?\d+(?![\w.])"), "has an unsuffixed (double) literal"),
]
_DYNAMIC = re.compile(r"\b(malloc|calloc|realloc|free|alloca|new)\s*\(")
_COMMENT = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)
_STRING = re.compile(r'"(?:\\.|[^"\\])*"')


def scan_controller_c(name: str, text: str) -> None:
    """Refuse controller C that needs ``double`` or dynamic memory (no FPU, 64 KB SRAM)."""
    code = _STRING.sub('""', _COMMENT.sub(" ", text))
    for lineno, line in enumerate(code.splitlines(), 1):
        if line.lstrip().startswith("#"):
            continue
        for pat, what in _DOUBLE_PATTERNS:
            m = pat.search(line)
            if m:
                raise AppError(f"{name}:{lineno}: the controller {what} ({m.group(0).strip()!r}); "
                               "the NXT has no FPU: regenerate the law in float")
        m = _DYNAMIC.search(line)
        if m:
            raise AppError(f"{name}:{lineno}: the controller uses dynamic memory ({m.group(1)}); "
                           "nxtOSEK apps allocate statically")


def _c_files(gen: Path, app: App) -> dict[str, str]:
    """The controller files copied into the app: every header of the models used,
    the shared headers, and the .c of each bundle."""
    files: dict[str, str] = {}
    common = gen / "c_common"
    if common.is_dir():
        for f in sorted(common.iterdir()):
            if f.suffix in (".h", ".c"):
                files[f.name] = f.read_text()
    for model in sorted({m for m, _ in app.bundles}):
        d = gen / model / "c"
        if not d.is_dir():
            raise AppError(f"{d} does not exist: run `nhgen derive {model}` first "
                           f"(app {app.name} needs bundles {', '.join(b for m, b in app.bundles if m == model)})")
        for f in sorted(d.glob("*.h")):
            files[f.name] = f.read_text()
    for model, bundle in app.bundles:
        for ext in (".h", ".c"):
            f = gen / model / "c" / f"{bundle}{ext}"
            if not f.is_file():
                raise AppError(f"{f} does not exist: run `nhgen derive {model}` first")
            files[f.name] = f.read_text()
    for n, text in files.items():
        scan_controller_c(n, text)
    return files


def _check_functions(app: App, cfiles: dict[str, str], gen: Path | None = None) -> None:
    """Every called function is declared in a copied header, with the number of
    array arguments the description gives it."""
    headers = "\n".join(t for n, t in cfiles.items() if n.endswith(".h"))
    headers = _COMMENT.sub(" ", headers)
    for c in app.calls:
        m = re.search(r"\bint\s+" + re.escape(c.function) + r"\s*\(([^)]*)\)", headers)
        if not m:
            raise AppError(f"{app.source}: call {c.name}: {c.function} is not declared in the controller headers")
        nargs = len([x for x in m.group(1).split(",") if x.strip()])
        want = len(c.inputs) + len(c.outputs)
        if nargs != want:
            raise AppError(f"{app.source}: call {c.name}: {c.function} takes {nargs} arguments, "
                           f"the description gives {want} ({len(c.inputs)} inputs, {len(c.outputs)} outputs)")
    resolve_params(app, headers, gen)


def _c_headers(gen: Path, app: App) -> str:
    texts = []
    for model in sorted({m for m, _ in app.bundles}):
        d = gen / model / "c"
        if not d.is_dir():
            raise AppError(f"{d} does not exist")
        texts += [f.read_text() for f in sorted(d.glob("*.h"))]
    return _COMMENT.sub(" ", "\n".join(texts))


def _inside(v: float, iv) -> bool:
    lo, hi, lc, hc = iv[:4]
    return (v >= lo if lc else v > lo) and (v <= hi if hc else v < hi)


def f32_bounds(lo: float, hi: float, lo_closed: bool = True, hi_closed: bool = True) -> tuple[float, float]:
    """The closed float32 interval [lo32, hi32] that the NXT compares a received float32 against:
    a closed end is the bound's nearest float32 (so the float32 of the bound itself is accepted, as
    the host sends float32 values), an open end the first float32 strictly inside it, an infinite
    end the largest finite float32 (only finite values are accepted)."""
    import numpy as np

    inf = np.float32(np.inf)
    big = np.finfo(np.float32).max
    a = np.float32(max(lo, -float(big)))
    if not lo_closed and float(a) <= lo:
        a = np.nextafter(a, inf)
    b = np.float32(min(hi, float(big)))
    if not hi_closed and float(b) >= hi:
        b = np.nextafter(b, -inf)
    if not a <= b:
        raise AppError(f"the interval ({lo:g}, {hi:g}) holds no float32 value")
    return float(a), float(b)


def _cascade_box(app: App, p: dict, gen: Path | None) -> dict[str, tuple[float, float, str]]:
    """bounds = "cascade": the search box of the gains the cascade tunes (nhgen.cascade.core.search_bounds,
    default [nominal/BOX_FACTOR, BOX_FACTOR nominal] inside the declared interval), from the generated
    bundle's manifest."""
    from .. import runtime
    from ..cascade.core import DEFAULT_TUNED, search_bounds

    ctl = _controller(p["controller"])
    fields = [f for f, _ in p["fields"]]
    tuned = [n for n in DEFAULT_TUNED if n in fields]
    try:
        law_b = runtime.load_bundle(ctl.model.name, ctl.name, root=gen)
        box = search_bounds(law_b, tuned)
    except NhgenError as exc:
        raise AppError(f"{app.source_text}: params.{p['var']}.bounds: {exc}") from None
    where = f"the cascade's search box of {ctl.model.name}/{ctl.name}"
    return {n: (float(lo), float(hi), where) for n, (lo, hi) in zip(tuned, box)}


def resolve_params(app: App, headers: str, gen: Path | None = None) -> None:
    """Each parameter block gets the fields of its C struct, in the struct's order, with the
    values of its sources (model, controller, the app's own).  A field with no value, or an
    app value for a field the struct does not have, is an error.  Each field also gets its
    float32 bounds (``p["limits"]``): the declared interval, and with ``bounds = "cascade"`` the
    cascade's search box of the tuned gains."""
    for p in app.params:
        m = re.search(r"typedef\s+struct\s*\{([^}]*)\}\s*" + re.escape(p["type"]) + r"\s*;", headers)
        if not m:
            raise AppError(f"{app.source_text}: params.{p['var']}: type {p['type']} is not defined in the "
                           "controller headers")
        have = re.findall(r"float\s+(\w+)\s*;", m.group(1))
        missing = [f for f in have if f not in p["available"]]
        extra = [f for f in p["own"] if f not in have]
        if missing or extra:
            raise AppError(f"{app.source_text}: params.{p['var']}: {p['type']} has fields {', '.join(have)}"
                           + (f"; no value for {', '.join(missing)}" if missing else "")
                           + (f"; unknown {', '.join(extra)}" if extra else ""))
        p["fields"] = [(f, p["available"][f]) for f in have]
        limits = {}
        for f in have:
            iv = p["intervals"].get(f, (-math.inf, math.inf, False, False, "any finite value"))
            limits[f] = (*f32_bounds(*iv[:4]), iv[4])
        if p["bounds"] == "cascade":
            for f, (lo, hi, where) in _cascade_box(app, p, gen).items():
                a, b = f32_bounds(lo, hi)
                limits[f] = (max(a, limits[f][0]), min(b, limits[f][1]), where)
        for f, v in p["fields"]:
            lo, hi, where = limits[f]
            if not lo <= v <= hi:
                raise AppError(f"{app.source_text}: params.{p['var']}: {f} = {v:g} is outside [{lo:g}, {hi:g}] "
                               f"({where})")
        p["limits"] = limits


# --------------------------------------------------------------------------- rendering
def _cfloat(v: float) -> str:
    v = float(v)
    if not math.isfinite(v):
        raise AppError(f"non-finite constant {v}")
    r = repr(v)
    if "e" not in r and "." not in r:
        r += ".0"
    return r + "F"


def f32_key(v: float) -> int:
    """The unsigned key of a float32 that orders finite values as the reals (-0 = +0): the NXT checks
    a PARAM_SET value against its bounds with two integer compares (nh_f32_key of nh_app.c)."""
    import struct

    u = struct.unpack("<I", struct.pack("<f", float(v)))[0]
    if u == 0x80000000:
        u = 0
    return (~u & 0xFFFFFFFF) if u & 0x80000000 else (u | 0x80000000)


def _env() -> jinja2.Environment:
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(NXT_TEMPLATES)), undefined=jinja2.StrictUndefined,
                             keep_trailing_newline=True, trim_blocks=False, lstrip_blocks=False)
    env.filters["cfloat"] = _cfloat
    env.filters["f32key"] = lambda v: f"0x{f32_key(v):08x}u"
    return env


def render_app(app: App, generated: Path | None = None) -> dict[str, str]:
    """Every file of the app, rendered in memory: relative name -> text."""
    gen = Path(generated) if generated is not None else _project.current().generated
    cfiles = _c_files(gen, app)
    _check_functions(app, cfiles, gen)
    env = _env()
    ctx = {"app": app}
    files = {
        f"{app.name}.oil": env.get_template("app.oil.j2").render(ctx),
        f"{app.name}_app.c": env.get_template("app.c.j2").render(ctx),
        "nh_app.h": env.get_template("nh_app.h.j2").render(ctx),
        "nh_app.c": env.get_template("nh_app.c.j2").render(ctx),
        "nh_proto.h": (NXT_TEMPLATES / "nh_proto.h").read_text(),
        "nh_proto.c": (NXT_TEMPLATES / "nh_proto.c").read_text(),
        LAWS_UNIT: env.get_template("nh_laws.c.j2").render(ctx),
        "kernel_cfg.c": env.get_template("kernel_cfg.c.j2").render(ctx),
        "kernel_id.h": env.get_template("kernel_id.h.j2").render(ctx),
        "implementation.oil": (NXT_TEMPLATES / "implementation.oil").read_text(),
        "Makefile": env.get_template("Makefile.j2").render(ctx),
    }
    clash = set(files) & set(cfiles)
    if clash:
        raise AppError(f"controller files clash with app files: {', '.join(sorted(clash))}")
    files.update(cfiles)
    import json

    files["nhgen_app.json"] = json.dumps(app.manifest(), indent=2, sort_keys=True) + "\n"
    return files
