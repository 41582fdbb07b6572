"""Registry of derived laws: what ``nhgen derive MODEL`` generates.

Adding a law is a few lines in the module that derives it::

    from nhgen.laws import law

    @law("usv", "setpoint_smc")
    def usv_setpoint_smc() -> Bundle:
        ...derive from models/usv.toml and models/controllers/usv_setpoint.toml...

and, if the module is new, one line in ``LAW_MODULES`` below.
"""
from __future__ import annotations

import importlib
from typing import Callable

from .codegen.spec import Bundle

#: Modules that register laws (imported lazily by :func:`registry`).
LAW_MODULES = [
    "nhgen.symbolic.dynamics_laws",
    "nhgen.symbolic.smc_laws",
    "nhgen.symbolic.robot_laws",
]

_REGISTRY: dict[str, dict[str, Callable[[], Bundle]]] = {}
_loaded = False


def law(model: str, bundle: str):
    """Register ``fn() -> Bundle`` as bundle ``bundle`` of model ``model``."""

    def deco(fn):
        _REGISTRY.setdefault(model, {})[bundle] = fn
        return fn

    return deco


def registry() -> dict[str, dict[str, Callable[[], Bundle]]]:
    global _loaded
    if not _loaded:
        for mod in LAW_MODULES:
            importlib.import_module(mod)
        _loaded = True
    return {m: dict(sorted(b.items())) for m, b in sorted(_REGISTRY.items())}
