"""What a bundle's manifest says about its symbols and data (no file I/O).

:func:`model_metadata` turns a parsed model (and controller) into the plain
JSON values of a :class:`nhgen.spec.ir.Bundle`'s ``metadata``: per symbol the
unit, range, nominal value, uncertainty bound, source and description, and the
numeric data the runtime needs without SymPy (limits, the actuator thrust
table, a controller's gains and hybrid-supervisor settings).
"""
from __future__ import annotations

import math


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if v not in (None, "")}


def _json_value(v):
    """A TOML value as JSON (nested tables and lists kept), or None if it holds a non-finite number."""
    if isinstance(v, bool) or isinstance(v, str) or isinstance(v, int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        items = [_json_value(x) for x in v]
        return None if any(x is None for x in items) else items
    if isinstance(v, dict):
        items = {str(k): _json_value(x) for k, x in v.items()}
        return None if any(x is None for x in items.values()) else items
    return None


def _bound(x):
    return float(x) if math.isfinite(x) else None   # JSON has no infinity: null is unbounded


def _finite(v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def model_metadata(model, controller=None) -> dict:
    symbols: dict[str, dict] = {}
    for kind, items in (("state", model.states), ("input", model.inputs)):
        for v in items:
            symbols[str(v.symbol)] = _clean({"kind": kind, "unit": v.unit, "doc": v.description,
                                             "range": list(v.range) if v.range else None,
                                             "angle": True if v.angle else None})
    for kind, table in (("parameter", model.parameters), ("limit", model.limits)):
        for p in table.values():
            symbols[str(p.symbol)] = _clean({"kind": kind, "unit": p.unit, "nominal": float(p.value),
                                             "uncertainty": float(p.uncertainty) if p.uncertainty else None,
                                             "source": p.source, "doc": p.description})
    data: dict = {
        "model": {"name": model.name, "title": model.title, "variant": model.variant,
                  "states": [v.name for v in model.states], "inputs": [v.name for v in model.inputs],
                  "angles": [v.name for v in model.states if v.angle]},
        "limits": {k: float(p.value) for k, p in model.limits.items()},
    }
    act = dict(model.actuators or {})
    table = act.get("thrust_table")
    if isinstance(table, dict):
        data["thrust_table"] = {k: [float(x) for x in v] for k, v in table.items()
                                if isinstance(v, (list, tuple)) and all(_finite(x) is not None for x in v)}
    if controller is not None:
        for g in controller.gains.values():
            lo, hi, lc, hc = g.interval
            symbols[str(g.symbol)] = _clean({"kind": "gain", "unit": g.unit, "nominal": float(g.value),
                                             "doc": g.description,
                                             "interval": [_bound(lo), _bound(hi), bool(lc), bool(hc)]})
        data["controller"] = {"name": controller.name, "gains": {k: float(g.value) for k, g in controller.gains.items()}}
        hybrid = {k: _json_value(v) for k, v in (controller.hybrid or {}).items()}
        hybrid = {k: v for k, v in hybrid.items() if v is not None}
        if hybrid:
            data["controller"]["hybrid"] = hybrid
    return {"symbols": symbols, "data": data}
