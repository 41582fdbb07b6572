"""Sliding-mode control laws derived from declared surfaces and reaching laws.

A controller file (``models/controllers/*.toml``, format in ``docs/usv.md``)
declares, as data:

* the **system** the surfaces live on: the model's own equations
  (``system = "model"``) or a declared transform such as the PFL form
  (``system = "pfl"``, from :func:`nhgen.symbolic.pfl.derive_pfl`);
* **gains**, each with its admissible interval (``gamma`` in (0, 1), ...);
* optional **integral states** (``I1 = "e_vx"`` means ``I1dot = e_vx``),
  **exogenous signals** with their derivative chain (the target
  ``xt, xt_d1, xt_d2, xt_d3``), **definitions** and **derivative
  definitions** (``e_vy_d = "e_vy"`` means ``e_vy_d`` is ``d/dt e_vy`` along
  the model, which must be input-free);
* **surfaces** ``s_i(x)`` and one **reaching law** per actuated surface:

  ``power``          ``sdot = -beta sgn(s)|s|^gamma``                   (3.21)-(3.22);
                     with the optional sample time ``Ts``: (3.21) where
                     ``|s|^(1-gamma) >= beta Ts`` and ``-s/Ts`` below it
  ``finite_time_2``  ``sddot = w(s, sdot)``, Bhat-Bernstein finite-time (3.26);
                     with the optional sample time ``Ts`` each fractional
                     power of ``w`` has its slope capped near the origin so
                     that the sampled loop does not alternate
  ``boundary_layer`` ``scale sdot = -k sat(s/Phi)`` with ``k`` given or
                     ``"auto"``: derived from the parameter bounds
                     (3.42), (3.55)-(3.56)

* the **input solve**: which inputs, which quantities may vanish in it
  (``singular``, each with a guard width), and input limits.

:func:`derive_smc` differentiates every surface along the system (Lie
derivative plus the exogenous derivative chain), checks that each equation
``L^r s = law`` is affine in the inputs, orders the equations so that the
solve is triangular, solves each for its pivot input, guards the pivots that
can vanish with :func:`nhgen.spec.functions.guard` (a pivot must be a
state-free multiple of a declared singular quantity), and applies the input
limits in sequence so that later equations see the *applied* (saturated)
earlier inputs.  No law is typed in: the long ``h`` and ``b`` of
(3.49)-(3.51) come out of this derivation.
"""
from __future__ import annotations

import keyword
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import sympy as sp

from .. import project as _project
from ..errors import ModelError
from ..model import load_model
from ..model.expr import parse_expr
from ..model.load import check_keys as _check_keys, read_toml
from ..spec.functions import guard, sat, spow


TOP_KEYS = {"controller", "gains", "definitions", "derivatives", "integrals", "exogenous",
            "surfaces", "reaching", "solve", "uncertainty", "hybrid", "outputs", "modes", "verify"}
CONTROLLER_KEYS = {"name", "model", "variant", "system", "source", "description", "function", "doc", "bundle_doc",
                   "setpoint_doc", "target_doc", "integrals_doc", "study", "plugin"}
GAIN_KEYS = {"value", "interval", "unit", "description"}
SOLVE_KEYS = {"inputs", "singular", "limits"}
LAWS = {
    "power": {"beta", "gamma", "Ts"},
    "finite_time_2": {"form", "beta_phi", "beta_rate", "gamma", "derivative", "Ts"},
    "boundary_layer": {"k", "phi", "scale", "eta"},
}
FORMS_2 = ("homogeneous", "bhat_bernstein", "bhat_bernstein_scaled")
_INTERVAL = re.compile(r"^\s*([\(\[])\s*([^,]+?)\s*,\s*([^\]\)]+?)\s*([\)\]])\s*$")


@dataclass(frozen=True)
class Gain:
    name: str
    symbol: sp.Symbol
    value: float
    interval: tuple[float, float, bool, bool]     # lo, hi, lo_closed, hi_closed
    unit: str = ""
    description: str = ""

    def admits(self, v: float) -> bool:
        lo, hi, lc, hc = self.interval
        return (v > lo or (lc and v == lo)) and (v < hi or (hc and v == hi))

    def interval_text(self) -> str:
        lo, hi, lc, hc = self.interval
        return f"{'[' if lc else '('}{lo:g}, {hi:g}{']' if hc else ')'}"


@dataclass(frozen=True)
class Reaching:
    surface: str
    law: str
    args: Mapping[str, object]
    key: str


