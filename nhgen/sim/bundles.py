"""The generated bundles the simulator runs, loaded once per project through :mod:`nhgen.runtime`."""
from __future__ import annotations

from functools import lru_cache

from .. import project
from ..runtime import load_bundle

__all__ = ["bundle", "LAW_SOURCE"]

#: (model, bundle) -> where its code came from ("generated": the manifest-checked numpy module)
LAW_SOURCE: dict[tuple[str, str], str] = {}


def generated_root():
    return project.current().generated


@lru_cache(maxsize=None)
def _load(root, model: str, name: str):
    return load_bundle(model, name, root=root)


def bundle(model: str, name: str):
    """The runtime bundle ``model/name`` (numpy backend) of the current project, loaded once."""
    b = _load(generated_root(), model, name)
    LAW_SOURCE[(model, name)] = "generated"
    return b
