"""nh_math.h's sincos: the integer path (2^-12 <= |x| < 128), the tiny-argument branch, the
float path and the NaN cases, as bit patterns of the C (host gcc, qemu-arm ti925t, Unicorn)
against the float32 mirror and as the documented values; and the ARM state of the law code
under the NXT's own compiler flags (what the instruction counts describe)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import require_tool
from nhgen.codegen.backends.c.render import common_files, math_mirror_module
from nhgen.toolchain import gcc, qemu

M = math_mirror_module()
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the mirror evaluates every branch


def f32(bits):
    return float(np.array([bits], dtype=np.uint32).view(np.float32)[0])


#: (name, x, branch)
BRANCHES = [
    ("fixed: 0.5", 0.5, "fixed"),
    ("fixed: -2.5", -2.5, "fixed"),
    ("fixed: 2^-12", 2.0**-12, "fixed"),
    ("fixed: next to pi", f32(0x40490FDB), "fixed"),
    ("fixed: next to 25 pi/2", float(np.float32(25 * np.pi / 2)), "fixed"),
    ("fixed: largest below 128", f32(0x42FFFFFF), "fixed"),
    ("tiny: +0", 0.0, "tiny"),
    ("tiny: -0", -0.0, "tiny"),
    ("tiny: below 2^-12", f32(0x397FFFFF), "tiny"),
    ("tiny: 1e-30", 1e-30, "tiny"),
    ("float: 128", 128.0, "float"),
    ("float: -1000.25", -1000.25, "float"),
    ("float: 8388608", 8388608.0, "float"),
    ("nan: 1e7", 1e7, "nan"),
    ("nan: inf", float("inf"), "nan"),
    ("nan: NaN", float("nan"), "nan"),
]


def _bits(a):
    return np.asarray(a, dtype=np.float32).view(np.uint32)


def test_branches_and_documented_values():
    x = np.array([b[1] for b in BRANCHES], dtype=np.float32)
    s, c = M["nh_sincosf"](x)
    sf, cf = M["nh_sincosf_fixed"](x)
    for k, (name, _, branch) in enumerate(BRANCHES):
        xs = float(x[k])
        if branch == "fixed":
            assert _bits(s[k]) == _bits(sf[k]) and _bits(c[k]) == _bits(cf[k]), name
            for got, ref in ((s[k], np.sin(xs)), (c[k], np.cos(xs))):
                assert abs(float(got) - ref) <= 0.52 * float(np.spacing(np.float32(abs(ref)))), name
        elif branch == "tiny":
            assert _bits(s[k]) == _bits(x[k]) and float(c[k]) == 1.0, name
        elif branch == "float":
            # the float path (Cody-Waite in float): its error grows with |x| (docs/codegen.md)
            for got, ref in ((s[k], np.sin(xs)), (c[k], np.cos(xs))):
                assert abs(float(got) - ref) <= 4e-8 * abs(xs) + 1e-6, name
        else:
            assert np.isnan(s[k]) and np.isnan(c[k]), name


def test_integer_path_accuracy_dense():
    rng = np.random.default_rng(7)
    x = np.concatenate([np.linspace(-127.99, 127.99, 400001), rng.uniform(-128, 128, 200000),
                        rng.uniform(-1e-3, 1e-3, 100000)]).astype(np.float32)
    x = x[np.abs(x) >= 2.0**-12]
    s, c = M["nh_sincosf_fixed"](x)
    for got, ref in ((s, np.sin(x.astype(np.float64))), (c, np.cos(x.astype(np.float64)))):
        ulp = np.spacing(np.abs(ref).astype(np.float32)).astype(np.float64)
        assert (np.abs(got.astype(np.float64) - ref) / ulp).max() < 0.52


HARNESS = r"""#include <stdio.h>
#include "nh_math.h"
NH_ARM_CODE_BEGIN
uint32_t nh_test_sin(uint32_t a);
uint32_t nh_test_sin(uint32_t a) { float s, c; nh_sincosf(nh_from_bits(a), &s, &c); return nh_bits(s) ^ (nh_bits(c) << 1); }
NH_ARM_CODE_END
int main(void)
{
    unsigned long a;
    float s, c;
    while (scanf("%lx", &a) == 1) {
        nh_sincosf(nh_from_bits((uint32_t)a), &s, &c);
        printf("%08lx %08lx\n", (unsigned long)nh_bits(s), (unsigned long)nh_bits(c));
    }
    return 0;
}
"""


def _samples():
    rng = np.random.default_rng(5)
    x = np.concatenate([[b[1] for b in BRANCHES], rng.uniform(-140, 140, 3000), rng.uniform(-0.01, 0.01, 1000),
                        rng.uniform(-1e4, 1e4, 500)]).astype(np.float32)
    s, c = M["nh_sincosf"](x)
    return x, np.stack([_bits(s), _bits(c)], axis=1)


def _run(exe, x, runner):
    out = runner(exe, "".join(f"{a:08x}\n" for a in _bits(x)))
    return np.array([int(v, 16) for line in out for v in line.split()], dtype=np.uint32).reshape(-1, 2)


@pytest.fixture(scope="module")
def c_tree(tmp_path_factory):
    d = tmp_path_factory.mktemp("nh_sincos")
    (d / "nh_math.h").write_text(common_files()["c_common/nh_math.h"])
    (d / "sincos_harness.c").write_text(HARNESS)
    return d


def test_host_c_bit_exact_with_mirror(c_tree):
    require_tool("gcc")
    exe = c_tree / "sincos_host"
    gcc.run(["gcc", *gcc.WARN_FLAGS, *gcc.HOST_FLAGS, f"-I{c_tree}", str(c_tree / "sincos_harness.c"), "-o", str(exe)])
    x, want = _samples()
    assert (_run(exe, x, lambda e, t: gcc.run_host(e, t)) != want).sum() == 0


@pytest.mark.arm
def test_armv4t_bit_exact_with_mirror_and_counted(c_tree):
    for t in (gcc.ARM_CC, qemu.QEMU, "py:unicorn", "py:elftools"):
        require_tool(t)
    from nhgen.toolchain.unicorn import UnicornCaller

    exe = c_tree / "sincos_arm"
    gcc.run([gcc.arm_cc(), *gcc.WARN_FLAGS, *gcc.ARM_FLAGS, f"-I{c_tree}", str(c_tree / "sincos_harness.c"),
             "--specs=rdimon.specs", "-o", str(exe)])
    x, want = _samples()
    assert (_run(exe, x, qemu.run_lines) != want).sum() == 0
    uc = UnicornCaller(exe)
    counts = {}
    for name, xv, branch in BRANCHES:
        res = uc.call_args("nh_test_sin", int(_bits(np.float32(xv))))
        s, c = M["nh_sincosf"](np.array([xv], dtype=np.float32))
        assert res.r0 == (int(_bits(s)[0]) ^ ((int(_bits(c)[0]) << 1) & 0xFFFFFFFF)), name
        counts.setdefault(branch, []).append(res.instructions)
    # the integer path costs a fraction of the float path on the ARM7TDMI
    assert max(counts["fixed"]) < 250 and min(counts["float"]) > 2 * max(counts["fixed"]), counts


@pytest.mark.arm
def test_law_code_is_arm_state_under_nxtosek_flags(tmp_path):
    """nxtOSEK compiles every C file -mthumb; the generated law and nh_math.h still come out as
    ARM code (NH_ARM_CODE_BEGIN), which is what nhgen verify counts."""
    require_tool(gcc.ARM_CC)
    require_tool("py:elftools")
    from nhgen import project
    from nhgen.toolchain import elf

    root = project.current().generated
    obj = tmp_path / "tracking_smc.o"
    gcc.run([gcc.arm_cc(), *gcc.NXTOSEK_FLAGS, *gcc.NXTOSEK_INLINE_FLAGS, *gcc.STRICT_FLAGS,
             f"-I{root / 'usv' / 'c'}", f"-I{root / 'c_common'}", "-c", str(root / "usv" / "c" / "tracking_smc.c"),
             "-o", str(obj)])
    syms = elf.function_symbols(obj)
    assert "nh_usv_tracking_law" in syms and not syms["nh_usv_tracking_law"] & 1
    assert "nh_powf_fixed" in syms and not syms["nh_powf_fixed"] & 1