@dataclass
class Controller:
    """A parsed controller file (see the module docstring)."""

    name: str
    file: Path
    model: object
    system_name: str
    states: tuple[sp.Symbol, ...]          # system states incl. integral states
    rhs: dict                              # state -> derivative (may contain inputs)
    inputs: tuple[sp.Symbol, ...]          # inputs of the solve (u1, u2 or f, T)
    physical_inputs: tuple[sp.Symbol, ...] # the model's inputs (f, T)
    input_map: dict                        # physical input -> expr in (x, solve inputs)
    to_physical: dict                      # system symbol -> expression in model states/refs
    reference: tuple[sp.Symbol, ...]       # setpoint symbols (xs, ys, psis), if any
    integrals: dict                        # integral state -> integrand
    exogenous: dict                        # base name -> tuple of symbols (jet)
    gains: dict                            # name -> Gain
    scope: dict                            # name -> expression (all names usable in the file)
    surfaces: dict                         # name -> expression
    reaching: list
    singular: dict                         # quantity expr -> eps expr
    limits: dict                           # physical input symbol -> limit expr
    uncertain: tuple                       # parameter names bounded in (3.43)
    hybrid: dict
    abbreviations: dict = field(default_factory=dict)
    source: str = ""
    description: str = ""

    def gain_values(self) -> dict:
        return {g.symbol: g.value for g in self.gains.values()}


# ----------------------------------------------------------------------------- parsing
def _interval(text, file, key):
    if not isinstance(text, str):
        raise ModelError(file, key, "expected an interval string such as \"(0, 1)\" or \"(0, inf)\"")
    m = _INTERVAL.match(text)
    if not m:
        raise ModelError(file, key, f"malformed interval {text!r}; write e.g. \"(0, 1)\" or \"[0, inf)\"")
    try:
        lo, hi = float(m.group(2)), float(m.group(3))
    except ValueError:
        raise ModelError(file, key, f"malformed interval bounds in {text!r}") from None
    if not lo < hi:
        raise ModelError(file, key, f"empty interval {text!r}")
    return (lo, hi, m.group(1) == "[", m.group(4) == "]")


def resolve_controller_path(name_or_path) -> Path:
    p = Path(str(name_or_path))
    if p.suffix == ".toml" or "/" in str(name_or_path):
        return p
    return _project.current().controllers / f"{name_or_path}.toml"


def _spow_form(expr):
    """Write ``sign(z)*|z|**p`` (power-law drag (3.8)) as ``spow(z, p)`` so that
    derivatives stay free of Dirac deltas: d/dz spow(z, p) = p |z|^(p-1)."""
    def is_pair(e):
        if not isinstance(e, sp.Mul):
            return False
        signs = [a for a in e.args if isinstance(a, sp.sign)]
        pows = [a for a in e.args if isinstance(a, sp.Pow) and isinstance(a.base, sp.Abs)]
        return any(s.args[0] == p.base.args[0] for s in signs for p in pows)

    def rewrite(e):
        signs = [a for a in e.args if isinstance(a, sp.sign)]
        pows = [a for a in e.args if isinstance(a, sp.Pow) and isinstance(a.base, sp.Abs)]
        for s in signs:
            for p in pows:
                if s.args[0] == p.base.args[0]:
                    rest = [a for a in e.args if a is not s and a is not p]
                    return sp.Mul(*rest) * spow(s.args[0], p.exp)
        return e

    return sp.sympify(expr).replace(is_pair, rewrite)


