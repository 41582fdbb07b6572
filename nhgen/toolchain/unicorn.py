"""One Unicorn caller for ARMv4T code: the TI925T model (``UC_CPU_ARM_TI925T``).

Policy, the same for every caller in nhgen (``nhgen verify``, ``nhgen deploy nxt``):

* an unaligned halfword or word access stops the call at once and raises
  :class:`UnalignedAccess` (the ARM7TDMI has no alignment trap: an unaligned ``LDR`` silently
  rotates the word, so generated code must never do one);
* a call that has not returned after :attr:`UnicornCaller.LIMIT` instructions raises
  :class:`InstructionLimit`;
* any other abnormal stop (unmapped memory, an invalid instruction) raises :class:`ArmFault`;
* every call reports the instructions executed, the ARM7TDMI clock cycles
  (:mod:`.arm7tdmi`) and the deepest stack use.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import NhgenError
from . import elf, need_module
from .arm7tdmi import CycleCounter, MemoryMap


class ArmFault(NhgenError):
    """A call under Unicorn did not return normally."""


class UnalignedAccess(ArmFault):
    """A halfword/word access at an address not a multiple of its size."""


class InstructionLimit(ArmFault):
    """The call executed ``UnicornCaller.LIMIT`` instructions without returning."""


@dataclass
class CallResult:
    r0: int
    instructions: int
    cycles: int
    stack_bytes: int


class UnicornCaller:
    """Call functions of a linked ARM ELF on Unicorn's ARM925T (ARMv4T) model."""

    STACK_TOP = 0x7FF00000
    STACK_SIZE = 0x100000
    DATA = 0x70000000
    DATA_SIZE = 0x10000
    RET = 0x6FFF0000
    #: bytes below the stack top where a call starts (room for stack-passed arguments)
    SP_OFFSET = 0x100
    #: instructions per call before :class:`InstructionLimit` is raised
    LIMIT = 10_000_000

    def __init__(self, elf_path: Path, memory: MemoryMap | None = None):
        need_module("unicorn")
        from unicorn import UC_ARCH_ARM, UC_MODE_ARM, UC_PROT_ALL, Uc, UcError
        from unicorn.arm_const import UC_CPU_ARM_TI925T

        self.path = Path(elf_path)
        self.uc = Uc(UC_ARCH_ARM, UC_MODE_ARM)
        self.uc.ctl_set_cpu_model(UC_CPU_ARM_TI925T)
        for vaddr, memsz, data in elf.load_segments(self.path):
            lo = vaddr & ~0xFFF
            hi = (vaddr + memsz + 0xFFF) & ~0xFFF
            try:
                self.uc.mem_map(lo, hi - lo, UC_PROT_ALL)
            except UcError:  # a page shared with the previous segment is already mapped
                pass
            self.uc.mem_write(vaddr, data)
        self.symbols = elf.function_symbols(self.path)
        self.uc.mem_map(self.STACK_TOP - self.STACK_SIZE, self.STACK_SIZE, UC_PROT_ALL)
        self.uc.mem_map(self.DATA, self.DATA_SIZE, UC_PROT_ALL)
        self.uc.mem_map(self.RET, 0x1000, UC_PROT_ALL)
        self.cycle_counter = CycleCounter(memory)
        self.count = 0
        self.cycles = 0
        self.stack_bytes = 0
        self.unaligned: list[tuple[int, int]] = []
        self._sp0 = 0
        self._low = 0
        self._hooks_ready = False

    def _add_hooks(self):
        from unicorn import UC_HOOK_CODE, UC_HOOK_MEM_READ, UC_HOOK_MEM_WRITE
        from unicorn.arm_const import UC_ARM_REG_CPSR

        cc = self.cycle_counter
        stack_lo = self.STACK_TOP - self.STACK_SIZE

        uc_ = self.uc

        def read_code(addr, size):
            return bytes(uc_.mem_read(addr, size)), size == 2 or bool(uc_.reg_read(UC_ARM_REG_CPSR) & 0x20)

        def on_code(uc, addr, size, user):
            self.count += 1
            cc.instruction(addr, size, read_code, uc.reg_read)

        def on_mem(uc, access, addr, size, value, user):
            if size in (2, 4) and addr % size:
                self.unaligned.append((addr, size))
                uc.emu_stop()
                return
            cc.access(addr)
            if stack_lo <= addr < self._low:
                self._low = addr

        self.uc.hook_add(UC_HOOK_CODE, on_code)
        self.uc.hook_add(UC_HOOK_MEM_READ | UC_HOOK_MEM_WRITE, on_mem)
        self.uc.ctl_flush_tb()  # hooks added after translation would never fire
        self._hooks_ready = True

    def write(self, addr: int, data: bytes) -> None:
        self.uc.mem_write(addr, data)

    def call_args(self, name: str, *args: int) -> CallResult:
        """Call ``name(args...)`` (at most four integer or pointer arguments, in r0..r3)."""
        from unicorn import UcError
        from unicorn.arm_const import UC_ARM_REG_LR, UC_ARM_REG_PC, UC_ARM_REG_R0, UC_ARM_REG_SP

        if not self._hooks_ready:
            self._add_hooks()
        if name not in self.symbols:
            raise ArmFault(f"{self.path.name}: no function {name}")
        if len(args) > 4:
            raise ArmFault(f"{name}: at most 4 register arguments")
        for i, v in enumerate(args):
            self.uc.reg_write(UC_ARM_REG_R0 + i, v & 0xFFFFFFFF)
        sp = self.STACK_TOP - self.SP_OFFSET
        self.uc.reg_write(UC_ARM_REG_SP, sp)
        self.uc.reg_write(UC_ARM_REG_LR, self.RET | 1)
        self.count = 0
        self.unaligned = []
        self._sp0 = self._low = sp
        self.cycle_counter.reset()
        try:
            # a Thumb function has bit 0 set in its symbol; emu_start takes it as the Thumb state
            self.uc.emu_start(self.symbols[name], self.RET, count=self.LIMIT)
        except UcError as exc:  # unmapped memory, invalid instruction, ...
            raise ArmFault(f"{name}: emulation fault after {self.count} instructions: {exc}") from None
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
        self.cycles = self.cycle_counter.finish(pc & ~1)
        self.stack_bytes = self._sp0 - self._low
        return CallResult(self.uc.reg_read(UC_ARM_REG_R0), self.count, self.cycles, self.stack_bytes)

    def call(self, name: str, blobs: list[bytes], out_sizes: list[int],
             offsets: list[int] | None = None) -> tuple[int, list[bytes], int]:
        """Call ``name(ptr_0, ..., ptr_n)`` with input blobs and output buffers (all pointers).

        Returns (return value r0, output buffers, instructions executed); raises as the
        module policy says."""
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
        if addr > self.DATA + self.DATA_SIZE:
            raise ArmFault(f"{name}: arguments larger than the {self.DATA_SIZE}-byte data area")
        sp = self.STACK_TOP - self.SP_OFFSET
        for i, p in enumerate(ptrs[4:]):
            self.uc.mem_write(sp + 4 * i, p.to_bytes(4, "little"))
        res = self.call_args(name, *ptrs[:4])
        return res.r0, [bytes(self.uc.mem_read(a, n)) for a, n in outs], res.instructions
