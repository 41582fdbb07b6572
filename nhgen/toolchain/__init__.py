"""The ARM and host toolchains, in one place: compilers, qemu, ELF reading and Unicorn.

* :mod:`.gcc`: finding and running ``arm-none-eabi-gcc`` and the host ``cc`` with the
  project's flags (warning flags, ARMv4T soft-float flags, nxtOSEK's own flags);
* :mod:`.qemu`: running an ARMv4T program under ``qemu-arm -cpu ti925t``;
* :mod:`.elf`: ELF attributes (``Tag_CPU_arch``), symbols, loadable segments and section
  sizes, read with pyelftools;
* :mod:`.unicorn`: one Unicorn TI925T (ARMv4T) caller with one policy for unaligned
  accesses, instruction limits and faults, reporting instruction counts, the stack depth
  and the ARM7TDMI cycle count (:mod:`.cycles`).

This package depends on nothing else of nhgen but :mod:`nhgen.errors`.
"""
from __future__ import annotations

import importlib.util
import shutil

from ..errors import NhgenError

INSTALL_HINT = "Debian: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-user"


class ToolMissing(NhgenError):
    """A needed program or Python module is not installed."""


class ToolError(NhgenError):
    """A tool ran and failed (the message holds its first error line)."""


def need(tool: str) -> str:
    """The full path of ``tool`` on PATH; :class:`ToolMissing` (one line) when absent."""
    path = shutil.which(tool)
    if not path:
        raise ToolMissing(f"{tool} not found on PATH ({INSTALL_HINT})")
    return path


def need_module(name: str, what: str = "the Unicorn ARMv4T run") -> None:
    if importlib.util.find_spec(name) is None:
        raise ToolMissing(f"Python module {name} not installed (needed for {what}; pip install 'nhgen[test]')")


def have_tools(*names: str) -> bool:
    """True when every program (or ``py:module``) is present."""
    for n in names:
        if n.startswith("py:"):
            if importlib.util.find_spec(n[3:]) is None:
                return False
        elif shutil.which(n) is None:
            return False
    return True