def load_controller(name_or_path, overrides: Mapping[str, float] | None = None,
                    mode: str | None = None) -> Controller:
    """Parse and validate a controller file; ``overrides`` replaces gain values (validated too).

    ``mode`` selects the reaching laws of ``[modes.<mode>.reaching]`` instead of
    ``[reaching]`` (a hybrid law: same surfaces, another input solve)."""
    path = resolve_controller_path(name_or_path)
    if not path.exists():
        raise ModelError(path, None, "no such controller file")
    data = read_toml(path)
    file = path
    _check_keys(data, TOP_KEYS, file, "")
    meta = data.get("controller")
    if not isinstance(meta, dict):
        raise ModelError(file, "controller", "missing section [controller] (name, model, system)")
    _check_keys(meta, CONTROLLER_KEYS, file, "controller")
    for k in ("name", "model", "system"):
        if not isinstance(meta.get(k), str):
            raise ModelError(file, f"controller.{k}", "missing or not a string")
    model = load_model(meta["model"], meta.get("variant", "default"))
    taken = {s.name for s in (*model.states, *model.inputs)} | set(model.parameters) | set(model.limits)

    # --- the system the surfaces live on
    reference = ()
    abbreviations = {}
    if meta["system"] == "model":
        states = tuple(model.x)
        rhs = {s: _spow_form(e) for s, e in zip(model.x, model.rhs)}
        inputs = tuple(model.u)
        input_map = {u: u for u in inputs}
        to_physical = {}
        scope = {v.name: v.symbol for v in (*model.states, *model.inputs)}
    else:
        from .pfl import derive_pfl
        if meta["system"] not in model.transforms:
            raise ModelError(file, "controller.system",
                             f"model {model.name!r} has no transform {meta['system']!r} "
                             f"(declared: model, {', '.join(model.transforms)})")
        pfl = derive_pfl(model, meta["system"])
        if pfl.model.variant != model.variant:
            raise ModelError(file, "controller.variant",
                             f"the {meta['system']} form is declared for the {pfl.model.variant!r} variant")
        states = tuple(pfl.z)
        rhs = {z: _spow_form(e) for z, e in zip(pfl.z, pfl.zdot)}
        inputs = tuple(pfl.v)
        input_map = dict(pfl.input_map)
        to_physical = {z: e for z, e in zip(pfl.z, pfl.coordinates)}
        to_physical.update(pfl.abbreviations)
        abbreviations = dict(pfl.abbreviations)
        reference = tuple(pfl.reference)
        scope = {str(s): s for s in (*pfl.z, *pfl.v, *pfl.reference, *pfl.abbreviations)}
        taken |= set(scope)
    scope.update({p.name: p.symbol for p in (*model.parameters.values(), *model.limits.values())})

    def claim(name, key):
        if not isinstance(name, str) or not name.isidentifier() or keyword.iskeyword(name):
            raise ModelError(file, key, f"{name!r} is not a valid name (identifiers only, no Python keywords)")
        if name in taken or name in scope:
            raise ModelError(file, key, f"name {name!r} is already used by the model or the file")
        taken.add(name)

    # --- gains
    gains = {}
    overrides = dict(overrides or {})
    gtab = data.get("gains", {})
    _check_keys(gtab, set(gtab), file, "gains")
    for gname, spec in gtab.items():
        key = f"gains.{gname}"
        claim(gname, key)
        _check_keys(spec, GAIN_KEYS, file, key)
        if "value" not in spec or isinstance(spec["value"], bool) or not isinstance(spec["value"], (int, float)):
            raise ModelError(file, f"{key}.value", "missing or not a number")
        if "interval" not in spec:
            raise ModelError(file, f"{key}.interval", "missing: every gain declares its admissible interval")
        iv = _interval(spec["interval"], file, f"{key}.interval")
        value = float(overrides.pop(gname, spec["value"]))
        g = Gain(gname, sp.Symbol(gname, real=True), value, iv, str(spec.get("unit", "")),
                 str(spec.get("description", "")))
        if not math.isfinite(value) or not g.admits(value):
            raise ModelError(file, f"{key}.value",
                             f"{gname} = {value:g} is outside its admissible interval {g.interval_text()}")
        gains[gname] = g
        scope[gname] = g.symbol
    if overrides:
        raise ModelError(file, "gains", f"unknown gain(s) {', '.join(sorted(overrides))}")

    # --- exogenous signals with derivative chains
    exogenous = {}
    for ename, order in data.get("exogenous", {}).items():
        key = f"exogenous.{ename}"
        claim(ename, key)
        if isinstance(order, bool) or not isinstance(order, int) or order < 0:
            raise ModelError(file, key, "expected the highest derivative available (an integer >= 0)")
        jet = [sp.Symbol(ename, real=True)] + [sp.Symbol(f"{ename}_d{k}", real=True) for k in range(1, order + 1)]
        for k, s in enumerate(jet):
            if k:
                claim(str(s), key)
            scope[str(s)] = s
        exogenous[ename] = tuple(jet)

    # --- integral states (their integrands are parsed after the definitions)
    itab = data.get("integrals", {})
    _check_keys(itab, set(itab), file, "integrals")
    integral_syms = {}
    for iname in itab:
        claim(iname, f"integrals.{iname}")
        integral_syms[iname] = sp.Symbol(iname, real=True)
        scope[iname] = integral_syms[iname]

    # --- definitions (ordered; each may use the ones before)
    defs = {}
    dtab = data.get("definitions", {})
    _check_keys(dtab, set(dtab), file, "definitions")
    for dname, text in dtab.items():
        key = f"definitions.{dname}"
        claim(dname, key)
        expr = parse_expr(text, scope, file, key)
        defs[dname] = expr
        scope[dname] = expr

    integrals = {integral_syms[k]: parse_expr(v, scope, file, f"integrals.{k}") for k, v in itab.items()}
    states = tuple(states) + tuple(integrals)
    rhs = dict(rhs)
    rhs.update(integrals)

    ctl = Controller(meta["name"], file, model, meta["system"], states, rhs, inputs, tuple(model.u),
                     input_map, to_physical, reference, integrals, exogenous, gains, scope, {}, [], {}, {},
                     (), {}, abbreviations, str(meta.get("source", "")), str(meta.get("description", "")))

    # --- derivative definitions: name = d/dt(expr) along the model, must be input-free
    for dname, text in data.get("derivatives", {}).items():
        key = f"derivatives.{dname}"
        claim(dname, key)
        expr = time_derivative(ctl, parse_expr(text, scope, file, key), file, key)
        used = expr.free_symbols & set(inputs)
        if used:
            raise ModelError(file, key, f"d/dt({text}) depends on the input(s) {', '.join(map(str, used))}; "
                                        "a derivative definition must be input-free")
        scope[dname] = expr

    # --- surfaces
    stab = data.get("surfaces")
    if not isinstance(stab, dict) or not stab:
        raise ModelError(file, "surfaces", "missing: declare at least one sliding surface")
    for sname, text in stab.items():
        key = f"surfaces.{sname}"
        claim(sname, key)
        expr = parse_expr(text, scope, file, key)
        if expr.free_symbols & set(inputs):
            raise ModelError(file, key, "a sliding surface may not depend on the inputs")
        ctl.surfaces[sname] = expr
        scope[sname] = expr

    # --- reaching laws
    rtab = data.get("reaching", {})
    if mode is not None:
        modes = data.get("modes", {})
        if mode not in modes or "reaching" not in modes[mode]:
            raise ModelError(file, "modes", f"no mode {mode!r} with a [modes.{mode}.reaching] table")
        rtab = modes[mode]["reaching"]
    _check_keys(rtab, set(stab), file, "reaching")
    if not rtab:
        raise ModelError(file, "reaching", "missing: one reaching law per actuated surface")
    for sname, spec in rtab.items():
        key = f"reaching.{sname}"
        if not isinstance(spec, dict) or "law" not in spec:
            raise ModelError(file, f"{key}.law", f"missing (one of: {', '.join(LAWS)})")
        kind = spec["law"]
        if kind not in LAWS:
            raise ModelError(file, f"{key}.law", f"unknown reaching law {kind!r} (known: {', '.join(LAWS)})")
        _check_keys(spec, LAWS[kind] | {"law"}, file, key)
        args = {}
        for a, v in spec.items():
            if a in ("law", "form", "derivative") or (a == "k" and v == "auto"):
                args[a] = v
            else:
                args[a] = parse_expr(v, scope, file, f"{key}.{a}")
        _validate_law(ctl, sname, kind, args, file, key)
        if kind == "finite_time_2":
            dname = args.get("derivative")
            if dname is not None:
                claim(dname, f"{key}.derivative")
        ctl.reaching.append(Reaching(sname, kind, args, key))

    # --- solve
    solve = data.get("solve", {})
    _check_keys(solve, SOLVE_KEYS, file, "solve")
    names = solve.get("inputs", [str(u) for u in inputs])
    if sorted(names) != sorted(str(u) for u in inputs):
        raise ModelError(file, "solve.inputs", f"must list the system inputs {', '.join(map(str, inputs))}")
    if len(ctl.reaching) != len(inputs):
        raise ModelError(file, "reaching", f"{len(ctl.reaching)} reaching law(s) for {len(inputs)} inputs: "
                                           "the input solve must be square")
    for qtext, eps in solve.get("singular", {}).items():
        key = f"solve.singular.{qtext}"
        q = parse_expr(qtext, scope, file, key)
        ctl.singular[q] = parse_expr(eps, scope, file, key)
    for uname, lim in solve.get("limits", {}).items():
        key = f"solve.limits.{uname}"
        if uname not in {str(u) for u in model.u}:
            raise ModelError(file, key, f"not a model input ({', '.join(str(u) for u in model.u)})")
        ctl.limits[model.symbol(uname)] = parse_expr(lim, scope, file, key)

    unc = data.get("uncertainty", {})
    _check_keys(unc, {"parameters", "description"}, file, "uncertainty")
    for p in unc.get("parameters", []):
        if p not in model.parameters:
            raise ModelError(file, "uncertainty.parameters", f"{p!r} is not a model parameter")
    ctl.uncertain = tuple(unc.get("parameters", []))
    ctl.hybrid = dict(data.get("hybrid", {}))
    return ctl


