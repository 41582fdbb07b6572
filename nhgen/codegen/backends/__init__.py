"""One folder per target language, each described by a :class:`Backend`.

Every backend consumes the same :class:`nhgen.codegen.expr.FlatFunction` list
(CSE and guard extraction already done) and prints it with its templates under
``nhgen/templates/<templates>/``.  **Adding a language is one folder here**
whose ``__init__`` defines ``BACKEND = Backend(...)`` (and its templates
folder); :func:`backends` finds it, and ``nhgen derive`` renders it.

The protocol:

* ``name``            the backend's name (``numpy``, ``casadi``, ``c``)
* ``templates``       its folder under ``nhgen/templates``
* ``default_config``  () -> the config dataclass
* ``render``          (bundle, flats, config, manifest) -> {relative path: text}
  (``manifest``: ``path``, ``sha`` and ``literal`` of the bundle's manifest core,
  which every module embeds)
* ``common_files``    optional () -> files shared by all bundles
* ``model_files``     optional (model, bundle names) -> files per model
* ``order``           position in the backend list (deterministic output order)
"""
from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Backend:
    name: str
    templates: str
    default_config: Callable[[], object]
    render: Callable[..., dict]
    common_files: Callable[[], dict] | None = None
    model_files: Callable[[str, list], dict] | None = None
    order: int = 100


def backends() -> dict[str, Backend]:
    """Every backend folder of this package, in ``order``."""
    found = []
    for info in pkgutil.iter_modules(__path__):
        if not info.ispkg:
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        b = getattr(mod, "BACKEND", None)
        if isinstance(b, Backend):
            found.append(b)
    return {b.name: b for b in sorted(found, key=lambda b: (b.order, b.name))}
