"""nh_math.h's pow: the integer path (x positive normal, 2^-126 <= |y| < 32, result normal) and
every fallback to the exp/log path, as bit patterns of the C (host gcc, qemu-arm ti925t,
Unicorn) against the float32 mirror, and as the documented values."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from conftest import require_tool
from nhgen.codegen.backends.c.render import common_files, math_mirror_module
from nhgen.toolchain import gcc, qemu

M = math_mirror_module()
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the mirror evaluates both branches

HARNESS = r"""#include <stdio.h>
#include "nh_math.h"
NH_ARM_CODE_BEGIN
uint32_t nh_test_pow(uint32_t a, uint32_t b);
uint32_t nh_test_pow(uint32_t a, uint32_t b) { return nh_bits(nh_powf(nh_from_bits(a), nh_from_bits(b))); }
NH_ARM_CODE_END
int main(void)
{
    unsigned long a, b;
    while (scanf("%lx %lx", &a, &b) == 2) printf("%08lx\n", (unsigned long)nh_test_pow((uint32_t)a, (uint32_t)b));
    return 0;
}
"""


def f32(bits):
    return np.array(bits, dtype=np.uint32).view(np.float32)


#: (name, x, y, whether the integer path applies)
BRANCHES = [
    ("fast: x, y ordinary", 2.5, 0.7, True),
    ("fast: smallest normal x", float(f32(0x00800000)), 0.5, True),
    ("fast: largest finite x", float(f32(0x7F7FFFFF)), 0.25, True),
    ("fast: |y| just below 32", 1.01, float(f32(0x41FFFFFF)), True),
    ("fast: negative y", 3.0, -1.5, True),
    ("fast: smallest normal |y|", 7.0, float(f32(0x00800000)), True),
    ("x = +0", 0.0, 0.5, False),
    ("x = -0", -0.0, 0.5, False),
    ("x < 0, integer y", -2.0, 3.0, False),
    ("x < 0, fractional y", -2.0, 0.5, False),
    ("x denormal", float(f32(0x00000400)), 0.5, False),
    ("y denormal", 3.0, float(f32(0x00000010)), False),
    ("y = 0", 3.0, 0.0, False),
    ("|y| = 32 (huge exponent)", 1.01, 32.0, False),
    ("|y| huge", 1.5, -1e6, False),
    ("result above 2^127", 1e30, 4.5, False),
    ("result below 2^-126", 1e-30, 4.5, False),
    ("x = +inf", float("inf"), 0.5, False),
    ("y = +inf", 2.0, float("inf"), False),
    ("x = NaN", float("nan"), 0.5, False),
    ("y = NaN", 2.0, float("nan"), False),
]


def _inputs():
    x = np.array([b[1] for b in BRANCHES], dtype=np.float32)
    y = np.array([b[2] for b in BRANCHES], dtype=np.float32)
    return x, y


def _random_inputs(n=20000, seed=3):
    rng = np.random.default_rng(seed)
    x = np.concatenate([np.exp(rng.uniform(-88, 88, n)), rng.uniform(0.0, 3.0, n)]).astype(np.float32)
    y = np.concatenate([rng.uniform(-40, 40, n), rng.uniform(-2, 2, n)]).astype(np.float32)
    return x, y


def _bits(a):
    return np.asarray(a, dtype=np.float32).view(np.uint32)


def test_branch_taken_and_documented_values():
    x, y = _inputs()
    fixed, applies = M["nh_powf_fixed"](x, y)
    full = M["nh_powf"](x, y)
    for k, (name, _, _, fast) in enumerate(BRANCHES):
        assert bool(applies[k]) == fast, name
        ref = np.float64(x[k]) ** np.float64(y[k]) if np.isfinite(x[k]) and x[k] > 0 else None
        if fast:
            # integer path: the value returned, within one ulp of the float64 power
            assert _bits(full[k]) == _bits(fixed[k]), name
            assert abs(float(full[k]) - ref) <= float(np.spacing(np.float32(ref))), name
        else:
            # fallback: exactly the exp/log path's value
            if x[k] > 0:
                exp_log = M["nh_expf"](y[k] * M["nh_logf"](x[k]))
                assert _bits(full[k]) == _bits(exp_log), name
    v = dict(zip([b[0] for b in BRANCHES], full.tolist()))
    assert v["x = +0"] == 0.0 and v["x = -0"] == 0.0
    assert v["x < 0, integer y"] == -8.0
    assert np.isnan(v["x < 0, fractional y"]) and np.isnan(v["x = NaN"]) and np.isnan(v["y = NaN"])
    assert v["y = 0"] == 1.0 and v["y denormal"] == 1.0
    assert v["result above 2^127"] == np.inf and v["x = +inf"] == np.inf and v["y = +inf"] == np.inf
    assert 0.0 <= v["result below 2^-126"] < 2.0**-126
    xd = float(x[[b[0] for b in BRANCHES].index("x denormal")])
    assert abs(v["x denormal"] - xd ** 0.5) <= 1e-6 * v["x denormal"]
    assert abs(v["|y| huge"]) == 0.0  # 1.5^-1e6 underflows


def test_integer_path_accuracy_dense():
    """Max error of the integer path over a dense sweep, the figure quoted in docs/codegen.md."""
    x, y = _random_inputs(100000, seed=11)
    r, ok = M["nh_powf_fixed"](x, y)
    assert ok.mean() > 0.5
    ref = np.power(x[ok].astype(np.float64), y[ok].astype(np.float64))
    ulp = np.spacing(ref.astype(np.float32)).astype(np.float64)
    err = np.abs(r[ok].astype(np.float64) - ref) / ulp
    assert err.max() < 1.0
    assert (np.abs(r[ok] - ref) / ref).max() < 1.2e-7


def _c_results(exe, x, y, runner):
    text = "".join(f"{a:08x} {b:08x}\n" for a, b in zip(_bits(x), _bits(y)))
    out = runner(exe, text)
    return np.array([int(v, 16) for v in out], dtype=np.uint32)


@pytest.fixture(scope="module")
def c_tree(tmp_path_factory):
    d = tmp_path_factory.mktemp("nh_pow")
    (d / "nh_math.h").write_text(common_files()["c_common/nh_math.h"])
    (d / "pow_harness.c").write_text(HARNESS)
    return d


def _samples():
    bx, by = _inputs()
    rx, ry = _random_inputs(3000)
    return np.concatenate([bx, rx]), np.concatenate([by, ry])


def test_host_c_bit_exact_with_mirror(c_tree):
    require_tool("gcc")
    exe = c_tree / "pow_host"
    gcc.run(["gcc", *gcc.WARN_FLAGS, *gcc.HOST_FLAGS, f"-I{c_tree}", str(c_tree / "pow_harness.c"), "-o", str(exe)])
    x, y = _samples()
    out = _c_results(exe, x, y, lambda e, t: gcc.run_host(e, t))
    assert (out != _bits(M["nh_powf"](x, y))).sum() == 0


@pytest.mark.arm
def test_armv4t_bit_exact_with_mirror_and_counted(c_tree):
    for t in (gcc.ARM_CC, qemu.QEMU, "py:unicorn", "py:elftools"):
        require_tool(t)
    from nhgen.toolchain.unicorn import UnicornCaller

    exe = c_tree / "pow_arm"
    gcc.run([gcc.arm_cc(), *gcc.WARN_FLAGS, *gcc.ARM_FLAGS, f"-I{c_tree}", str(c_tree / "pow_harness.c"),
             "--specs=rdimon.specs", "-o", str(exe)])
    x, y = _samples()
    want = _bits(M["nh_powf"](x, y))
    out = _c_results(exe, x, y, qemu.run_lines)
    assert (out != want).sum() == 0
    uc = UnicornCaller(exe)
    assert not uc.symbols["nh_test_pow"] & 1, "nh_powf must be ARM code (NH_ARM_CODE_BEGIN)"
    bx, by = _inputs()
    counts = {}
    for k, (name, _, _, fast) in enumerate(BRANCHES):
        res = uc.call_args("nh_test_pow", int(_bits(bx[k])), int(_bits(by[k])))
        assert res.r0 == want[k], name
        counts[name] = (fast, res.instructions)
    fast = [c for f, c in counts.values() if f]
    slow = [counts[n][1] for n in ("x denormal", "|y| = 32 (huge exponent)", "|y| huge", "result above 2^127",
                                   "result below 2^-126")]
    # the integer path is a small fraction of the exp/log path on the ARM7TDMI
    assert max(fast) < 200 and min(slow) > 4 * max(fast), counts


def test_mirror_pow_matches_struct_roundtrip():
    """The mirror reads bit patterns exactly as C does (no float64 detour)."""
    x = np.float32(struct.unpack("<f", struct.pack("<I", 0x3F800001))[0])
    r, ok = M["nh_powf_fixed"](np.array([x]), np.array([np.float32(2.0)]))
    assert ok[0] and _bits(r)[0] == 0x3F800002