def _gain_value(ctl, expr):
    try:
        return float(sp.sympify(expr).subs(ctl.gain_values()))
    except (TypeError, ValueError):
        return None


def _validate_law(ctl, sname, kind, args, file, key):
    """Admissible gains of each reaching law, independent of the file's own intervals."""
    def need(a):
        if a not in args:
            raise ModelError(file, f"{key}.{a}", "missing")
        return args[a]

    def positive(a):
        v = _gain_value(ctl, need(a))
        if v is not None and not v > 0:
            raise ModelError(file, f"{key}.{a}", f"must be positive, got {v:g}")

    if kind == "power":
        positive("beta")
        g = _gain_value(ctl, need("gamma"))
        if g is not None and not 0 <= g < 1:
            raise ModelError(file, f"{key}.gamma", f"gamma = {g:g} is not in [0, 1) (3.21)")
        if "Ts" in args:
            positive("Ts")
    elif kind == "finite_time_2":
        form = args.get("form", "homogeneous")
        if form not in FORMS_2:
            raise ModelError(file, f"{key}.form", f"unknown form {form!r} (known: {', '.join(FORMS_2)})")
        positive("beta_phi")
        positive("beta_rate")
        g = _gain_value(ctl, need("gamma"))
        if g is not None and not 0 < g < 1:
            raise ModelError(file, f"{key}.gamma", f"gamma = {g:g} is not in (0, 1) (3.26)")
        if "Ts" in args:
            positive("Ts")
    elif kind == "boundary_layer":
        positive("phi")
        if args.get("k", "auto") != "auto":
            positive("k")
        if "eta" in args:
            positive("eta")
        if args.get("k", "auto") == "auto" and "eta" not in args:
            raise ModelError(file, f"{key}.eta", "k = \"auto\" needs the reaching margin eta (3.41)")


