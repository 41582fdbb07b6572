"""Shared test helpers.

``require_tool(name)``: skip the calling test when an external tool (or a
Python module, ``"py:unicorn"``) is missing -- except when ``CI=true``, where a
missing tool is a failure.  Import it as ``from conftest import require_tool``
or use the ``tool`` fixture: ``def test_x(tool): tool("qemu-arm")``.
"""
from __future__ import annotations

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
