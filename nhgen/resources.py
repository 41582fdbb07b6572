"""Resources shipped inside the package: the Jinja templates and the example project.

Both are package data, so an installed wheel has them as well as a checkout.
The templates are read from ``nhgen/templates/`` (numpy, casadi, c, nxt);
the thesis example models, controllers, trajectories, scenarios and NXT app
files from ``nhgen/examples/`` (used by ``nhgen init --examples``).
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path

from .errors import ArgumentError


def _package_dir(name: str) -> Path:
    path = Path(str(importlib.resources.files("nhgen").joinpath(name)))
    if not path.is_dir():
        raise ArgumentError("installation", f"nhgen's package data '{name}' is missing at {path}; "
                                            "reinstall nhgen (pip install --force-reinstall nhgen)")
    return path


def templates_dir(backend: str | None = None) -> Path:
    """``nhgen/templates`` (or one backend's folder in it)."""
    base = _package_dir("templates")
    if backend is None:
        return base
    path = base / backend
    if not path.is_dir():
        raise ArgumentError("installation", f"no templates for '{backend}' at {path}; reinstall nhgen")
    return path


def examples_dir() -> Path:
    """The example project (the thesis vehicles) shipped with nhgen."""
    return _package_dir("examples")