# ----------------------------------------------------------------------------- derivation
def time_derivative(ctl: Controller, expr, file=None, key=None):
    """d/dt along the system: Lie derivative plus the exogenous derivative chains."""
    expr = sp.sympify(expr)
    out = sp.Integer(0)
    for s in ctl.states:
        d = expr.diff(s)
        if d != 0:
            out += d * ctl.rhs[s]
    for base, jet in ctl.exogenous.items():
        for k, sym in enumerate(jet):
            d = expr.diff(sym)
            if d == 0:
                continue
            if k + 1 >= len(jet):
                raise ModelError(file or ctl.file, key or "exogenous",
                                 f"the law needs derivative {k + 1} of {base}; declare exogenous.{base} = {k + 1}")
            out += d * jet[k + 1]
    return out


def capped_spow(q, p, c):
    """``sgn(q)|q|^p sat(|q|^(1-p)/c)``, ``0 < p < 1``, ``c > 0``: ``spow(q, p)`` where
    ``|q|^(1-p) >= c`` and the line ``q/c`` below, so its slope is at most ``1/c``
    (``d/dq spow(q, p) = p|q|^(p-1)`` is unbounded at 0).  Continuous, odd, and built
    from ``spow``, ``sat`` and ``Abs`` only, so every backend prints it."""
    return spow(q, p) * sat(sp.Abs(q) ** (1 - p) / c)


