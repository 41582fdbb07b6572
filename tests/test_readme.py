"""The README's quick start is the truth: two commands, and CI runs the second."""
from __future__ import annotations

import re

from nhgen import project

ROOT = project.current().root


def quick_start_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [line for line in block.splitlines() if line.strip()]


def test_quick_start_is_two_commands():
    cmds = quick_start_commands()
    assert len(cmds) == 2
    assert "nhgen derive usv" in cmds[0] and "pip install" in cmds[0]


def test_ci_runs_the_readme_test_command():
    test_cmd = quick_start_commands()[1].strip()
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_cmd in ci
    runner = (ROOT / "tests" / "run").read_text()
    for pkg in ("gcc-arm-none-eabi", "libnewlib-arm-none-eabi", "qemu-user"):
        assert pkg in runner
    assert "derive --check" in runner and "pytest" in runner
