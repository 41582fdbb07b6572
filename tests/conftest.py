"""Shared test helpers.

``require_tool(name)``: skip the calling test when an external tool (or a
Python module, ``"py:unicorn"``) is missing -- except when ``CI=true``, where a
missing tool is a failure.  Import it as ``from conftest import require_tool``
or use the ``tool`` fixture: ``def test_x(tool): tool("qemu-arm")``.
"""
from __future__ import annotations

import functools
import importlib.util
import os
import shutil

import pytest


def require_tool(name: str) -> None:
    if name.startswith("py:"):
        present = importlib.util.find_spec(name[3:]) is not None
    else:
        present = shutil.which(name) is not None
    if present:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"required tool {name} is missing (CI=true: not skipping)")
    pytest.skip(f"{name} not available")


@pytest.fixture
def tool():
    return require_tool


@pytest.fixture(scope="session")
def toy_root(tmp_path_factory):
    """The sample bundle (every special function) rendered with the shared C headers, in a temp tree."""
    from nhgen.codegen.render import common_files, render_bundle
    from nhgen.codegen.sample import sample_bundle

    root = tmp_path_factory.mktemp("sample_bundle")
    files = dict(render_bundle(sample_bundle()).files)
    files.update(common_files())
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


@functools.lru_cache(maxsize=None)
def derived(model: str, bundle: str):
    """The derived Bundle of ``model/bundle``, derived once per test session (never at import)."""
    from nhgen.laws import registry

    return registry()[model][bundle]()


def registered_bundles() -> list[tuple[str, str]]:
    """(model, bundle) of every registered law; lists the registry without deriving anything."""
    from nhgen.laws import registry

    return [(m, b) for m, bs in registry().items() for b in bs]


def guarded_bundles() -> list[tuple[str, str]]:
    """The registered bundles with a guarded denominator, read from their manifests (no derivation)."""
    from nhgen import runtime

    out = []
    for m, b in registered_bundles():
        _, man = runtime.read_manifest(m, b)
        if any(f["guards"] for f in man["functions"]):
            out.append((m, b))
    return out
