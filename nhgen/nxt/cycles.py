"""Instructions per control step, counted on an emulated ARM7TDMI (Unicorn, TI925T model).

The ARM replay build of an app (build.build_replay_arm) is loaded from its ELF;
``nh_app_init`` runs, one COMMAND packet per mode is handed to
``nh_app_handle_packet``, and ``nh_app_control_step`` is called repeatedly with
a code hook counting executed instructions.  Any unaligned data access fails
the run (the ARM7TDMI would silently rotate it).

Time per step = instructions x cycles_per_instruction / cpu_hz; the CPI is an
assumption stated in the app description and docs/nxt.md.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from .build import ToolError
from . import protocol as P

RETURN_ADDR = 0x0FFF0000
STACK_TOP = 0x0FF00000
STACK_SIZE = 0x00100000
SCRATCH = 0x0E000000


@dataclass
class StepCount:
    mode: str
    mean: float
    max: int
    steps: int


def _load(uc, elf_path: Path):
    from elftools.elf.elffile import ELFFile
    from unicorn import UC_PROT_ALL

    with open(elf_path, "rb") as fh:
        elf = ELFFile(fh)
        for seg in elf.iter_segments():
            if seg["p_type"] != "PT_LOAD" or seg["p_memsz"] == 0:
                continue
            start = seg["p_vaddr"] & ~0xFFF
            end = (seg["p_vaddr"] + seg["p_memsz"] + 0xFFF) & ~0xFFF
            try:
                uc.mem_map(start, end - start, UC_PROT_ALL)
            except Exception:
                pass  # overlapping page already mapped
            uc.mem_write(seg["p_vaddr"], seg.data())
        syms = {}
        symtab = elf.get_section_by_name(".symtab")
        for s in symtab.iter_symbols():
            if s["st_info"]["type"] == "STT_FUNC" and s.name:
                syms[s.name] = s["st_value"]
    return syms


def count_control_step(elf_path: Path, manifest: dict, steps: int = 20) -> list[StepCount]:
    """Instructions per ``nh_app_control_step`` in each command mode."""
    try:
        from unicorn import Uc, UC_ARCH_ARM, UC_MODE_ARM, UC_HOOK_CODE, UC_HOOK_MEM_READ, UC_HOOK_MEM_WRITE, UC_PROT_ALL
        from unicorn.arm_const import UC_ARM_REG_SP, UC_ARM_REG_LR, UC_ARM_REG_R0, UC_ARM_REG_R1, UC_ARM_REG_R2, \
            UC_CPU_ARM_TI925T
    except ImportError:
        raise ToolError("the instruction count needs the unicorn and pyelftools packages "
                        "(pip install 'nhgen[test]')") from None
    uc = Uc(UC_ARCH_ARM, UC_MODE_ARM)
    uc.ctl_set_cpu_model(UC_CPU_ARM_TI925T)
    syms = _load(uc, Path(elf_path))
    for need in ("nh_app_init", "nh_app_handle_packet", "nh_app_control_step"):
        if need not in syms:
            raise ToolError(f"{elf_path}: symbol {need} missing")
    uc.mem_map(STACK_TOP - STACK_SIZE, STACK_SIZE, UC_PROT_ALL)
    uc.mem_map(RETURN_ADDR, 0x1000, UC_PROT_ALL)
    uc.mem_map(SCRATCH, 0x1000, UC_PROT_ALL)
    counter = [0]
    unaligned: list[tuple[int, int]] = []

    def on_code(uc_, addr, size, user):
        counter[0] += 1

    def on_mem(uc_, access, addr, size, value, user):
        if size > 1 and addr % size:
            unaligned.append((addr, size))

    uc.hook_add(UC_HOOK_CODE, on_code)
    uc.hook_add(UC_HOOK_MEM_READ | UC_HOOK_MEM_WRITE, on_mem)
    uc.ctl_flush_tb()

    def call(name, *args):
        fn = syms[name]
        regs = (UC_ARM_REG_R0, UC_ARM_REG_R1, UC_ARM_REG_R2)
        for r, v in zip(regs, args):
            uc.reg_write(r, v)
        uc.reg_write(UC_ARM_REG_SP, STACK_TOP - 16)
        uc.reg_write(UC_ARM_REG_LR, RETURN_ADDR)
        counter[0] = 0
        # Thumb functions have bit 0 set in the symbol value; emu_start needs it too
        uc.emu_start(fn, RETURN_ADDR, count=5_000_000)
        if unaligned:
            raise ToolError(f"unaligned access at {unaligned[0][0]:#x} (size {unaligned[0][1]})")
        return counter[0]

    out = []
    now = 0
    seq = 0
    call("nh_app_init", now)
    for mode in manifest["modes"]:
        seq += 1
        now += manifest["period_ms"]
        # a representative command: non-zero targets so the laws do real work
        values = [0.3 + 0.1 * i for i in range(len(mode["sets"]))]
        pkt = P.encode_payload(P.COMMAND, seq, P.command_body(mode["id"], values))
        uc.mem_write(SCRATCH, pkt)
        call("nh_app_handle_packet", SCRATCH, len(pkt), now)
        counts = []
        for _ in range(steps):
            now += manifest["period_ms"]
            counts.append(call("nh_app_control_step", now))
            if len(counts) % 5 == 0:   # keep the link alive for the watchdog
                seq += 1
                pkt = P.encode_payload(P.HEARTBEAT, seq)
                uc.mem_write(SCRATCH, pkt)
                call("nh_app_handle_packet", SCRATCH, len(pkt), now)
        out.append(StepCount(mode["name"], sum(counts) / len(counts), max(counts), len(counts)))
    return out


def step_time_s(instructions: float, timing: dict) -> float:
    return instructions * timing["cycles_per_instruction"] / timing["cpu_hz"]


