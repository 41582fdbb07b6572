"""ARM7TDMI cycle counts per executed instruction, from the ARM7TDMI Technical Reference
Manual (ARM DDI 0210C, chapter 6 "Instruction Cycle Timings").

Every instruction costs its fetch cycles, its data cycles and its internal (I) cycles:

* fetches: 1 (the S cycle of the next fetch); 3 when the instruction changes the PC
  (a taken branch, ``BX``, ``POP {pc}``, a data-processing or load into the PC: the pipeline
  is refilled, "2S + 1N");
* data: one N or S cycle per word, halfword or byte transferred (``LDR`` 1, ``LDM`` of n
  registers n, ``SWP`` 2), counted from the accesses the emulator performed;
* internal: 1 for every load (``LDR``, ``LDM``, ``POP``, ``SWP``: "1S + 1N + 1I",
  "nS + 1N + 1I"), 1 for a register-specified shift, and m for a multiply, where m = 1..4 by
  the number of significant bytes of the multiplier operand Rs (MUL m, MLA m+1, UMULL/SMULL
  m+1, UMLAL/SMLAL m+2; signed forms stop early on leading ones as well as zeros);
* a conditional ARM instruction whose condition fails costs 1S.

So ``LDR`` = 1S + 1N + 1I = 3, ``STR`` = 2N = 2, ``B`` = 2S + 1N = 3, ``STM`` of n registers
= (n-1)S + 2N = n + 1, ``LDM`` of n = nS + 1N + 1I = n + 2, as in the TRM's table.

A memory cycle to a region with w wait states costs 1 + w clocks.  The NXT's SRAM
(AT91SAM7S256, 0x00200000, 64 KB) has no wait state; its flash (0x00100000, 256 KB) needs one
wait state at 48 MHz.  An RXE app (``BUILD_MODE = RXE_ONLY``, ``ecrobot_rxe.ld``) is loaded into
SRAM and runs there, code included, so every cycle of its control step is one clock.  A
ROM build fetches its code and its literal pools from flash.
"""
from __future__ import annotations

from dataclasses import dataclass

# decoded kinds (a small integer per instruction, cached by address)
K_PLAIN, K_LOAD, K_STORE, K_MUL, K_SHIFT_REG, K_BL_PREFIX = range(6)

_COND_ALWAYS = 0xE


def _cond(cond: int, n: int, z: int, c: int, v: int) -> bool:
    return bool({0: z, 1: not z, 2: c, 3: not c, 4: n, 5: not n, 6: v, 7: not v, 8: c and not z,
                 9: (not c) or z, 10: n == v, 11: n != v, 12: (not z) and n == v, 13: z or n != v,
                 14: True, 15: True}[cond])


#: [cond][NZCV] -> the condition passes (ARM ARM A3.2)
_COND_TABLE = [[_cond(cc, (f >> 3) & 1, (f >> 2) & 1, (f >> 1) & 1, f & 1) for f in range(16)] for cc in range(16)]


def cond_passes(cond: int, cpsr: int) -> bool:
    return _COND_TABLE[cond][(cpsr >> 28) & 0xF]


def multiply_m(rs: int, signed: bool) -> int:
    """The early-termination count m of the ARM7TDMI multiplier (TRM 6.6): 1 to 4."""
    rs &= 0xFFFFFFFF
    for m, shift in ((1, 8), (2, 16), (3, 24)):
        top = rs >> shift
        if top == 0 or (signed and top == (0xFFFFFFFF >> shift)):
            return m
    return 4


@dataclass(frozen=True)
class Decoded:
    kind: int
    #: extra internal cycles of a multiply beyond m (MLA +1, long +1, long accumulate +2)
    mul_extra: int = 0
    mul_signed: bool = True
    #: register holding the multiplier operand (Rs), for m
    mul_rs: int = -1
    #: ARM condition field (0xE always)
    cond: int = _COND_ALWAYS


def decode_thumb(hw: int) -> Decoded:
    top5 = hw >> 11
    if hw >> 10 == 0b010000:                      # format 4: ALU operations
        op = (hw >> 6) & 0xF
        if op in (0b0010, 0b0011, 0b0100, 0b0111):  # LSL, LSR, ASR, ROR by register: 1S + 1I
            return Decoded(K_SHIFT_REG)
        if op == 0b1101:                            # MUL Rd, Rm = MULS Rd, Rm, Rd: m from Rd
            return Decoded(K_MUL, mul_rs=hw & 7)
        return Decoded(K_PLAIN)
    if top5 == 0b01001:                           # LDR Rd, [PC, #imm]
        return Decoded(K_LOAD)
    if hw >> 12 == 0b0101:                        # load/store with register offset
        if (hw >> 9) & 1 == 0:
            return Decoded(K_LOAD if (hw >> 11) & 1 else K_STORE)
        return Decoded(K_STORE if (hw >> 10) & 3 == 0 else K_LOAD)   # STRH; LDSB, LDRH, LDSH
    if hw >> 13 == 0b011 or hw >> 12 in (0b1000, 0b1001, 0b1100):   # imm offset, halfword, SP, LDM/STM
        return Decoded(K_LOAD if (hw >> 11) & 1 else K_STORE)
    if hw >> 12 == 0b1011 and (hw >> 9) & 3 == 0b10:                 # PUSH / POP
        return Decoded(K_LOAD if (hw >> 11) & 1 else K_STORE)
    if top5 == 0b11110:                           # BL, first half: 1S
        return Decoded(K_BL_PREFIX)
    return Decoded(K_PLAIN)


