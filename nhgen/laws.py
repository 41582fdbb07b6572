"""Registry of derived laws: what ``nhgen derive MODEL`` generates.

Three sources, in this order:

1. **Data.**  Every model file of the project gets a ``dynamics`` bundle (the
   right-hand side, the control-affine drift and input matrix, and the
   Jacobians; :func:`nhgen.symbolic.dynamics_laws.generic_dynamics`) unless a
   law below already provides one; every controller file of the project that
   names a model gets its sliding-mode law bundle
   (:func:`nhgen.symbolic.smc_laws.controller_bundle`).  No Python is needed
   for a new vehicle.
2. **Plug-ins.**  Laws that truly need Python are modules listed in the
   ``nhgen.laws`` entry-point group (``[project.entry-points."nhgen.laws"]``
   in a package's ``pyproject.toml``).  nhgen's own thesis laws come in this
   way.  A module registers bundles with::

       from nhgen.spec.plugins import law

       @law("usv", "setpoint_smc")
       def usv_setpoint_smc() -> Bundle: ...

3. A law applies to a project only when the files it derives from are there
   (``requires``: by default the model file ``<models>/<model>.toml``).
"""
from __future__ import annotations

import importlib
import importlib.metadata
from typing import Callable

from .spec.ir import Bundle

ENTRY_POINT_GROUP = "nhgen.laws"


from .spec.plugins import PLUGINS as _PLUGINS, Law, law  # noqa: F401  (law: the decorator, re-exported)
_loaded = False


def _load_plugins() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for ep in sorted(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        importlib.import_module(ep.value.split(":")[0])


def _applies(entry: Law, project) -> bool:
    return all((getattr(project, key) / name).is_file() for key, name in entry.requires)


def registry(project=None) -> dict[str, dict[str, Callable[[], Bundle]]]:
    """model -> bundle -> derivation function, for the current project."""
    from . import project as _project

    proj = project or _project.current()
    _load_plugins()
    out: dict[str, dict[str, Callable[[], Bundle]]] = {}
    for (model, bundle), entry in _PLUGINS.items():
        if _applies(entry, proj):
            out.setdefault(model, {})[bundle] = entry.build
    for path in sorted(proj.models.glob("*.toml")):
        name = path.stem
        bundles = out.setdefault(name, {})
        if "dynamics" not in bundles and not _has_dynamics(bundles):
            bundles["dynamics"] = _generic_dynamics(name)
    for model, bundle, path in _controller_files(proj):
        out.setdefault(model, {}).setdefault(bundle, _controller_bundle(path))
    return {m: dict(sorted(b.items())) for m, b in sorted(out.items()) if b}


def _has_dynamics(bundles) -> bool:
    # the thesis robot's kinematics bundle is its dynamics bundle
    return "kinematics" in bundles


def _generic_dynamics(name: str):
    def build() -> Bundle:
        from .symbolic.dynamics_laws import generic_dynamics
        return generic_dynamics(name)
    return build


def _controller_bundle(path):
    def build() -> Bundle:
        from .symbolic.smc_laws import controller_bundle
        return controller_bundle(path)
    return build


def _controller_files(proj):
    """(model, bundle, path) of every controller file naming a model, except those a plug-in derives."""
    from .model.load import read_toml

    claimed = {(m, b) for (m, b) in _PLUGINS}
    out = []
    if not proj.controllers.is_dir():
        return out
    for path in sorted(proj.controllers.glob("*.toml")):
        data = read_toml(path)
        ctl = data.get("controller") if isinstance(data, dict) else None
        if not isinstance(ctl, dict) or "model" not in ctl or "surfaces" not in data:
            continue   # not a sliding-mode controller file (e.g. Kanayama gains)
        model, bundle = str(ctl["model"]), str(ctl.get("name", path.stem))
        if (model, bundle) in claimed or ctl.get("plugin", False):
            continue
        if ctl.get("study", False):
            continue   # trials stay out of the product registry (see docs/architecture.md)
        out.append((model, bundle, path))
    return out
