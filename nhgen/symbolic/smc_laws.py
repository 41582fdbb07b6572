"""Sliding-mode laws from controller files (no Python per law).

Every controller file of the project that names a model becomes a bundle
``<model>/<name>`` through :func:`controller_bundle`: the thesis laws
(``models/controllers/usv_setpoint.toml``, (3.20)-(3.29) on the PFL form with
its hybrid surge mode; ``models/controllers/usv_tracking.toml``, (3.33)-(3.56)
on the power-law model) exactly as a user's.  The laws come out of
:func:`nhgen.symbolic.smc.derive_smc`; nothing here is a hand-typed control
formula.  Gains are part of the ``params`` argument (nominal values from the
controller file), so one generated law serves every gain set.  (The
power-law-form setpoint trial is a study, ``studies/power_setpoint/``, outside
the product registry.)
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import sympy as sp

from ..errors import ModelError
from ..spec.ir import Argument, Bundle, FunctionSpec, Output
from ..spec.plugins import law
from ..spec.walk import free_symbols
from .metadata import model_metadata
from .smc import derive_smc, load_controller


def _params_argument(model, ctl, exprs) -> Argument:
    free = free_symbols(*exprs)          # each distinct node once (spec/walk.py)
    syms, vals = [], []
    for p in (*model.parameters.values(), *model.limits.values()):
        if p.symbol in free:
            syms.append(p.symbol)
            vals.append(p.value)
    for g in ctl.gains.values():
        if g.symbol in free:
            syms.append(g.symbol)
            vals.append(g.value)
    return Argument("params", tuple(syms), "model parameters (nominal) and controller gains",
                    is_parameters=True, nominal=tuple(vals))


def _ranges(model, ctl):
    out = {v.symbol: v.range for v in model.states if v.range is not None}
    for p in model.parameters.values():
        half = p.uncertainty or 0.01 * abs(p.value)
        out[p.symbol] = (p.value - half, p.value + half)
    for g in ctl.gains.values():
        out[g.symbol] = (0.9 * g.value, 1.1 * g.value) if g.value else (0.0, 0.01)
    return out


@lru_cache(maxsize=8)
def setpoint_law(path: str = "usv_setpoint", mode: str | None = None):
    """(controller, derived law) for the setpoint file (cached); ``mode="surge"`` is the hybrid surge mode."""
    ctl = load_controller(path, mode=mode)
    return ctl, derive_smc(ctl)


@lru_cache(maxsize=8)
def tracking_law(path: str = "usv_tracking"):
    ctl = load_controller(path)
    return ctl, derive_smc(ctl)


def _resolve_output(name, text, ctl, L, file, key):
    """An ``[outputs]`` value: a name of the file or model (``vrx``, ``z5``), or ``surface.quantity``
    of a boundary-layer reaching law (``s2.b``, ``s1.k``: (3.42), (3.50), (3.55))."""
    if not isinstance(text, str):
        raise ModelError(file, key, f"expected a name, got {text!r}")
    if "." in text:
        surf, q = text.split(".", 1)
        if surf not in L.robust or q not in L.robust[surf]:
            known = ", ".join(f"{s}.{k}" for s in L.robust for k in L.robust[s]) or "none"
            raise ModelError(file, key, f"{text!r} is not a quantity of a boundary-layer law (known: {known})")
        return L.robust[surf][q]
    if text in ctl.scope:
        return L.to_physical(ctl.scope[text])
    raise ModelError(file, key, f"unknown name {text!r}")


def _limit_value(ctl, m, text, file, key):
    if text in m.limits:
        return float(m.limits[text].value)
    if text in ctl.gains:
        return float(ctl.gains[text].value)
    raise ModelError(file, key, f"unknown limit {text!r} (model limits: {', '.join(m.limits) or 'none'}; or a gain)")


def _law_function(ctl, L, main, raw, mode, file) -> FunctionSpec:
    """One generated function of a controller file: the law of ``[reaching]`` (``mode`` None) or of
    ``[modes.<mode>.reaching]``, with the arguments and outputs the file declares."""
    m = ctl.model
    phys = L.to_physical
    outs_decl = dict(raw.get("outputs") or {})
    meta = raw["controller"]
    if mode is None:
        fname = meta.get("function", f"{ctl.name}_law")
        doc = meta.get("doc") or ctl.description or f"sliding-mode law of {Path(str(file)).name}"
    else:
        mdecl = raw["modes"][mode]
        fname = mdecl.get("function", f"{mode}_law")
        doc = mdecl.get("doc") or f"{mode} mode of {Path(str(file)).name}"
    inputs = [phys(L.physical[u]) for u in m.u]
    snames = list(main.surfaces)                       # every surface of the main law, derivative surfaces too
    surfaces = [main.to_physical(main.surfaces[n]) for n in snames]
    integ_syms = tuple(ctl.states[len(m.states):])
    integ_raw = raw.get("integrals") or {}
    integrands = [phys(ctl.integrals[s]) for s in integ_syms]
    integ_names = tuple(str(integ_raw.get(str(s))) if str(integ_raw.get(str(s), "")).isidentifier() else f"d{s}"
                        for s in integ_syms)
    # limits of the NONFINITE fallback: [outputs.input] limits, else each input's <input>_max of the model
    idecl = outs_decl.get("input", {})
    lims = dict(idecl.get("limits") or {})
    lower = upper = None
    names = [u.name for u in m.inputs]
    if lims or all(f"{n}_max" in m.limits for n in names):
        vals = [_limit_value(ctl, m, lims.get(n, f"{n}_max"), file, f"outputs.input.limits.{n}") for n in names]
        lower, upper = tuple(-v for v in vals), tuple(vals)
    outputs = [Output("input", tuple(inputs), tuple(names), idecl.get("doc", "the model's inputs"),
                      lower=lower, upper=upper, safe=(0.0,) * len(inputs)),
               Output("surfaces", tuple(surfaces), tuple(snames),
                      outs_decl.get("surfaces", {}).get("doc", "sliding surfaces"), safe=(0.0,) * len(surfaces))]
    if integ_syms:
        outputs.append(Output("integrands", tuple(integrands), integ_names,
                              outs_decl.get("integrands", {}).get("doc", "time derivatives of the integral states"),
                              safe=(0.0,) * len(integrands)))
    extra_exprs = []
    for oname, od in outs_decl.items():
        if oname in ("input", "surfaces", "integrands"):
            continue
        values = od.get("values") if isinstance(od, dict) else None
        if not isinstance(values, dict) or not values:
            raise ModelError(file, f"outputs.{oname}.values", "a table of component name = quantity")
        exprs = tuple(_resolve_output(c, v, ctl, main if mode is None else L, file, f"outputs.{oname}.values.{c}")
                      for c, v in values.items())
        extra_exprs += exprs
        outputs.append(Output(oname, exprs, tuple(values), od.get("doc", ""), safe=(0.0,) * len(exprs)))
    args = [Argument("state", tuple(m.x), ", ".join(v.name for v in m.states))]
    if integ_syms:
        args.append(Argument("integrals", integ_syms, meta.get("integrals_doc", "integral states of the surfaces")))
    jets = tuple(s for jet in ctl.exogenous.values() for s in jet)
    if jets:
        args.append(Argument("target", jets, meta.get("target_doc", "exogenous signals and their time derivatives")))
    if ctl.reference:
        args.append(Argument("setpoint", tuple(ctl.reference), meta.get("setpoint_doc", "setpoint")))
    args.append(_params_argument(m, ctl, [*inputs, *surfaces, *integrands, *extra_exprs]))
    ranges = _ranges(m, ctl)
    named = {str(s): s for s in (*m.x, *jets, *ctl.reference, *integ_syms)}
    for sname, rng in ((raw.get("verify") or {}).get("ranges") or {}).items():
        if sname not in named or not (isinstance(rng, list) and len(rng) == 2 and rng[0] < rng[1]):
            raise ModelError(file, f"verify.ranges.{sname}", "expected a state, target or setpoint name = [lo, hi]")
        ranges[named[sname]] = (float(rng[0]), float(rng[1]))
    for s in (*jets, *ctl.reference):
        ranges.setdefault(s, (-1.0, 1.0))
    for s in integ_syms:
        ranges.setdefault(s, (-0.2, 0.2))
    return FunctionSpec(fname, tuple(args), tuple(outputs), " ".join(str(doc).split()), ranges)


def controller_bundle(path) -> Bundle:
    """The sliding-mode law bundle of any controller file: nhgen's thesis laws and a user's alike.

    One function for ``[reaching]`` (``<name>_law``, or ``[controller] function``) and one per
    ``[modes.<mode>]`` of a hybrid law (``<mode>_law``, or ``[modes.<mode>] function``), each
    ``(state, [integrals], [target], [setpoint], params)`` with the outputs ``input`` (the
    model's inputs; the NONFINITE fallback clamps to ``[outputs.input] limits``, else to the
    model's ``<input>_max``), ``surfaces`` (every surface of the main law, in file order, with
    derivative surfaces such as s4 = s3dot), ``integrands`` (with ``[integrals]``), and every
    further ``[outputs.<name>] values`` table (names of the file, or ``surface.quantity`` of a
    boundary-layer law).  ``[verify] ranges`` sets the random-point ranges of ``nhgen verify``.
    The law is derived by :func:`nhgen.symbolic.smc.derive_smc` from the surfaces and reaching
    laws; a pivot that can vanish is guarded as ``[solve] singular`` declares.
    """
    from .smc import resolve_controller_path
    from ..model.load import read_toml

    file = resolve_controller_path(path)
    raw = read_toml(file)
    ctl = load_controller(file)
    main = derive_smc(ctl)
    fns = [_law_function(ctl, main, main, raw, None, file)]
    for mode in (raw.get("modes") or {}):
        mctl = load_controller(file, mode=mode)
        fns.append(_law_function(mctl, derive_smc(mctl), main, raw, mode, file))
    m = ctl.model
    doc = raw["controller"].get("bundle_doc") or ctl.description or f"sliding-mode control of {m.name}"
    return Bundle(m.name, ctl.name, tuple(fns), doc, model_metadata(m, ctl), _supervisor(raw, ctl, fns, file))


def _supervisor(raw, ctl, fns, file) -> dict:
    """``[hybrid.switch]``: the mode switch of a hybrid law, generated as ``hybrid_step``."""
    sw = (raw.get("hybrid") or {}).get("switch")
    if sw is None:
        return {}
    key = "hybrid.switch"
    if not isinstance(sw, dict):
        raise ModelError(file, key, "expected a table (mode, quantity, threshold)")
    unknown = sorted(set(sw) - {"mode", "quantity", "threshold"})
    if unknown:
        raise ModelError(file, f"{key}.{unknown[0]}", "unknown key (allowed: mode, quantity, threshold)")
    modes = raw.get("modes") or {}
    mode = sw.get("mode")
    if mode not in modes:
        raise ModelError(file, f"{key}.mode", f"{mode!r} is not a mode of [modes] (declared: {', '.join(modes) or 'none'})")
    main = fns[0]
    q = sw.get("quantity")
    if not isinstance(q, str) or "." not in q:
        raise ModelError(file, f"{key}.quantity", "expected OUTPUT.COMPONENT of the main law, e.g. \"pivot.z5\"")
    oname, comp = q.split(".", 1)
    out = next((o for o in main.outputs if o.name == oname), None)
    if out is None or comp not in out.names:
        known = ", ".join(f"{o.name}.{c}" for o in main.outputs for c in o.names)
        raise ModelError(file, f"{key}.quantity", f"{q!r} is not an output of {main.name} (known: {known})")
    thr = sw.get("threshold")
    if thr not in ctl.gains:
        raise ModelError(file, f"{key}.threshold", f"{thr!r} is not a gain of this file")
    mode_fn = fns[1 + list(modes).index(mode)].name
    return {"main": main.name, "mode": mode_fn, "output": oname, "component": list(out.names).index(comp),
            "threshold": thr, "doc": f"{mode_fn} while |{comp}| < {thr}, else {main.name}; each mode held "
                                     "for at least dwell_steps calls"}