def finite_time_2(form, s, sd, beta_phi, beta_rate, gamma, Ts=None):
    """Second-order finite-time reaching law w = sddot for the pair (s, sdot) (3.26).

    ``homogeneous`` (Bhat & Bernstein, SIAM J. Control Optim. 2000,
    and Hong et al.): ``w = -beta_phi sgn(s)|s|^(gamma/(2-gamma)) - beta_rate
    sgn(sdot)|sdot|^gamma``.  Globally finite-time stable for *every*
    ``beta_phi, beta_rate > 0`` and ``0 < gamma < 1``: the Lyapunov function
    ``V = beta_phi |s|^(1+a)/(1+a) + sdot^2/2`` (``a = gamma/(2-gamma)``) has
    ``Vdot = -beta_rate |sdot|^(1+gamma) <= 0``, LaSalle gives asymptotic
    stability and homogeneity of negative degree gives finite time.

    ``bhat_bernstein`` (IEEE TAC 1998): ``phi = s + sgn(sdot)|sdot|^(2-gamma)/(2-gamma)``,
    ``w = -beta_phi sgn(phi)|phi|^(gamma/(2-gamma)) - beta_rate sgn(sdot)|sdot|^gamma``;
    proved finite-time for ``beta_phi = beta_rate = 1``; kept for comparison.

    **Sample time ``Ts``** (a zero-order hold of period ``Ts``).  The slopes
    ``dw/dsdot = -beta_rate gamma|sdot|^(gamma-1)`` and ``dw/dphi = -beta_phi a|phi|^(a-1)``
    are unbounded at 0, so the sampled loop gain ``Ts|dw/dsdot|`` exceeds 2 near the
    origin and the held input alternates every sample.  Each fractional power is
    replaced by :func:`capped_spow`, which is (3.26) where its slope is below the cap
    and linear with the cap's slope inside:

    1. rate term, cap ``K_r = 1/(2 Ts)``: ``sdot_{k+1} - sdot_k = -Ts K_r sdot_k`` has
       gain ``1 - Ts K_r = 1/2`` per sample (monotone, no sign change); ``c_r = 2 beta_rate Ts``.
    2. phi term, cap ``K_phi``.  Near the origin, with both terms linear, the Euler
       model of ``sddot = w`` is ``z^2 - (2 - Ts K_r) z + 1 - Ts K_r + Ts^2 K_phi`` with
       ``Ts K_r = 1/2``; its roots are real (no sampled oscillation, double root 3/4)
       for ``Ts^2 K_phi <= 1/16``.  Along ``phi = 0`` the first-order loop
       ``phidot = sdot + rho w`` (``rho = dphi/dsdot = |sdot|^(1-gamma)``, over ``beta_rate``
       for the scaled form, 0 for ``homogeneous``) has gain ``Ts rho K_phi`` per sample,
       kept ``<= 1/2`` like the rate term.  ``K_phi = 1/(Ts (16 Ts + 2 rho))`` meets both,
       so ``c_phi = beta_phi Ts (16 Ts + 2 rho)``; and the phi term's share of ``dw/dsdot``,
       ``rho K_phi <= 1/(2 Ts)``, keeps ``Ts|dw/dsdot| <= 1`` in total.

    Away from the origin (``|sdot|^(1-gamma) >= c_r``, ``|phi|^(1-a) >= c_phi``) the law is
    (3.26) unchanged; ``Ts -> 0`` recovers it everywhere.
    """
    a = gamma / (2 - gamma)
    if form == "homogeneous":
        phi, k_phi, rho = s, beta_phi, sp.Integer(0)
    elif form == "bhat_bernstein_scaled":
        # the unit-gain 1998 law in the time scale tau = t / T with T = beta_rate^(1/(gamma-2)):
        # phi = s + sgn(sdot)|sdot|^(2-gamma) / (beta_rate (2-gamma)), beta_phi = beta_rate^(2/(2-gamma))
        phi = s + spow(sd, 2 - gamma) / (beta_rate * (2 - gamma))
        k_phi, rho = beta_rate ** (2 / (2 - gamma)), sp.Abs(sd) ** (1 - gamma) / beta_rate
    else:
        phi = s + spow(sd, 2 - gamma) / (2 - gamma)
        k_phi, rho = beta_phi, sp.Abs(sd) ** (1 - gamma)
    if Ts is None:
        return -k_phi * spow(phi, a) - beta_rate * spow(sd, gamma)
    return (-k_phi * capped_spow(phi, a, k_phi * Ts * (16 * Ts + 2 * rho))
            - beta_rate * capped_spow(sd, gamma, 2 * beta_rate * Ts))


@dataclass
class SMCLaw:
    """The derived law.  Expressions are in the system's symbols (z or x)."""

    controller: Controller
    surfaces: dict            # name -> expr (incl. derivative surfaces such as s4)
    order: list               # solve order: (surface, input)
    inputs: dict              # solve input -> applied expression (earlier inputs substituted)
    raw_inputs: dict          # solve input -> unsaturated expression (earlier applied inputs substituted)
    physical: dict            # physical input -> applied expression
    equations: dict           # surface -> (lhs derivative expr in inputs, law value)
    pivots: dict              # input -> pivot coefficient (before guarding)
    robust: dict              # surface -> {"b", "h", "H", "beta", "k"} for boundary_layer laws
    reaching_values: dict     # surface -> the reaching law's target value (sdot or sddot)

    def to_physical(self, expr):
        """Substitute the coordinate map and abbreviations: expression in model states."""
        e = sp.sympify(expr)
        if self.controller.to_physical:
            e = e.subs(self.controller.to_physical)
        return e


