"""Controllability analysis of a model: accessibility, strong accessibility and Brockett's test.

``check_model("usv")`` returns the record printed by ``nhgen check``.  Which
system is analysed is declared in the model's ``[checks]`` table: the model's
own equations (``system = "model"``) or a declared transform such as the USV's
PFL form (``system = "pfl"``, (3.18)-(3.19)).  Definitions and decision rules:
``docs/check.md``.
"""
from __future__ import annotations

import time

import sympy as sp

from .errors import ArgumentError, ModelError
from .model import load_model
from .model.expr import parse_expr
from .symbolic import lie
from .symbolic.dynamics import bounded_simplify, is_zero, model_system, step, time_budget
from .symbolic.lie import accessibility, brockett, canonical
from .symbolic.pfl import derive_pfl

#: Models with more states are refused: the symbolic search grows too fast.
MAX_STATES = 16
#: Default time budget of one model's check, in seconds (``nhgen check --timeout``).
DEFAULT_TIMEOUT = 120.0


def analysed_system(model):
    """The control-affine system named by ``[checks] system``."""
    return _analysed(model)[0]


def _analysed(model):
    """The system, and the nominal values of every parameter it may contain (by name)."""
    which = model.checks.get("system", "model")
    nominal = {p.name: p.value for p in model.parameters.values()}
    if which == "model":
        return model_system(model), nominal
    form = derive_pfl(model, which)
    nominal.update({p.name: p.value for p in form.model.parameters.values()})
    nominal.update({str(k): v for k, v in form.abbreviation_values.items()})
    return form.system, nominal


def _params_of(system, nominal_by_name) -> dict:
    syms = set().union(*(sp.sympify(e).free_symbols for e in
                         [*system.drift, *(e for g in system.fields for e in g)]))
    return {s: nominal_by_name[str(s)] for s in syms if str(s) in nominal_by_name}


def _fmt_eq(f) -> str:
    return f"{sp.sstr(f)} = 0"


def parse_rank_drop(texts, system, params, file, key="checks.expect_rank_drop") -> set:
    """``["z5 = 0 and z6 = 0", ...]`` as a set of components, each a frozenset of canonical equations."""
    scope = {str(s): s for s in system.states}
    scope.update({str(p): p for p in params})
    out = set()
    for i, text in enumerate(texts):
        k = f"{key}[{i}]"
        if not isinstance(text, str) or not text.strip():
            raise ModelError(file, k, f"expected a string such as \"x3 = 0\", got {text!r}")
        eqs = []
        for part in text.split(" and "):
            sides = part.split("=")
            if len(sides) != 2 or not sides[0].strip() or not sides[1].strip():
                raise ModelError(file, k, f"expected equations 'lhs = rhs' joined by ' and ', got {text!r}")
            lhs, rhs = (parse_expr(sd.strip(), scope, file, k) for sd in sides)
            e = lhs - rhs
            if not (e.free_symbols & set(system.states)):
                raise ModelError(file, k, f"{part.strip()!r} does not involve a state "
                                          f"({', '.join(map(str, system.states))})")
            eqs.append(canonical(e))
        out.add(frozenset(eqs))
    return out


def _point(model, system, checks, point_arg):
    """The point of the rank-at-a-point report and of Brockett's test: (values, declared-by)."""
    if point_arg is not None:
        names = {str(s) for s in (*system.states, *system.inputs)}
        for k in point_arg:
            if k not in names:
                raise ArgumentError("--point", f"unknown name {k!r} (the analysed system has "
                                               f"{', '.join(sorted(names))})")
        values = {str(s): 0 for s in system.inputs}
        values.update(point_arg)
        missing = [str(s) for s in system.states if str(s) not in values]
        if missing:
            raise ArgumentError("--point", f"gives no value for {', '.join(missing)}")
        ranges = {v.name: v.range for v in (*model.states, *model.inputs)} if checks.get("system", "model") == "model" else {}
        for k, val in values.items():
            r = ranges.get(k)
            if r and not r[0] <= val <= r[1]:
                raise ArgumentError("--point", f"{k} = {val:g} is outside its range [{r[0]:g}, {r[1]:g}]")
        return values, "--point"
    eqm = checks.get("equilibrium")
    if eqm is not None:
        return dict(eqm), "checks.equilibrium"
    return {str(s): 0 for s in (*system.states, *system.inputs)}, None


def _nominal_undefined(model, system, params):
    """Denominators of the fields that vanish at the nominal parameter values."""
    problems = []
    sub = {s: sp.nsimplify(float(v), rational=True) for s, v in params.items()}
    zero = sorted(str(s) for s, v in params.items() if v == 0)
    seen = set()
    exprs = [*system.drift, *(e for g in system.fields for e in g), *model.rhs]
    msub = {p.symbol: sp.nsimplify(float(p.value), rational=True) for p in model.parameters.values()}
    for e in exprs:
        den = sp.denom(sp.together(sp.sympify(e)))
        if den.is_number:
            continue
        d0 = den.xreplace(sub).xreplace(msub)
        if is_zero(d0) is True and sp.sstr(den) not in seen:
            seen.add(sp.sstr(den))
            hits = sorted(str(s) for s in den.free_symbols if str(s) in zero)
            problems.append(f"the fields are undefined at the nominal parameters: the denominator {sp.sstr(den)} "
                            f"vanishes ({', '.join(f'{z} = 0' for z in hits) or 'for every state'})")
    return problems