def decode_arm(w: int) -> Decoded:
    cond = w >> 28
    b27_25 = (w >> 25) & 7
    if b27_25 == 0b000:
        if (w >> 4) & 0xF == 0b1001:
            if (w >> 23) & 0x1F == 0b00000:       # MUL / MLA
                return Decoded(K_MUL, mul_extra=(w >> 21) & 1, mul_rs=(w >> 8) & 0xF, cond=cond)
            if (w >> 23) & 0x1F == 0b00001:       # UMULL, UMLAL, SMULL, SMLAL
                return Decoded(K_MUL, mul_extra=1 + ((w >> 21) & 1), mul_signed=bool((w >> 22) & 1),
                               mul_rs=(w >> 8) & 0xF, cond=cond)
            if (w >> 23) & 0x1F == 0b00010:       # SWP: 1S + 2N + 1I
                return Decoded(K_LOAD, cond=cond)
        if (w >> 7) & 1 and (w >> 4) & 1:         # LDRH / STRH / LDRSB / LDRSH
            return Decoded(K_LOAD if (w >> 20) & 1 else K_STORE, cond=cond)
        if (w & 0x0FFFFFF0) == 0x012FFF10:        # BX
            return Decoded(K_PLAIN, cond=cond)
        if (w >> 4) & 1 and (w >> 23) & 3 != 0b10:  # data processing, register-specified shift
            return Decoded(K_SHIFT_REG, cond=cond)
        return Decoded(K_PLAIN, cond=cond)
    if b27_25 in (0b010, 0b011, 0b100):           # LDR/STR, LDM/STM
        return Decoded(K_LOAD if (w >> 20) & 1 else K_STORE, cond=cond)
    return Decoded(K_PLAIN, cond=cond)            # data processing imm, B/BL, SWI, coprocessor


@dataclass
class MemoryMap:
    """Wait states by address: ``regions`` is [(lo, hi, wait_states)]; others get ``default``."""

    regions: list[tuple[int, int, int]]
    default: int = 0

    def wait(self, addr: int) -> int:
        for lo, hi, w in self.regions:
            if lo <= addr < hi:
                return w
        return self.default


class CycleCounter:
    """Accumulates ARM7TDMI clock cycles from an emulator's code and memory hooks.

    ``instruction(addr, size, read_code, read_reg)`` is called before each instruction
    executes, ``access(addr)`` for each data access; ``finish(pc)`` closes the last one."""

    def __init__(self, memory: MemoryMap | None = None):
        from unicorn.arm_const import UC_ARM_REG_CPSR, UC_ARM_REG_R0

        self.memory = memory or MemoryMap([])
        self._flat = not self.memory.regions
        self._reg_cpsr, self._reg_r0 = UC_ARM_REG_CPSR, UC_ARM_REG_R0
        #: addr -> (static internal cycles, code wait states, condition or None, multiply or None)
        self._cache: dict[int, tuple] = {}
        self.reset()

    def reset(self) -> None:
        self.cycles = 0
        self._prev = None          # (addr + size, internal cycles, code wait, executed) of the pending one
        self._data = 0

    def _decode(self, addr: int, size: int, read_code) -> tuple:
        code, thumb = read_code(addr, size)
        if thumb:
            d = decode_thumb(int.from_bytes(code[:2], "little"))
            if size == 4:                   # a BL pair translated as one: 1S + (2S + 1N)
                d = Decoded(K_BL_PREFIX)
        else:
            d = decode_arm(int.from_bytes(code[:4], "little"))
        wait = self.memory.default if self._flat else self.memory.wait(addr)
        fixed = 1 if d.kind in (K_LOAD, K_SHIFT_REG) else 0
        if d.kind == K_BL_PREFIX and size == 4:
            fixed = 1 + wait                # the first half's S fetch; the second half is a taken branch
        mul = (d.mul_rs, d.mul_signed, d.mul_extra) if d.kind == K_MUL else None
        entry = (fixed, wait, d.cond if d.cond != _COND_ALWAYS else None, mul, size)
        self._cache[addr] = entry
        return entry

    def instruction(self, addr: int, size: int, read_code, read_reg) -> None:
        prev = self._prev
        if prev is not None:
            nxt, fixed, wait, executed = prev
            self.cycles += (3 if (executed and addr != nxt) else 1) * (1 + wait) + fixed + self._data
            self._data = 0
        e = self._cache.get(addr)
        if e is None or e[4] != size:
            e = self._decode(addr, size, read_code)
        fixed, wait, cond, mul, _ = e
        executed = True
        if cond is not None and not _COND_TABLE[cond][(read_reg(self._reg_cpsr) >> 28) & 0xF]:
            executed, fixed = False, 0
        elif mul is not None:
            rs, signed, extra = mul
            fixed = multiply_m(read_reg(self._reg_r0 + rs) if rs < 13 else 0, signed) + extra
        self._prev = (addr + size, fixed, wait, executed)

    def access(self, addr: int) -> None:
        self._data += 1 if self._flat and not self.memory.default else 1 + self.memory.wait(addr)

    def finish(self, pc: int) -> int:
        prev = self._prev
        if prev is not None:
            nxt, fixed, wait, executed = prev
            self.cycles += (3 if (executed and pc != nxt) else 1) * (1 + wait) + fixed + self._data
            self._prev = None
            self._data = 0
        return self.cycles
