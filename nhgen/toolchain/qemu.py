"""Running an ARMv4T program under ``qemu-arm -cpu ti925t`` (the TI925T model rejects ARMv5
instructions with SIGILL); stdin and stdout pass through (newlib semihosting)."""
from __future__ import annotations

import subprocess
from pathlib import Path

from . import ToolError, need

QEMU = "qemu-arm"
CPU = "ti925t"


def run(exe: Path, stdin_text: str, timeout: float = 600) -> str:
    """stdout of ``exe`` run under qemu-arm; :class:`ToolError` on a non-zero exit."""
    try:
        proc = subprocess.run([need(QEMU), "-cpu", CPU, str(exe)], input=stdin_text, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise ToolError(f"qemu-arm {Path(exe).name}: no exit after {timeout:g} s") from None
    if proc.returncode != 0:
        raise ToolError(f"qemu-arm {Path(exe).name} exited with {proc.returncode}: "
                        f"{(proc.stderr or proc.stdout).strip()[:300]}")
    return proc.stdout


def run_lines(exe: Path, stdin_text: str, timeout: float = 600) -> list[str]:
    return run(exe, stdin_text, timeout).splitlines()
