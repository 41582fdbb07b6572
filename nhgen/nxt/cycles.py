"""Instructions and ARM7TDMI clock cycles per control step, on an emulated ARM7TDMI
(:class:`nhgen.toolchain.unicorn.UnicornCaller`, TI925T model).

The ARM replay build of an app (build.build_replay_arm) is loaded from its ELF;
``nh_app_init`` runs, one COMMAND packet per mode is handed to
``nh_app_handle_packet``, and ``nh_app_control_step`` is called repeatedly.  The
caller counts the executed instructions, their clock cycles from the ARM7TDMI TRM
timings (:mod:`nhgen.toolchain.arm7tdmi`) with the wait states of the memory each
section runs from, and the deepest stack use.  Any unaligned data access fails the
run (the ARM7TDMI would silently rotate it).

Time per step = cycles / cpu_hz.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..toolchain import ToolError, have_tools
from ..toolchain.arm7tdmi import MemoryMap
from ..toolchain.unicorn import UnicornCaller
from . import protocol as P

#: wait states of the NXT's memories at 48 MHz (AT91SAM7S256 datasheet: SRAM single-cycle,
#: flash one wait state above 30 MHz)
SRAM_WAIT_STATES = 0
FLASH_WAIT_STATES = 1


@dataclass
class StepCount:
    mode: str
    mean: float
    max: int
    steps: int
    cycles_mean: float = 0.0
    cycles_max: int = 0
    stack_max: int = 0


def memory_map(elf_path: Path, code_in_flash: bool) -> MemoryMap:
    """Where the sections of the image run: an RXE (or RAM) image runs entirely from SRAM; a
    ROM image fetches code and read-only data (literal pools) from flash."""
    if not code_in_flash:
        return MemoryMap([], default=SRAM_WAIT_STATES)
    from ..toolchain.elf import readonly_ranges
    regions = [(lo, hi, FLASH_WAIT_STATES) for lo, hi in readonly_ranges(elf_path)]
    return MemoryMap(regions, default=SRAM_WAIT_STATES)


def count_control_step(elf_path: Path, manifest: dict, steps: int = 20, code_in_flash: bool = False) -> list[StepCount]:
    """Instructions, cycles and stack bytes per ``nh_app_control_step`` in each command mode."""
    if not have_tools("py:unicorn", "py:elftools"):
        raise ToolError("the instruction count needs the unicorn and pyelftools packages "
                        "(pip install 'nhgen[test]')")
    uc = UnicornCaller(Path(elf_path), memory_map(Path(elf_path), code_in_flash))
    for need in ("nh_app_init", "nh_app_handle_packet", "nh_app_control_step"):
        if need not in uc.symbols:
            raise ToolError(f"{elf_path}: symbol {need} missing")
    scratch = uc.DATA

    def packet(pkt: bytes, now: int) -> None:
        uc.write(scratch, pkt)
        uc.call_args("nh_app_handle_packet", scratch, len(pkt), now)

    out = []
    now = 0
    seq = 0
    uc.call_args("nh_app_init", now)
    for mode in manifest["modes"]:
        seq += 1
        now += manifest["period_ms"]
        # a representative command: non-zero targets so the laws do real work
        values = [0.3 + 0.1 * i for i in range(len(mode["sets"]))]
        packet(P.encode_payload(P.COMMAND, seq, P.command_body(mode["id"], values)), now)
        counts, cycles, stack = [], [], []
        for _ in range(steps):
            now += manifest["period_ms"]
            r = uc.call_args("nh_app_control_step", now)
            counts.append(r.instructions)
            cycles.append(r.cycles)
            stack.append(r.stack_bytes)
            if len(counts) % 5 == 0:   # keep the link alive for the watchdog
                seq += 1
                packet(P.encode_payload(P.HEARTBEAT, seq), now)
        out.append(StepCount(mode["name"], sum(counts) / len(counts), max(counts), len(counts),
                             sum(cycles) / len(cycles), max(cycles), max(stack)))
    return out


@dataclass
class CommCount:
    """The communication task: one ``nh_app_comm_step`` that sends telemetry, and one
    ``nh_app_handle_packet`` per frame (the worst over every message type the host sends);
    the task's worst case reads ``packets`` frames in one step."""
    step_cycles: int
    packet_cycles: int
    packets: int = 8

    @property
    def worst_cycles(self) -> int:
        return self.step_cycles + self.packets * self.packet_cycles


def count_comm_step(elf_path: Path, manifest: dict) -> CommCount:
    """ARM7TDMI cycles of the communication task's work (see :class:`CommCount`)."""
    uc = UnicornCaller(Path(elf_path), memory_map(Path(elf_path), False))
    for need in ("nh_app_init", "nh_app_handle_packet", "nh_app_comm_step"):
        if need not in uc.symbols:
            raise ToolError(f"{elf_path}: symbol {need} missing")
    scratch = uc.DATA
    uc.call_args("nh_app_init", 0)
    now, seq, packet = 0, 0, 0
    msgs = [(P.HELLO, b""), (P.HEARTBEAT, b""), (P.STOP, b"")]
    msgs += [(P.COMMAND, P.command_body(m["id"], [0.3 + 0.1 * i for i in range(len(m["sets"]))]))
             for m in manifest["modes"]]
    if manifest["params"]:
        n = min(len(manifest["params"]), (P.MAX_TO_NXT - 9) // 5)
        msgs.append((P.PARAM_SET, P.param_body([(p["index"], float(p["default"])) for p in manifest["params"][:n]])))
    for mtype, body in msgs:
        seq += 1
        now += 5
        pkt = P.encode_payload(mtype, 0 if mtype == P.HELLO else seq, body)
        uc.write(scratch, pkt)
        packet = max(packet, uc.call_args("nh_app_handle_packet", scratch, len(pkt), now).cycles)
    # a step that sends telemetry (the HELLO above requested it); the replay stubs read no bytes
    step = uc.call_args("nh_app_comm_step", now + manifest.get("telemetry_period_ms", 50)).cycles
    return CommCount(step, packet)


def step_time_s(cycles: float, timing: dict) -> float:
    return cycles / timing["cpu_hz"]
