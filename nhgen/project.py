"""A project: the folder that holds a user's models and generated code.

A project is a directory with an ``nhgen.toml``::

    [project]
    name = "my-boat"

    [paths]                      # all optional, relative to the project folder
    models = "models"            # vehicle models <name>.toml
    controllers = "models/controllers"
    trajectories = "models/trajectories"
    scenarios = "models/scenarios"
    apps = "models/nxt"          # NXT app files
    generated = "generated"      # where `nhgen derive` writes

It is found, in this order, from ``--project DIR`` (:func:`use`), from the
``NHGEN_PROJECT`` environment variable, or by walking up from the working
directory to the first folder holding an ``nhgen.toml``.  This repository is
one such project.  ``nhgen init DIR`` writes a new one.
"""
from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .errors import ArgumentError, ModelError

PROJECT_FILE = "nhgen.toml"
_PATH_KEYS = {
    "models": "models",
    "controllers": "models/controllers",
    "trajectories": "models/trajectories",
    "scenarios": "models/scenarios",
    "apps": "models/nxt",
    "generated": "generated",
}


@dataclass(frozen=True)
class Project:
    root: Path
    name: str
    models: Path
    controllers: Path
    trajectories: Path
    scenarios: Path
    apps: Path
    generated: Path

    @property
    def file(self) -> Path:
        return self.root / PROJECT_FILE


def load_project(root: Path | str) -> Project:
    """Read ``root/nhgen.toml``; a missing or malformed file is a one-line error."""
    root = Path(root).resolve()
    file = root / PROJECT_FILE
    if not root.is_dir():
        raise ArgumentError("--project", f"{root} is not a directory")
    if not file.is_file():
        raise ArgumentError("--project", f"{root} has no {PROJECT_FILE}; create one with `nhgen init {root}`")
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(file, None, f"not valid TOML: {exc}") from None
    except OSError as exc:
        raise ModelError(file, None, f"cannot be read: {exc.strerror}") from None
    unknown = sorted(set(data) - {"project", "paths"})
    if unknown:
        raise ModelError(file, unknown[0], "unknown section (known: project, paths)")
    meta = data.get("project", {})
    paths = data.get("paths", {})
    if not isinstance(meta, dict) or not isinstance(paths, dict):
        raise ModelError(file, "project" if not isinstance(meta, dict) else "paths", "must be a table")
    bad = sorted(set(paths) - set(_PATH_KEYS))
    if bad:
        raise ModelError(file, f"paths.{bad[0]}", f"unknown key (known: {', '.join(_PATH_KEYS)})")
    resolved = {}
    for key, default in _PATH_KEYS.items():
        value = paths.get(key, default)
        if not isinstance(value, str) or not value.strip():
            raise ModelError(file, f"paths.{key}", "must be a non-empty relative path string")
        if Path(value).is_absolute() or ".." in Path(value).parts:
            raise ModelError(file, f"paths.{key}", f"must stay inside the project folder, got {value!r}")
        resolved[key] = root / value
    name = meta.get("name", root.name)
    if not isinstance(name, str):
        raise ModelError(file, "project.name", "must be a string")
    return Project(root=root, name=name, **resolved)


def find_project(start: Path | str | None = None) -> Path | None:
    here = Path(start or os.getcwd()).resolve()
    for d in (here, *here.parents):
        if (d / PROJECT_FILE).is_file():
            return d
    return None


_current: Project | None = None
_explicit: Path | None = None


def use(root: Path | str | None) -> None:
    """Select the project explicitly (``--project DIR``); ``None`` returns to discovery."""
    global _current, _explicit
    _explicit = Path(root) if root is not None else None
    _current = None


def current() -> Project:
    """The project in use: ``--project``, then ``NHGEN_PROJECT``, then walking up from the working directory."""
    global _current
    if _current is not None:
        return _current
    if _explicit is not None:
        _current = load_project(_explicit)
    elif os.environ.get("NHGEN_PROJECT"):
        _current = load_project(os.environ["NHGEN_PROJECT"])
    else:
        found = find_project()
        if found is None:
            raise ArgumentError("--project", f"no {PROJECT_FILE} in {Path.cwd()} or any parent folder; pass "
                                             "--project DIR, set NHGEN_PROJECT, or create one with `nhgen init DIR`")
        _current = load_project(found)
    return _current