def _nominal_ranks(system, params, acc):
    """The generic ranks with the parameters at their nominal values (a zero value can kill them)."""
    problems = []
    sub = {s: sp.nsimplify(float(v), rational=True) for s, v in params.items()}
    zero = sorted(str(s) for s, v in params.items() if v == 0)
    ranks = []
    for filt in (acc.full, acc.strong):
        pts = lie._Points(lie._symbols_of(system), fixed=sub, seed=5,
                          check=[list(system.drift) + [e for g in system.fields for e in g]])
        r = lie._generic_rank(filt.fields, getattr(filt, "_values", None) or
                              lie._FieldValues(lie._symbols_of(system)), pts)
        ranks.append(r)
        if r < filt.rank:
            problems.append(f"at the nominal parameters the {filt.kind} rank is {r}, not {filt.rank}"
                            + (f" ({', '.join(f'{z} = 0' for z in zero)})" if zero else ""))
    return problems, ranks[0], ranks[1]


def _actuator_check(model):
    act = model.actuators
    if not act or not act.get("map"):
        return None, []
    a_syms = list(act["inputs"])
    names = [i.name for i in model.inputs if i.name in act["map"]]
    F = sp.Matrix([act["map"][k] for k in names])
    J = F.jacobian(sp.Matrix(a_syms))
    step("actuator map")
    det = bounded_simplify(J.det(method="berkowitz"))
    info = {"inputs": names, "actuators": [str(a) for a in a_syms], "determinant": sp.sstr(det)}
    failures = []
    if is_zero(det) is True:
        failures.append(f"the actuator map is singular: det d({', '.join(names)})/d({', '.join(map(str, a_syms))}) "
                        "= 0, the inputs cannot be produced independently")
    else:
        nom = {p.symbol: sp.nsimplify(float(p.value), rational=True) for p in model.parameters.values()}
        d0 = bounded_simplify(det.xreplace(nom))
        if is_zero(d0) is True:
            failures.append(f"the actuator map is singular at the nominal parameters: det = {sp.sstr(det)} = 0")
    info["singular"] = bool(failures)
    return info, failures


