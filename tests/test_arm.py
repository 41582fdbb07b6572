"""The C on an emulated ARMv4T: qemu-arm -cpu ti925t (bit-exact with the float32 mirror),
Unicorn (TI925T) for instructions per call and unaligned accesses, for the toy bundle and for
every registered law (the ARM part of ``nhgen verify``)."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from conftest import derived, require_tool
from nhgen.codegen.sample import sample_bundle
from nhgen.toolchain import elf, gcc, qemu
from nhgen.toolchain import unicorn
from nhgen.verify.compare import build_c, format_report, verify_bundle

pytestmark = pytest.mark.arm



def test_qemu_armv4t_bit_exact(toy_root):
    for t in (gcc.ARM_CC, qemu.QEMU, "gcc", "py:unicorn", "py:elftools"):
        require_tool(t)
    b = sample_bundle()
    rep = verify_bundle(b, root=toy_root, points=1000, arm=True, host_c=False)
    lines = format_report(b, rep, 1000)
    for per in rep.values():
        r = per["c_armv4t"]
        assert r.ok and r.bit_mismatch == 0, "\n".join(lines)
        assert "Tag_CPU_arch v4T" in r.notes
        u = per["c_armv4t_unicorn"]
        assert u.ok and u.fault is None and len(u.instructions) == 4, "\n".join(lines)
    assert any("c_armv4t_unicorn" in ln and "instructions/call" in ln for ln in lines)


@pytest.fixture(scope="module")
def registered_arm(tmp_path_factory):
    """{(model, bundle): (Bundle, linked ARM ELF of the committed C + harness)}, built once."""
    from nhgen import project
    GENERATED_DIR = project.current().generated
    from nhgen.laws import registry

    for t in (gcc.ARM_CC, qemu.QEMU):
        require_tool(t)
    work = tmp_path_factory.mktemp("arm_registered")
    out = {}
    for model, bundles in registry().items():
        for name in bundles:
            b = derived(model, name)
            out[(model, name)] = (b, build_c(b, GENERATED_DIR, work / f"{model}_{name}", "arm"))
    return out


def test_registered_laws_on_armv4t_bit_exact_with_mirror(registered_arm):
    """One qemu run per bundle (every function's points in one stream), compared bit for bit
    with the float32 mirror (whose accuracy against SymPy tests/test_verify.py checks)."""
    from nhgen.runtime import load_mirror
    from nhgen.verify.compare import bits_equal, eval_batch, run_c, sample, special_points

    rng = np.random.default_rng(0)
    for (model, name), (b, exe) in registered_arm.items():
        samples = {}
        for f in b.functions:
            X = sample(f, 1000, rng)
            samples[f.name] = np.vstack([X, special_points(f, X)])
        assert elf.cpu_arch(exe) == "v4T"
        got = run_c(exe, b, samples, "arm")
        mir = load_mirror(model, name)
        for f in b.functions:
            outs, status = eval_batch(mir, f, samples[f.name])
            assert bits_equal(got[f.name][0], outs) == 0, (model, name, f.name)
            assert np.array_equal(got[f.name][1], status), (model, name, f.name)


def test_registered_laws_unicorn_aligned_and_counted(registered_arm):
    """Every registered function under Unicorn's TI925T at 3 random points and the nominal
    point (as ``nhgen verify`` does): returns normally, zero unaligned accesses, a finite
    instruction count per call, outputs bit-identical to the float32 mirror."""
    from nhgen.runtime import load_mirror
    from nhgen.verify.compare import UNICORN_RANDOM_POINTS, nominal_point, sample, unicorn_check

    require_tool("py:unicorn")
    require_tool("py:elftools")
    rng = np.random.default_rng(1)
    checked = 0
    for (model, name), (b, exe) in registered_arm.items():
        pts = {f.name: np.vstack([sample(f, UNICORN_RANDOM_POINTS, rng), nominal_point(f)]) for f in b.functions}
        res = unicorn_check(b, exe, pts, load_mirror(model, name))
        for f in b.functions:
            r = res[f.name]
            assert r.fault is None, (model, name, f.name, r.fault)
            assert r.ok and r.bit_mismatch == 0, (model, name, f.name)
            assert len(r.instructions) == UNICORN_RANDOM_POINTS + 1
            assert all(0 < n < unicorn.UnicornCaller.LIMIT for n in r.instructions), (model, name, f.name)
            checked += 1
    assert checked >= 20


def test_unicorn_instruction_count_and_alignment(toy_root, tmp_path):
    require_tool(gcc.ARM_CC)
    require_tool("py:unicorn")
    require_tool("py:elftools")
    b = sample_bundle()
    exe = build_c(b, toy_root, tmp_path, "arm")
    uc = unicorn.UnicornCaller(exe)
    state = struct.pack("<4f", 0.3, 0.2, 0.1, 0.5)
    params = struct.pack("<4f", 2.0, 0.5, 0.6, 1.5)
    ref = struct.pack("<f", 0.1)
    st, outs, n = uc.call("nh_demo_toy_law", [state, params, ref], [8, 4])
    assert st == 0 and not uc.unaligned
    assert 500 < n < 15000
    from nhgen.runtime import load_mirror

    mir = load_mirror("demo", "toy", root=toy_root)
    u, w, status = mir.toy_law(np.array([0.3, 0.2, 0.1, 0.5]), np.array([2.0, 0.5, 0.6, 1.5]), np.array([0.1]))
    assert outs[0] == u.astype(np.float32).tobytes() and outs[1] == w.astype(np.float32).tobytes()


def test_unicorn_detects_unaligned_access(toy_root, tmp_path):
    """A deliberately misaligned state pointer (2 bytes past a word boundary): the ARM7TDMI
    would silently rotate the loaded word; the caller must stop and raise instead."""
    require_tool(gcc.ARM_CC)
    require_tool("py:unicorn")
    require_tool("py:elftools")
    exe = build_c(sample_bundle(), toy_root, tmp_path, "arm")
    uc = unicorn.UnicornCaller(exe)
    state = struct.pack("<4f", 0.3, 0.2, 0.1, 0.5)
    params = struct.pack("<4f", 2.0, 0.5, 0.6, 1.5)
    ref = struct.pack("<f", 0.1)
    with pytest.raises(unicorn.UnalignedAccess, match="unaligned 4-byte access"):
        uc.call("nh_demo_toy_law", [b"\0\0" + state, params, ref], [8, 4], offsets=[2, 0, 0])
    assert uc.unaligned and all(a % s for a, s in uc.unaligned)
    # the same caller still works with aligned pointers afterwards
    st, _, n = uc.call("nh_demo_toy_law", [state, params, ref], [8, 4])
    assert st == 0 and not uc.unaligned and n > 0


def test_unicorn_instruction_limit_raises(toy_root, tmp_path):
    require_tool(gcc.ARM_CC)
    require_tool("py:unicorn")
    require_tool("py:elftools")
    exe = build_c(sample_bundle(), toy_root, tmp_path, "arm")
    uc = unicorn.UnicornCaller(exe)
    uc.LIMIT = 100
    state = struct.pack("<4f", 0.3, 0.2, 0.1, 0.5)
    params = struct.pack("<4f", 2.0, 0.5, 0.6, 1.5)
    with pytest.raises(unicorn.InstructionLimit, match="limit 100"):
        uc.call("nh_demo_toy_law", [state, params, struct.pack("<f", 0.1)], [8, 4])


# ------------------------------------------------------------------ ARM7TDMI cycle model
#: Small sequences and their cycle counts worked out by hand from the ARM7TDMI TRM (ARM DDI
#: 0210C, chapter 6), every memory cycle one clock (the NXT's SRAM, no wait state):
#: data processing 1S; LDR 1S+1N+1I; STR 2N; STM of n (n-1)S+2N; LDM of n with the PC
#: (n+1)S+2N+1I; B/BX 2S+1N, a conditional branch not taken 1S; Thumb BL 1S + (2S+1N);
#: MUL 1S+mI with m by the multiplier operand (Thumb MUL Rd, Rs is MULS Rd, Rs, Rd: m from Rd);
#: a register-specified shift 1S+1I; an ARM instruction whose condition fails 1S.
CYCLE_ASM = r"""
    .syntax unified
    .text
    .thumb
    .macro fn name
    .global \name
    .type \name, %function
    .thumb_func
\name:
    .endm
    fn seq_alu              @ movs 1 + adds 1 + lsls 1 + bx 3                       = 6
    movs r0, #1
    adds r0, #2
    lsls r0, r0, #1
    bx lr
    fn seq_mem              @ push{r4,lr} 1S+2N=3, ldr 3, str 2, pop{r4,pc} 3S+2N+1I=6 = 14
    push {r4, lr}
    ldr r4, [sp]
    str r4, [sp]
    pop {r4, pc}
    fn seq_mul1             @ movs 1, movs 1, muls r0(=5),r1: m=1 -> 2, bx 3           = 7
    movs r1, #3
    movs r0, #5
    muls r0, r1
    bx lr
    fn seq_mul4             @ ldr (pc) 3, movs 1, muls r0(=0x12345678),r1: m=4 -> 5, bx 3 = 12
    ldr r0, =0x12345678
    movs r1, #3
    muls r0, r1
    bx lr
    fn seq_branch           @ movs 1, cmp 1, beq not taken 1, adds 1, b 3, bx 3     = 10
    movs r0, #0
    cmp r0, #1
    beq 1f
    adds r0, #1
1:  b 2f
    nop
2:  bx lr
    fn seq_call             @ push{lr} 2N=2, bl 1S+2S+1N=4, bx 3, pop{pc} 2S+2N+1I=5  = 14
    push {lr}
    bl leaf
    pop {pc}
    .type leaf, %function
    .thumb_func
leaf:
    bx lr
    .ltorg
    .arm
    .global seq_arm
    .type seq_arm, %function
seq_arm:                    @ mov 1, movs lsl reg 1S+1I=2, cmp 1, moveq (fails) 1, addne 1, bx 3 = 9
    mov r0, #1
    movs r1, r0, lsl r0
    cmp r0, #0
    moveq r2, #3
    addne r2, r2, #1
    bx lr
"""
HAND_CYCLES = {"seq_alu": (4, 6), "seq_mem": (4, 14), "seq_mul1": (4, 7), "seq_mul4": (4, 12),
               "seq_branch": (6, 10), "seq_call": (4, 14), "seq_arm": (6, 9)}


@pytest.fixture(scope="module")
def cycle_elf(tmp_path_factory):
    require_tool("arm-none-eabi-as")
    require_tool("arm-none-eabi-ld")
    require_tool("py:unicorn")
    require_tool("py:elftools")
    d = tmp_path_factory.mktemp("cycles")
    (d / "seq.s").write_text(CYCLE_ASM)
    gcc.run(["arm-none-eabi-as", "-mcpu=arm7tdmi", str(d / "seq.s"), "-o", str(d / "seq.o")])
    gcc.run(["arm-none-eabi-ld", "-Ttext=0x8000", "-e", "seq_alu", str(d / "seq.o"), "-o", str(d / "seq.elf")])
    return d / "seq.elf"


def test_cycle_model_on_hand_counted_sequences(cycle_elf):
    uc = unicorn.UnicornCaller(cycle_elf)
    for name, (n_ins, n_cyc) in HAND_CYCLES.items():
        r = uc.call_args(name)
        assert (r.instructions, r.cycles) == (n_ins, n_cyc), name
    assert uc.call_args("seq_mem").stack_bytes == 8 and uc.call_args("seq_call").stack_bytes == 4


def test_cycle_model_wait_states(cycle_elf):
    """Code in a region with one wait state (the NXT's flash at 48 MHz): every fetch costs 2
    clocks, the stack's data cycles stay 1 (SRAM).  seq_mem: push 2+2, ldr 2+1+1, str 2+1,
    pop 6+2+1 = 20; seq_alu: 6 fetches x 2 = 12."""
    from nhgen.toolchain.arm7tdmi import MemoryMap
    uc = unicorn.UnicornCaller(cycle_elf, MemoryMap([(0x8000, 0x9000, 1)]))
    assert uc.call_args("seq_alu").cycles == 12
    assert uc.call_args("seq_mem").cycles == 20


def test_multiplier_early_termination():
    from nhgen.toolchain.arm7tdmi import multiply_m
    assert [multiply_m(v, True) for v in (0, 0xFF, 0x100, 0xFFFF, 0x10000, 0xFFFFFF, 0x1000000, -1, -256, -257)] \
        == [1, 1, 2, 2, 3, 3, 4, 1, 1, 2]
    assert multiply_m(-1, False) == 4 and multiply_m(0xFF, False) == 1
