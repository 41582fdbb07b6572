"""The USV sliding-mode laws as generated bundles.

* ``usv/setpoint_smc``  (3.20)-(3.29) from ``models/controllers/usv_setpoint.toml``,
  derived on the PFL form (:func:`nhgen.symbolic.pfl.derive_pfl`).
* any other controller file of the project: :func:`controller_bundle` (no Python).
  (The power-law-form setpoint trial is a study, ``studies/power_setpoint/``,
  outside the product registry.)
* ``usv/tracking_smc``  (3.33)-(3.56) from ``models/controllers/usv_tracking.toml``,
  derived on the model itself (power-law drag).

Both laws come out of :func:`nhgen.symbolic.smc.derive_smc`; nothing here is a
hand-typed control formula.  Gains are part of the ``params`` argument (nominal
values from the controller file), so one generated law serves every gain set.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import sympy as sp

from ..spec.ir import Argument, Bundle, FunctionSpec, Output
from ..spec.plugins import law
from .metadata import model_metadata
from .smc import derive_smc, load_controller


def _params_argument(model, ctl, exprs) -> Argument:
    free = set().union(*(sp.sympify(e).free_symbols for e in exprs))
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


def setpoint_function(path: str = "usv_setpoint", mode: str | None = None) -> FunctionSpec:
    ctl, L = setpoint_law(path, mode)
    m = ctl.model
    f, T = m.u
    phys = lambda e: L.to_physical(e)  # noqa: E731
    inputs = [phys(L.physical[f]), phys(L.physical[T])]
    surf_names = ["s1", "s2", "s3", "s4"]
    main = setpoint_law(path)[1]
    # function names carry the controller's suffix (setpoint_smc_power -> _power): the per-model
    # C amalgamation holds every bundle, so the names must differ between bundles
    suffix = ctl.name[len("setpoint_smc"):] if ctl.name.startswith("setpoint_smc") else f"_{ctl.name}"
    drag = (" on the power-law drag form (3.8) (s4 = s3dot carries dr (z4 - spow(z4, a2)))"
            if ctl.model.variant == "power" else "")
    surfaces = [phys(main.surfaces[n]) for n in surf_names]
    z5 = phys(ctl.states[4])
    outs = [*inputs, *surfaces, z5]
    state = Argument("state", tuple(m.x), "x, y, psi, vx, vy, omega")
    setp = Argument("setpoint", tuple(ctl.reference), "setpoint xs, ys, psis")
    fmax, tmax = m.limits["f_max"].value, m.limits["T_max"].value
    ranges = _ranges(m, ctl)
    xs, ys, psis = ctl.reference
    ranges.update({xs: (-2.5, 2.5), ys: (-2.5, 2.5), psis: (-3.1, 3.1),
                   m.symbol("omega"): (0.05, 1.5)})           # away from the guarded z5 = 0
    name, what = (("setpoint_law" + suffix, "USV setpoint sliding-mode law (3.20)-(3.29)" + drag + ": finite-time "
                   "reaching (3.21) and the Bhat-Bernstein law for (s3, s4) (3.26); the surge solve divides by "
                   "guard(z5, eps_z5)")
                  if mode is None else
                  ("surge_law" + suffix, "USV setpoint law" + drag + ", surge mode of the hybrid law near z5 = 0: "
                   "(3.21) and s2dot = -beta_s2 sgn(s2)|s2|^gamma1 for the surge surface (3.23)"))
    return FunctionSpec(
        name, (state, setp, _params_argument(m, ctl, outs)),
        (Output("input", tuple(inputs), ("f", "T"),
                "surge force and yaw moment (3.27)-(3.28), saturated at f_lim, T_lim",
                lower=(-fmax, -tmax), upper=(fmax, tmax), safe=(0.0, 0.0)),
         Output("surfaces", tuple(surfaces), tuple(surf_names), "s1 (3.20), s2, s3 (3.23), s4 = s3dot (3.24)",
                safe=(0.0, 0.0, 0.0, 0.0)),
         Output("pivot", (z5,), ("z5",), "z5 = omega, the pivot of the surge solve (3.26)", safe=(0.0,))),
        what, ranges)


def tracking_function(path: str = "usv_tracking") -> FunctionSpec:
    ctl, L = tracking_law(path)
    m = ctl.model
    f, T = m.u
    inputs = [L.physical[f], L.physical[T]]
    surfaces = [L.surfaces["s1"], L.surfaces["s2"]]
    sc = ctl.scope
    integrands = [ctl.integrals[s] for s in ctl.states[len(m.states):]]
    diag = [L.robust["s2"]["b"], L.robust["s1"]["k"], L.robust["s2"]["k"], sc["vrx"], sc["vry"]]
    outs = [*inputs, *surfaces, *integrands, *diag]
    state = Argument("state", tuple(m.x), "x, y, psi, vx, vy, omega")
    integ = Argument("integrals", tuple(ctl.integrals), "I1 = int e_vx dt (3.35), I2 = int e_vy dt (3.44)")
    target = Argument("target", tuple(s for jet in ctl.exogenous.values() for s in jet),
                      "target position (xt, yt) and its first three time derivatives")
    fmax, tmax = m.limits["f_max"].value, m.limits["T_max"].value
    ranges = _ranges(m, ctl)
    for jet in ctl.exogenous.values():
        ranges[jet[0]] = (-2.0, 2.0)
        for s in jet[1:]:
            ranges[s] = (-0.3, 0.3)
    for s in ctl.integrals:
        ranges[s] = (-0.2, 0.2)
    ranges[m.symbol("vx")] = (0.05, 0.6)
    return FunctionSpec(
        "tracking_law", (state, integ, target, _params_argument(m, ctl, outs)),
        (Output("input", tuple(inputs), ("f", "T"),
                "surge force (3.38) and yaw moment (3.52), saturated at f_lim, T_lim",
                lower=(-fmax, -tmax), upper=(fmax, tmax), safe=(0.0, 0.0)),
         Output("surfaces", tuple(surfaces), ("s1", "s2"), "surge (3.35) and lateral (3.44) surfaces",
                safe=(0.0, 0.0)),
         Output("integrands", tuple(integrands), ("e_vx", "e_vy"), "derivatives of I1, I2",
                safe=(0.0, 0.0)),
         Output("diagnostics", tuple(diag), ("b", "k1", "k2", "vrx", "vry"),
                "b (3.50), k1 (3.42), k2 (3.55), reference body velocities (3.33)-(3.34)",
                safe=(0.0, 0.0, 0.0, 0.0, 0.0))),
        "USV tracking sliding-mode law (3.33)-(3.56), power-law drag; reference (2.12) "
        "evaluated at the vessel position; T divides by guard(b, eps_b), b = m22 vrx - m11 vx (3.50)",
        ranges)


@law("usv", "setpoint_smc", requires=(("models", "usv.toml"), ("controllers", "usv_setpoint.toml")))
def usv_setpoint_smc() -> Bundle:
    ctl = setpoint_law()[0]
    return Bundle("usv", "setpoint_smc", (setpoint_function(), setpoint_function(mode="surge")),
                  "USV setpoint sliding-mode control, Section 3.3", model_metadata(ctl.model, ctl))


@law("usv", "tracking_smc", requires=(("models", "usv.toml"), ("controllers", "usv_tracking.toml")))
def usv_tracking_smc() -> Bundle:
    ctl = tracking_law()[0]
    return Bundle("usv", "tracking_smc", (tracking_function(),),
                  "USV trajectory-tracking sliding-mode control, Section 3.4", model_metadata(ctl.model, ctl))


def controller_bundle(path) -> Bundle:
    """The sliding-mode law of any controller file, with no Python written for it.

    One function ``<bundle>_law(state, [integrals], [target], [setpoint], params)``
    with the outputs ``input`` (the model's inputs, limited as the file's
    ``[solve] limits`` declare), ``surfaces`` (every surface, in file order) and,
    when the file declares ``[integrals]``, ``integrands`` (their time
    derivatives, for the caller to integrate).  The law is derived by
    :func:`nhgen.symbolic.smc.derive_smc` from the surfaces and reaching laws;
    divisions by a pivot that can vanish are guarded as the file's
    ``singular`` table declares.
    """
    ctl = load_controller(path)
    L = derive_smc(ctl)
    m = ctl.model
    phys = L.to_physical
    inputs = [phys(L.physical[u]) for u in m.u]
    snames = list(ctl.surfaces)
    surfaces = [phys(L.surfaces[n]) for n in snames]
    integ_syms = tuple(ctl.states[len(m.states):])
    integrands = [phys(ctl.integrals[s]) for s in integ_syms]
    outs = [*inputs, *surfaces, *integrands]
    args = [Argument("state", tuple(m.x), ", ".join(v.name for v in m.states))]
    if integ_syms:
        args.append(Argument("integrals", integ_syms, "integral states of the surfaces"))
    jets = tuple(s for jet in ctl.exogenous.values() for s in jet)
    if jets:
        args.append(Argument("target", jets, "exogenous signals and their time derivatives"))
    if ctl.reference:
        args.append(Argument("setpoint", tuple(ctl.reference), "setpoint"))
    args.append(_params_argument(m, ctl, outs))
    ranges = _ranges(m, ctl)
    for s in jets + tuple(ctl.reference):
        ranges.setdefault(s, (-1.0, 1.0))
    for s in integ_syms:
        ranges.setdefault(s, (-0.2, 0.2))
    lower = upper = None
    lim = [ctl.limits.get(u) for u in m.u]
    if all(v is not None for v in lim):
        vals = [float(sp.sympify(v).subs(ctl.gain_values()).subs(m.nominal())) for v in lim]
        lower, upper = tuple(-v for v in vals), tuple(vals)
    outputs = [Output("input", tuple(inputs), tuple(u.name for u in m.inputs), "the model's inputs",
                      lower=lower, upper=upper, safe=(0.0,) * len(inputs)),
               Output("surfaces", tuple(surfaces), tuple(snames), "sliding surfaces", safe=(0.0,) * len(surfaces))]
    if integ_syms:
        outputs.append(Output("integrands", tuple(integrands), tuple(f"d{s}" for s in integ_syms),
                              "time derivatives of the integral states", safe=(0.0,) * len(integrands)))
    fn = FunctionSpec(f"{ctl.name}_law", tuple(args), tuple(outputs),
                      f"sliding-mode law of {Path(str(ctl.file)).name}: " + (ctl.description or ctl.source or ""),
                      ranges)
    return Bundle(m.name, ctl.name, (fn,), ctl.description or f"sliding-mode control of {m.name}",
                  model_metadata(m, ctl))