def _affine(expr, inputs, file, key):
    """Coefficients of the inputs and the input-free rest, without expanding the
    expression: the nested products of the derivative chain (the reference
    derivatives of (2.12) along the vessel) stay factored, which keeps the
    generated law small.  Affinity is checked on the expansion."""
    coeffs = {}
    for u in inputs:
        c = expr.diff(u)
        if any(sp.expand(c.diff(v)) != 0 for v in inputs):
            raise ModelError(file, key, f"the surface derivative is not affine in the inputs (in {u})")
        c = sp.expand(c)
        coeffs[u] = sp.factor(c) if sp.count_ops(c) < 60 else c
    rest = expr.subs({u: 0 for u in inputs})
    return coeffs, rest


def derive_smc(ctl: Controller) -> SMCLaw:
    file = ctl.file
    inputs = ctl.inputs
    varying = set(ctl.states) | {s for jet in ctl.exogenous.values() for s in jet} | set(ctl.reference)
    surfaces = dict(ctl.surfaces)
    equations, values = {}, {}
    for r in ctl.reaching:
        s = ctl.surfaces[r.surface]
        a = r.args
        sd = time_derivative(ctl, s, file, r.key)
        if r.law in ("power", "boundary_layer"):
            if not sd.free_symbols & set(inputs):
                raise ModelError(file, r.key, f"d{r.surface}/dt does not contain an input: relative degree > 1; "
                                              "use a second-order law (finite_time_2)")
            equations[r.surface] = sd
            if r.law == "power":
                values[r.surface] = -a["beta"] * spow(s, a["gamma"])          # (3.21)
                if "Ts" in a:
                    # sampled (3.21): the slope beta gamma|s|^(gamma-1) is unbounded at s = 0, so with
                    # a zero-order hold of period Ts the rate overshoots s = 0 once |s|^(1-gamma) < beta Ts
                    # and the input alternates (in the setpoint law u1 enters the surge solve (3.26)
                    # through -s2 u1/z5).  capped_spow keeps (3.21) above that and sdot = -s/Ts below.
                    values[r.surface] = -a["beta"] * capped_spow(s, a["gamma"], a["beta"] * a["Ts"])
            else:
                values[r.surface] = None                                     # robust: below
        else:
            if sd.free_symbols & set(inputs):
                raise ModelError(file, r.key, f"d{r.surface}/dt already contains an input: relative degree 1; "
                                              "use a first-order law")
            sd = sp.factor_terms(sp.simplify(sd))
            dname = a.get("derivative") or f"{r.surface}_d"
            surfaces[dname] = sd                                              # s4 = s3dot (3.24)
            sdd = time_derivative(ctl, sd, file, r.key)
            if not sdd.free_symbols & set(inputs):
                raise ModelError(file, r.key, f"d2{r.surface}/dt2 contains no input: relative degree > 2")
            equations[r.surface] = sdd
            values[r.surface] = finite_time_2(a.get("form", "homogeneous"), s, sd,
                                              a["beta_phi"], a["beta_rate"], a["gamma"],
                                              a.get("Ts"))                                  # (3.26)

    # Triangular order: repeatedly pick an equation with exactly one unsolved input.
    affine = {n: _affine(e, inputs, file, f"reaching.{n}") for n, e in equations.items()}
    order, solved, pending = [], [], list(equations)
    while pending:
        for n in pending:
            free = [u for u in inputs if u not in solved and affine[n][0][u] != 0]
            if len(free) == 1:
                order.append((n, free[0]))
                solved.append(free[0])
                pending.remove(n)
                break
            if not free:
                raise ModelError(file, f"reaching.{n}", "this surface's equation has no input left to solve for")
        else:
            raise ModelError(file, "solve", "the input solve is not triangular (coupled pivots); "
                                            "not supported")

    law_of = {r.surface: r for r in ctl.reaching}
    applied_sym = {u: sp.Symbol(f"{u}__applied", real=True) for u in inputs}
    raw, applied, pivots, robust = {}, {}, {}, {}
    for n, u in order:
        coeffs, rest = affine[n]
        pivot = coeffs[u]
        pivots[u] = pivot
        others = sum((coeffs[v] * applied_sym[v] for v in inputs if v != u), sp.Integer(0))
        denom = _guarded(ctl, pivot, varying, file, f"reaching.{n}")
        r = law_of[n]
        if r.law == "boundary_layer":
            sol, info = _robust_solve(ctl, r, pivot, rest + others, denom, varying)
            robust[n] = info
        else:
            sol = (values[n] - rest - others) / denom
        raw[u] = sol
        applied[u] = _limit(ctl, u, sol, applied_sym)
    # Substitute applied earlier inputs in order.
    subs = {}
    for n, u in order:
        raw[u] = raw[u].subs(subs)
        applied[u] = applied[u].subs(subs)
        subs[applied_sym[u]] = applied[u]
    for info in robust.values():
        for k in info:
            info[k] = info[k].subs(subs)
    physical = {}
    for p, e in ctl.input_map.items():
        physical[p] = e.subs({u: applied[u] for u in inputs}) if ctl.system_name != "model" else applied[p]
        if ctl.system_name != "model" and p in ctl.limits:
            lim = ctl.limits[p]
            physical[p] = lim * sat(physical[p] / lim)
    for r in ctl.reaching:
        if values.get(r.surface) is None:
            values[r.surface] = robust[r.surface]["law"]
    return SMCLaw(ctl, surfaces, order, applied, raw, physical, equations, pivots, robust, values)


