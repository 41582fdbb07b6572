"""Partial feedback linearisation derived from a declared change of coordinates.

For the USV (3.9)-(3.17): the new inputs are declared as the time derivatives
of chosen states (``u1 = omegadot``, ``u2 = vxdot``); the input transformation
(3.27)-(3.28) is *solved* from those definitions, the state equations of the
new coordinates ``z = Phi(x)`` are obtained by the chain rule
``zdot = (dPhi/dx) xdot`` and re-expressed in ``z`` through the inverse map,
and the declared abbreviations (``dr = d2/m22``, ``mr = m11/m22``) are
substituted.  Nothing of (3.17) is typed in.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import sympy as sp

from ..errors import ModelError
from .dynamics import ControlAffineSystem, control_affine


@dataclass(frozen=True)
class PFLForm:
    model: object                       # the model in the transform's variant
    name: str
    z: tuple[sp.Symbol, ...]            # new coordinates
    v: tuple[sp.Symbol, ...]            # new inputs (u1, u2)
    reference: tuple[sp.Symbol, ...]    # setpoint (xs, ys, psis)
    coordinates: sp.Matrix              # z = Phi(x, reference)
    inverse: dict                       # state symbol -> expression in z, reference
    zdot: sp.Matrix                     # state equations in z, v and the abbreviations (3.17)
    system: ControlAffineSystem         # zdot = F(z) + sum g_i v_i  (3.18)
    input_map: dict                     # physical input symbol -> expression in x, v (3.27)-(3.28)
    abbreviations: dict                 # abbreviation symbol -> expression in model parameters
    abbreviation_values: dict           # abbreviation symbol -> nominal value


def _solve_unique(eqs, unknowns, file, key, what):
    sols = sp.solve(eqs, unknowns, dict=True)
    if len(sols) != 1 or set(sols[0]) != set(unknowns):
        raise ModelError(file, key, f"cannot solve uniquely for {what} ({len(sols)} solutions)")
    return {k: sp.simplify(v) for k, v in sols[0].items()}


#: derived forms by (model file, variant, its TOML data, transform name); a few at most
_DERIVED: dict = {}


def _copy(form: PFLForm) -> PFLForm:
    """``form`` with fresh matrices and dictionaries (a caller may change its copy)."""
    sysm = form.system
    return dataclasses.replace(
        form, coordinates=form.coordinates.copy(), inverse=dict(form.inverse), zdot=form.zdot.copy(),
        system=dataclasses.replace(sysm, drift=sysm.drift.copy(), fields=tuple(g.copy() for g in sysm.fields)),
        input_map=dict(form.input_map), abbreviations=dict(form.abbreviations),
        abbreviation_values=dict(form.abbreviation_values))


def derive_pfl(model, name: str = "pfl") -> PFLForm:
    """The PFL form of ``model`` for its transform ``name``, derived once per model file content
    (the PFL bundle and every controller on the transform ask for it; the result is the same)."""
    key = None
    raw = getattr(model, "raw", None)
    if raw:         # a model read from a file (one built in memory is derived every time)
        try:
            key = (str(model.path), model.variant, name, json.dumps(raw, sort_keys=True, default=str))
        except (TypeError, ValueError, AttributeError):
            key = None
    hit = _DERIVED.get(key) if key is not None else None
    if hit is None:
        hit = _derive_pfl(model, name)
        if key is not None:
            if len(_DERIVED) >= 8:
                _DERIVED.clear()
            _DERIVED[key] = hit
    return _copy(hit)


def _derive_pfl(model, name: str) -> PFLForm:
    if name not in model.transforms:
        raise ModelError(model.path, "transforms", f"model has no transform {name!r}")
    tr = model.transforms[name]
    m = model.with_variant(tr.variant)
    file, key = m.path, tr.key
    x = tuple(m.x)
    u = tuple(m.u)
    rhs = dict(zip(x, m.rhs))

    # New inputs: v_i = d(state_i)/dt (3.9)-(3.10); solve for the physical inputs.
    v = tuple(nv.symbol for nv, _ in tr.new_inputs)
    defining = [sp.Eq(nv.symbol, rhs[target]) for nv, target in tr.new_inputs]
    input_map = _solve_unique(defining, list(u), file, f"{key}.new_inputs", "the physical inputs")

    # Closed-loop state equations in x under the input transformation.
    xdot = sp.Matrix([sp.simplify(rhs[s].subs(input_map)) for s in x])

    ref = tuple(r.symbol for r in tr.reference)
    z = tuple(zv.symbol for zv, _ in tr.coordinates)
    Phi = sp.Matrix([e for _, e in tr.coordinates])
    if tr.inverse:
        inverse = dict(tr.inverse)
    else:
        inverse = _solve_unique([sp.Eq(zi, e) for zi, e in zip(z, Phi)], list(x), file,
                                f"{key}.coordinates", "the states (declare [transforms.*.inverse])")
    # The inverse must be an inverse: Phi(inverse(z)) = z.
    for zi, e in zip(z, Phi):
        back = sp.simplify(e.subs(inverse) - zi)
        if back != 0:
            raise ModelError(file, f"{key}.inverse", f"is not the inverse of the coordinates: {zi} - Phi(inverse) = {back}")

    zdot = (Phi.jacobian(sp.Matrix(x)) * xdot).subs(inverse)
    zdot = zdot.applyfunc(lambda e: sp.simplify(sp.expand(e)))

    # Abbreviations (3.17): eliminate one parameter per abbreviation.
    abbrevs, values, elim = {}, {}, {}
    for p, expr in tr.abbreviations:
        others = set().union(*(e.free_symbols for q, e in tr.abbreviations if q is not p))
        own = sorted(expr.free_symbols - others, key=sp.default_sort_key)
        if not own:
            raise ModelError(file, f"{key}.abbreviations.{p.name}", "shares all its parameters with others")
        target = own[0]
        elim[target] = _solve_unique([sp.Eq(p.symbol, expr)], [target], file,
                                     f"{key}.abbreviations.{p.name}", str(target))[target]
        abbrevs[p.symbol] = expr
        values[p.symbol] = p.value
    if elim:
        zdot = zdot.subs(elim).applyfunc(lambda e: sp.factor_terms(sp.expand(sp.simplify(e))))
    leftover = (set().union(*(e.free_symbols for e in zdot))
                - set(z) - set(v) - set(abbrevs) - set(m.parameter_symbols))
    if leftover & set(x) or leftover & set(ref):
        raise ModelError(file, key, f"the z-dynamics still depend on {', '.join(sorted(map(str, leftover)))}")
    system = control_affine(f"{m.name}.{name}", zdot, z, v)
    return PFLForm(m, name, z, v, ref, Phi, inverse, zdot, system, input_map, abbrevs, values)
