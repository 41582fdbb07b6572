"""Controllability analysis of a model: the rank condition and Brockett's test.

``check_model("usv")`` returns the record printed by ``nhgen check``.  Which
system is analysed is declared in the model's ``[checks]`` table: the model's
own equations (``system = "model"``) or a declared transform such as the USV's
PFL form (``system = "pfl"``, (3.18)-(3.19)).
"""
from __future__ import annotations

import sympy as sp

from .errors import ModelError
from .model import load_model
from .symbolic.dynamics import model_system
from .symbolic.lie import accessibility, brockett
from .symbolic.pfl import derive_pfl


def analysed_system(model):
    """The control-affine system named by ``[checks] system``."""
    which = model.checks.get("system", "model")
    if which == "model":
        return model_system(model)
    return derive_pfl(model, which).system


def check_model(name_or_path, depth: int | None = None) -> dict:
    model = load_model(name_or_path)
    checks = model.checks
    system = analysed_system(model)
    depth = depth or checks.get("bracket_depth", 3)
    acc = accessibility(system, depth)
    n = system.dimension
    record = {
        "model": model.name,
        "file": str(model.path),
        "system": checks.get("system", "model"),
        "variant": model.with_variant(model.transforms[checks["system"]].variant).variant
        if checks.get("system", "model") != "model" else model.variant,
        "state_dimension": n,
        "states": [str(s) for s in system.states],
        "inputs": [str(u) for u in system.inputs],
        "bracket_depth": depth,
        "brackets_evaluated": acc.evaluated,
        "accessibility_rank": acc.rank,
        "accessible": acc.accessible,
        "brackets": [b.label for b in acc.basis],
        "bracket_fields": {b.label: [sp.sstr(e) for e in b.field] for b in acc.basis},
        "determinant": sp.sstr(acc.determinant) if acc.determinant is not None else None,
        "rank_drop_set": [f"{sp.sstr(f)} = 0" for f in acc.rank_drop],
        "fields_undefined_where": [f"{sp.sstr(f)} = 0" for f in acc.undefined],
    }
    eqm = checks.get("equilibrium")
    if eqm is None:
        eqm = {str(s): 0 for s in (*system.states, *system.inputs)}
    try:
        br = brockett(system, eqm)
    except ValueError as exc:
        raise ModelError(model.path, "checks.equilibrium", str(exc)) from None
    reason = br.reason
    record["brockett_necessary_condition"] = br.holds
    record["brockett_reason"] = reason
    failures = []
    if not acc.accessible:
        failures.append(f"accessibility rank {acc.rank} < {n}")
    if "expect_rank" in checks and checks["expect_rank"] != acc.rank:
        failures.append(f"expected rank {checks['expect_rank']}, got {acc.rank}")
    if "expect_brockett" in checks and checks["expect_brockett"] != br.holds:
        failures.append(f"expected Brockett's condition {checks['expect_brockett']}, got {br.holds}")
    record["failures"] = failures
    record["ok"] = not failures
    return record
