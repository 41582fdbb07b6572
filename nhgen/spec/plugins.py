"""The law plug-in table: ``@law(model, bundle)`` registers a derivation (no other nhgen import).

Derivation modules (nhgen's own thesis laws, or a user's package listed in the
``nhgen.laws`` entry-point group) decorate their bundle builders with
:func:`law`; :func:`nhgen.laws.registry` assembles the table with the laws
that come from data.  Keeping the table here, in the leaf package, lets
derivation modules register without importing the registry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Law:
    model: str
    bundle: str
    build: Callable
    #: project files the law derives from, as (project path key, file name)
    requires: tuple[tuple[str, str], ...]


PLUGINS: dict[tuple[str, str], Law] = {}


def law(model: str, bundle: str, requires: tuple[tuple[str, str], ...] | None = None):
    """Register ``fn() -> Bundle`` as bundle ``bundle`` of model ``model``."""

    def deco(fn):
        req = requires if requires is not None else (("models", f"{model}.toml"),)
        PLUGINS[(model, bundle)] = Law(model, bundle, fn, tuple(req))
        return fn

    return deco