def check_model(name_or_path, depth: int | None = None, point: dict | None = None,
                timeout: float | None = DEFAULT_TIMEOUT, progress=None) -> dict:
    """The check record of one model.  ``point`` (name -> value) replaces ``checks.equilibrium``."""
    t0 = time.monotonic()
    model = load_model(name_or_path)
    checks = model.checks
    with time_budget(timeout, f"check {model.name}"):
        step("the analysed system")
        system, nominal = _analysed(model)
        n = system.dimension
        if n > MAX_STATES:
            raise ModelError(model.path, "states", f"{n} states: the check is limited to {MAX_STATES}")
        params = _params_of(system, nominal)
        if depth is not None and depth > lie.MAX_DEPTH:
            raise ArgumentError("--depth", f"at most {lie.MAX_DEPTH} (the search stops at full rank), got {depth}")
        depth = depth or checks.get("bracket_depth", max(3, n))
        expected_drop = None
        if "expect_rank_drop" in checks:
            expected_drop = parse_rank_drop(checks["expect_rank_drop"], system, params, model.path)
        pt_values, pt_from = _point(model, system, checks, point)
        nominal_problems = _nominal_undefined(model, system, params)
        try:
            br = brockett(system, pt_values, params)
        except ValueError as exc:
            raise ModelError(model.path, "checks.equilibrium", str(exc)) from None
        if nominal_problems and br.status == "undefined":
            br.reason = "the fields are undefined at the nominal parameters: no verdict"
        elif pt_from is not None and br.status in ("undefined", "not_equilibrium"):
            msg = br.reason.replace(": no verdict", "")
            if pt_from == "--point":
                br.reason = f"{msg} (--point): no verdict"
            else:
                raise ModelError(model.path, pt_from, f"{msg}; Brockett's test needs an equilibrium "
                                                      "where the fields are defined")
        acc = accessibility(system, depth, pt_values, progress, {str(k): v for k, v in params.items()})
        nominal_rank = nominal_strong = None
        if not nominal_problems:
            more, nominal_rank, nominal_strong = _nominal_ranks(system, params, acc)
            nominal_problems += more
        actuator, actuator_failures = _actuator_check(model)

    strong, full = acc.strong, acc.full
    sysname = checks.get("system", "model")
    record = {
        "model": model.name,
        "file": str(model.path),
        "system": sysname,
        "variant": model.with_variant(model.transforms[sysname].variant).variant
        if sysname != "model" else model.variant,
        "state_dimension": n,
        "states": [str(s) for s in system.states],
        "inputs": [str(u) for u in system.inputs],
        "drift_free": full is strong,
        "bracket_depth": depth,
        "depth_reached": max(strong.depth_reached, full.depth_reached),
        "brackets_evaluated": acc.evaluated,
        # accessibility: the Lie algebra of {F, g1..gm}
        "accessibility_rank": full.rank,
        "accessible": full.full,
        "accessibility_growth": full.trimmed_growth,
        "accessibility_complete": full.complete,
        "accessibility_stop": full.stop_reason,
        "accessibility_rank_drop_set": [c.text for c in full.rank_drop if not c.possible],
        # strong accessibility: the ideal of the g's, the rank condition of (3.19)
        "strong_accessibility_rank": strong.rank,
        "strongly_accessible": strong.full,
        "growth": strong.trimmed_growth,
        "degree_of_nonholonomy": len(strong.trimmed_growth) if strong.full else None,
        "strong_accessibility_complete": strong.complete,
        "strong_accessibility_stop": strong.stop_reason,
        "brackets": [b.label for b in strong.basis],
        "bracket_fields": {b.label: [sp.sstr(e) for e in b.field] for b in strong.basis},
        "determinant": sp.sstr(strong.determinant) if strong.determinant is not None else None,
        "rank_drop_set": [c.text for c in strong.rank_drop if not c.possible],
        "rank_drop_possible": [c.text for c in strong.rank_drop if c.possible],
        "fields_undefined_where": [_fmt_eq(f) for f in strong.undefined],
        "point": {k: float(v) for k, v in pt_values.items()},
        "point_from": pt_from or "default (all zero)",
        "point_strong_accessibility_rank": strong.point_rank,
        "point_accessibility_rank": full.point_rank,
        "point_growth": strong.point_growth,
        "nominal_accessibility_rank": nominal_rank,
        "nominal_strong_accessibility_rank": nominal_strong,
        "nominal_problems": nominal_problems,
        "actuator_map": actuator,
        "brockett_necessary_condition": br.holds,
        "brockett_reason": br.reason,
        "brockett_status": br.status,
        "brockett_method": br.method,
        "brockett_direction": [sp.sstr(w) for w in br.direction] if br.direction else None,
    }
    failures, expectations = [], {}

    def expect(key, got, declared, ok=None, text=None):
        holds = (got == declared) if ok is None else ok
        expectations[key] = {"declared": declared, "got": got, "holds": holds}
        if not holds:
            failures.append(text or f"{key}: declared {declared!r}, got {got!r}")

    if "expect_accessible" in checks:
        dec = checks["expect_accessible"]
        proven = full.complete or full.full
        expect("expect_accessible", full.full, dec, ok=(full.full == dec and proven),
               text=(f"declared accessible = {str(dec).lower()}, got rank {full.rank} of {n}"
                     + ("" if proven else f" ({full.stop_reason})")))
    elif "expect_rank" not in checks and not full.full:
        failures.append(f"not accessible: rank {full.rank} < {n} ({full.stop_reason})")
    if "expect_rank" in checks:
        expect("expect_rank", full.rank, checks["expect_rank"],
               text=f"declared rank {checks['expect_rank']}, got accessibility rank {full.rank}")
    if "expect_strongly_accessible" in checks:
        dec = checks["expect_strongly_accessible"]
        proven = strong.complete or strong.full
        expect("expect_strongly_accessible", strong.full, dec, ok=(strong.full == dec and proven),
               text=(f"declared strongly accessible = {str(dec).lower()}, got rank {strong.rank} of {n}"
                     + ("" if proven else f" ({strong.stop_reason})")))
    if expected_drop is not None:
        got = {c.key for c in strong.rank_drop if not c.possible}
        undecided = [c.text for c in strong.rank_drop if c.possible]
        ok = got == expected_drop and not undecided and strong.full
        expect("expect_rank_drop", record["rank_drop_set"], list(checks["expect_rank_drop"]), ok=ok,
               text=(f"declared rank drop {list(checks['expect_rank_drop'])}, got {record['rank_drop_set']}"
                     + (f" and undecided {undecided}" if undecided else "")
                     + ("" if strong.full else f" (rank {strong.rank} < {n}: no drop set)")))
    if "expect_growth" in checks:
        dec = list(checks["expect_growth"])
        ok = strong.trimmed_growth == dec and (strong.complete or strong.full)
        expect("expect_growth", strong.trimmed_growth, dec, ok=ok,
               text=f"declared growth {dec}, got {strong.trimmed_growth}"
                    + ("" if strong.complete or strong.full else f" ({strong.stop_reason})"))
    if "expect_brockett" in checks:
        dec = checks["expect_brockett"]
        expect("expect_brockett", br.holds, dec,
               text=(f"declared Brockett's condition {'holds' if dec else 'fails'}, got "
                     + ({True: "holds", False: "fails"}.get(br.holds, "no verdict") + f" ({br.reason})")))
    failures += nominal_problems + actuator_failures
    record["expectations"] = expectations
    record["failures"] = failures
    record["ok"] = not failures
    record["elapsed_s"] = round(time.monotonic() - t0, 3)
    return record
