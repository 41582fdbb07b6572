"""Build generated C for the host and for the NXT's ARMv4T, run it, count instructions.

* host: ``gcc`` with the project's warning flags (``-Werror``), run natively, and as a
  shared library loaded through ``ctypes`` (the C as a Python caller would use it);
* ARM: ``arm-none-eabi-gcc -mcpu=arm7tdmi -mthumb -mthumb-interwork -mfloat-abi=soft -Os``
  linked with ``--specs=rdimon.specs`` and run under ``qemu-arm -cpu ti925t``
  (which rejects ARMv5 instructions), vectors streamed through stdin/stdout;
* Unicorn (``UC_CPU_ARM_TI925T``): one call of one function, instructions
  counted by a code hook; an unaligned halfword/word access, the instruction limit or any
  other abnormal stop raises (:class:`ArmFault` and subclasses).
"""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from ..errors import NhgenError

WARN_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wdouble-promotion", "-Wcast-align=strict", "-Werror",
              "-ffp-contract=off"]
ARM_FLAGS = ["-mcpu=arm7tdmi", "-mthumb", "-mthumb-interwork", "-mfloat-abi=soft", "-Os"]
HOST_FLAGS = ["-O2"]
ARM_CC = "arm-none-eabi-gcc"
QEMU = "qemu-arm"


class ToolMissing(NhgenError):
    pass


class ArmFault(NhgenError):
    """A call under Unicorn did not return normally."""


class UnalignedAccess(ArmFault):
    """A halfword/word access at an address not a multiple of its size (the ARM7TDMI has no
    alignment trap: an unaligned LDR silently rotates the word, so this must never happen)."""


class InstructionLimit(ArmFault):
    """The call executed ``UnicornCaller.LIMIT`` instructions without returning."""


def need(tool: str) -> str:
    path = shutil.which(tool)
    if not path:
        raise ToolMissing(f"{tool} not found on PATH")
    return path


def need_module(name: str) -> None:
    import importlib.util

    if importlib.util.find_spec(name) is None:
        raise ToolMissing(f"Python module {name} not installed (needed for the Unicorn ARMv4T run)")


def _run(cmd, **kw):
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if res.returncode != 0:
        raise NhgenError(f"{' '.join(map(str, cmd[:2]))} failed: {(res.stderr or res.stdout).strip()[:2000]}")
    return res


def compile_objects(sources, include_dirs, out_dir: Path, target: str) -> list[Path]:
    """Compile each source to an object with the warning flags; returns the objects."""
    cc = need("gcc") if target == "host" else need(ARM_CC)
    flags = WARN_FLAGS + (HOST_FLAGS if target == "host" else ARM_FLAGS)
    objs = []
    for src in sources:
        obj = Path(out_dir) / (Path(src).stem + f".{target}.o")
        _run([cc, *flags, *[f"-I{d}" for d in include_dirs], "-c", str(src), "-o", str(obj)])
        objs.append(obj)
    return objs


def shared_library(sources, include_dirs, out: Path) -> Path:
    """Host shared library (``-fPIC -shared``) of the generated C, warning flags as above."""
    _run([need("gcc"), *WARN_FLAGS, *HOST_FLAGS, "-fPIC", "-shared", *[f"-I{d}" for d in include_dirs],
          *map(str, sources), "-o", str(out)])
    return out


def link(objs, exe: Path, target: str) -> Path:
    if target == "host":
        _run([need("gcc"), *map(str, objs), "-o", str(exe)])
    else:
        _run([need(ARM_CC), *ARM_FLAGS, "--specs=rdimon.specs", *map(str, objs), "-o", str(exe)])
    return exe


def run(exe: Path, stdin_text: str, target: str, timeout=600) -> list[str]:
    cmd = [str(exe)] if target == "host" else [need(QEMU), "-cpu", "ti925t", str(exe)]
    res = _run(cmd, input=stdin_text, timeout=timeout)
    return res.stdout.splitlines()


def cpu_arch(elf: Path) -> str:
    out = _run(["arm-none-eabi-readelf", "-A", str(elf)]).stdout
    m = re.search(r"Tag_CPU_arch:\s*(\S+)", out)
    return m.group(1) if m else "?"


def code_size(obj: Path) -> dict:
    out = _run(["arm-none-eabi-size", str(obj)]).stdout.splitlines()[-1].split()
    return {"text": int(out[0]), "data": int(out[1]), "bss": int(out[2])}