def _guarded(ctl, pivot, varying, file, key):
    """The pivot with its vanishing factor guarded: c * guard(q, eps)."""
    if not (pivot.free_symbols & varying):
        return pivot
    for q, eps in ctl.singular.items():
        c = sp.simplify(pivot / q)
        if not (c.free_symbols & varying):
            return c * guard(q, eps)
    raise ModelError(file, key, f"the input solve divides by {pivot}, which can vanish; declare it "
                                "(or a state-free multiple of it) in [solve.singular] with a guard width")


def _limit(ctl, u, sol, applied_sym):
    """Saturate the solved input at its declared physical limit (model systems only here;
    PFL systems saturate the physical input and map back)."""
    if ctl.system_name == "model":
        if u in ctl.limits:
            lim = ctl.limits[u]
            return lim * sat(sol / lim)
        return sol
    # PFL: physical input depending on this new input only (diagonal input map)
    for p, e in ctl.input_map.items():
        dep = [v for v in ctl.inputs if e.diff(v) != 0]
        if dep == [u] and p in ctl.limits:
            lim = ctl.limits[p]
            phys = e.subs(u, sol)
            phys_sat = lim * sat(phys / lim)
            back = sp.solve(sp.Eq(e, sp.Symbol("_p")), u)[0]
            return back.subs(sp.Symbol("_p"), phys_sat)
    return sol


def _robust_solve(ctl, r, pivot, rest, denom, varying):
    """Boundary-layer law with gains from the parameter bounds (3.38)-(3.43), (3.52)-(3.56).

    With the declared scale ``m``: ``m sdot = b u - h``; the law is
    ``u = (h_hat - k sat(s/Phi)) / b_hat`` and the reaching condition
    ``s m sdot <= -m eta |s|`` holds for every parameter in the box when
    ``k = beta (H + m eta) + (beta - 1)|h_hat|``, ``H >= |h - h_hat|``,
    ``beta^-1 <= b/b_hat <= beta`` (Slotine & Li).
    """
    a = r.args
    scale = a.get("scale", sp.Integer(1))
    b = sp.factor(sp.expand(scale * pivot))
    h = -scale * rest
    s = ctl.surfaces[r.surface]
    params = [ctl.model.parameters[p] for p in ctl.uncertain]
    # H: first-order bound of |h - h_hat| over the declared box (3.56)
    H = sum((sp.Abs(sp.factor_terms(h.diff(p.symbol))) * p.uncertainty for p in params), sp.Integer(0))
    # beta from the bound of |b - b_hat| (3.55)
    Bd = sum((sp.Abs(sp.factor_terms(b.diff(p.symbol))) * p.uncertainty for p in params), sp.Integer(0))
    bden = denom * scale
    if Bd == 0:
        beta = sp.Integer(1)
    else:
        eps = next(iter(ctl.singular.values())) if ctl.singular else sp.Float(1e-6)
        margin = sp.Abs(b) - Bd
        # beta = |b_hat| / max(|b_hat| - Bd, 0), guarded: b/b_hat in [1 - r, 1 + r] with r = Bd/|b_hat|
        beta = sp.Abs(b) / guard((margin + sp.Abs(margin)) / 2, eps)
    if a.get("k", "auto") == "auto":
        k = beta * (H + scale * a["eta"]) + (beta - 1) * sp.Abs(h)
    else:
        k = a["k"]
    sol = (h - k * sat(s / a["phi"])) / bden
    info = {"b": b, "h": h, "H": H, "beta": beta, "k": k, "law": -k * sat(s / a["phi"]) / scale}
    return sol, info