# ---------------------------------------------------------------- Unicorn ---
class UnicornCaller:
    """Call functions of a linked ARM ELF on Unicorn's ARM925T (ARMv4T) model."""

    STACK_TOP = 0x7FF00000
    STACK_SIZE = 0x40000
    DATA = 0x70000000
    RET = 0x6FFF0000
    #: instructions per call before :class:`InstructionLimit` is raised
    LIMIT = 10_000_000

    def __init__(self, elf: Path):
        from elftools.elf.elffile import ELFFile
        from unicorn import UC_ARCH_ARM, UC_MODE_ARM, Uc
        from unicorn.arm_const import UC_CPU_ARM_TI925T

        self.uc = Uc(UC_ARCH_ARM, UC_MODE_ARM)
        self.uc.ctl_set_cpu_model(UC_CPU_ARM_TI925T)
        self.symbols = {}
        with open(elf, "rb") as fh:
            ef = ELFFile(fh)
            for seg in ef.iter_segments():
                if seg["p_type"] != "PT_LOAD" or seg["p_memsz"] == 0:
                    continue
                lo = seg["p_vaddr"] & ~0xFFF
                hi = (seg["p_vaddr"] + seg["p_memsz"] + 0xFFF) & ~0xFFF
                try:
                    self.uc.mem_map(lo, hi - lo)
                except Exception:  # overlapping page already mapped
                    pass
                self.uc.mem_write(seg["p_vaddr"], seg.data())
            for s in ef.get_section_by_name(".symtab").iter_symbols():
                if s["st_info"]["type"] == "STT_FUNC":
                    self.symbols[s.name] = s["st_value"]
        self.uc.mem_map(self.STACK_TOP - self.STACK_SIZE, self.STACK_SIZE)
        self.uc.mem_map(self.DATA, 0x10000)
        self.uc.mem_map(self.RET, 0x1000)
        self.count = 0
        self.unaligned: list[tuple[int, int]] = []
        self._hooks_ready = False

    def _add_hooks(self):
        from unicorn import UC_HOOK_CODE, UC_HOOK_MEM_READ, UC_HOOK_MEM_WRITE

        def on_code(uc, addr, size, user):
            self.count += 1

        def on_mem(uc, access, addr, size, value, user):
            if size in (2, 4) and addr % size:
                self.unaligned.append((addr, size))
                uc.emu_stop()

        self.uc.hook_add(UC_HOOK_CODE, on_code)
        self.uc.hook_add(UC_HOOK_MEM_READ | UC_HOOK_MEM_WRITE, on_mem)
        self.uc.ctl_flush_tb()  # hooks added after translation would never fire
        self._hooks_ready = True

    def call(self, name: str, blobs: list[bytes], out_sizes: list[int],
             offsets: list[int] | None = None) -> tuple[int, list[bytes], int]:
        """Call ``name(ptr_0, ..., ptr_n)`` with input blobs and output buffers (all pointers).

        Returns (return value r0, output buffers, instructions executed).  Raises
        :class:`UnalignedAccess` on any unaligned halfword/word access, :class:`InstructionLimit`
        when the call has not returned after ``LIMIT`` instructions, :class:`ArmFault` on any
        other abnormal stop."""
        from unicorn.arm_const import UC_ARM_REG_LR, UC_ARM_REG_PC, UC_ARM_REG_R0, UC_ARM_REG_SP

        if not self._hooks_ready:
            self._add_hooks()
        addr = self.DATA
        ptrs = []
        for i, b in enumerate(blobs):
            self.uc.mem_write(addr, b)
            ptrs.append(addr + (offsets[i] if offsets else 0))
            addr += (len(b) + 7) & ~7
        outs = []
        for n in out_sizes:
            self.uc.mem_write(addr, b"\0" * n)
            ptrs.append(addr)
            outs.append((addr, n))
            addr += (n + 7) & ~7
        sp = self.STACK_TOP - 0x100
        stack_args = ptrs[4:]
        for i, p in enumerate(stack_args):
            self.uc.mem_write(sp + 4 * i, p.to_bytes(4, "little"))
        for i, p in enumerate(ptrs[:4]):
            self.uc.reg_write(UC_ARM_REG_R0 + i, p)
        self.uc.reg_write(UC_ARM_REG_SP, sp)
        self.uc.reg_write(UC_ARM_REG_LR, self.RET | 1)
        entry = self.symbols[name]
        self.count = 0
        self.unaligned = []
        try:
            self.uc.emu_start(entry, self.RET, count=self.LIMIT)
        except Exception as exc:  # UcError: unmapped memory, invalid instruction, ...
            raise ArmFault(f"{name}: emulation fault after {self.count} instructions: {exc}") from exc
        pc = self.uc.reg_read(UC_ARM_REG_PC)
        if self.unaligned:
            a, n = self.unaligned[0]
            raise UnalignedAccess(f"{name}: unaligned {n}-byte access at 0x{a:08x} "
                                  f"(after {self.count} instructions)")
        if (pc & ~1) != self.RET:
            if self.count >= self.LIMIT:
                raise InstructionLimit(f"{name}: no return after {self.count} instructions "
                                       f"(limit {self.LIMIT})")
            raise ArmFault(f"{name}: stopped at pc 0x{pc:08x} after {self.count} instructions")
        r0 = self.uc.reg_read(UC_ARM_REG_R0)
        res = [bytes(self.uc.mem_read(a, n)) for a, n in outs]
        return r0, res, self.count
