"""Accuracy of nhgen's float elementary functions (generated/c_common/nh_math.h).

The float32 mirror of nh_math.h is evaluated over a dense sweep of each function's domain
and compared with numpy's float64 functions (their error, ~1e-16, is far below a float32
ulp).  The mirror is bit-exact with the C on the host and on ARMv4T (tests/test_nh_math_pow.py,
tests/test_verify.py, tests/test_arm.py), so these are the figures of the C.

Error in ulp: |f(x) - ref(x)| / ulp(ref(x)), the ulp being the spacing of float32 at
float32(ref(x)).  One JSON line per function: ``function``, ``domain``, ``points``,
``max_ulp``, ``mean_ulp``, ``max_rel`` (relative error, where |ref| > 1e-30), ``worst_x``.

    .venv/bin/python bench/bench_math_accuracy.py [--points N] [--seed S]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _sweeps(n: int, rng):
    """(name, domain text, mirror function name, inputs (tuple of float32 arrays), float64 reference)."""
    f = np.float32

    def uni(lo, hi):
        return np.concatenate([np.linspace(lo, hi, n // 2), rng.uniform(lo, hi, n - n // 2)]).astype(f)

    def logu(lo, hi):
        return np.exp(uni(np.log(lo), np.log(hi)).astype(np.float64)).astype(f)

    out = [
        ("sin", "[-pi/4, pi/4]", "nh_sinf", (uni(-np.pi / 4, np.pi / 4),), np.sin),
        ("sin", "[-100, 100]", "nh_sinf", (uni(-100, 100),), np.sin),
        ("sin", "[-1e4, 1e4] (float path beyond 128)", "nh_sinf", (uni(-1e4, 1e4),), np.sin),
        ("cos", "[-100, 100]", "nh_cosf", (uni(-100, 100),), np.cos),
        ("tan", "[-1.5, 1.5]", "nh_tanf", (uni(-1.5, 1.5),), np.tan),
        ("atan", "[-100, 100]", "nh_atanf", (uni(-100, 100),), np.arctan),
        ("atan2", "y, x in [-10, 10]", "nh_atan2f", (uni(-10, 10), rng.permutation(uni(-10, 10))), np.arctan2),
        ("asin", "[-1, 1]", "nh_asinf", (uni(-1, 1),), np.arcsin),
        ("acos", "[-1, 1]", "nh_acosf", (uni(-1, 1),), np.arccos),
        ("exp", "[-87, 88]", "nh_expf", (uni(-87, 88),), np.exp),
        ("log", "[1e-37, 1e38] log-uniform", "nh_logf", (logu(1e-37, 1e38),), np.log),
        ("sqrt", "[1e-37, 1e38] log-uniform", "nh_sqrtf", (logu(1e-37, 1e38),), np.sqrt),
        ("tanh", "[-10, 10]", "nh_tanhf", (uni(-10, 10),), np.tanh),
        ("sinh", "[-10, 10]", "nh_sinhf", (uni(-10, 10),), np.sinh),
        ("cosh", "[-10, 10]", "nh_coshf", (uni(-10, 10),), np.cosh),
        ("pow (integer path)", "x in [1e-6, 1e6] log-uniform, y in [-3, 3]", "nh_powf",
         (logu(1e-6, 1e6), uni(-3, 3)), np.power),
        ("pow (integer path)", "x in [0.5, 2], y in [-31.9, 31.9]", "nh_powf",
         (uni(0.5, 2), rng.permutation(uni(-31.9, 31.9))), np.power),
        ("pow (exp/log path, the fallback)", "x in [1e-6, 1e6] log-uniform, y in [-3, 3]", "exp_log",
         (logu(1e-6, 1e6), uni(-3, 3)), np.power),
        ("pow (exp/log path)", "x in [0.5, 2], 32 <= |y| < 100", "nh_powf",
         (uni(0.5, 2), (rng.choice([-1, 1], n) * uni(32, 100)).astype(f)), np.power),
        ("spow", "z in [-10, 10], p in [0.1, 2]", "nh_spowf", (uni(-10, 10), rng.permutation(uni(0.1, 2))),
         lambda z, p: np.sign(z) * np.abs(z) ** p),
    ]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000, help="points per sweep (default 1e6)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.points < 10 or a.points > 20_000_000:
        print("bench_math_accuracy: error: --points must be in [10, 2e7]", file=sys.stderr)
        return 2
    from nhgen.codegen.backends.c.render import math_mirror_module

    m = math_mirror_module()
    m["exp_log"] = lambda x, y: m["nh_expf"](y * m["nh_logf"](x))  # nh_powf's path outside the integer one
    rng = np.random.default_rng(a.seed)
    for name, domain, fname, args, ref in _sweeps(a.points, rng):
        with np.errstate(all="ignore"):
            got = m[fname](*args).astype(np.float64)
            r = ref(*[x.astype(np.float64) for x in args])
        ok = np.isfinite(r) & (np.abs(r) < 3.4e38)
        ulp = np.spacing(np.abs(r[ok]).astype(np.float32)).astype(np.float64)
        err = np.abs(got[ok] - r[ok]) / ulp
        big = np.abs(r[ok]) > 1e-30
        rel = np.abs(got[ok][big] - r[ok][big]) / np.abs(r[ok][big])
        worst = int(np.argmax(err))
        print(json.dumps({
            "function": name, "domain": domain, "points": int(ok.sum()),
            "max_ulp": round(float(err.max()), 3), "mean_ulp": round(float(err.mean()), 4),
            "max_rel": float(f"{rel.max():.3g}"),
            "worst_x": [float(x[ok][worst]) for x in args],
        }))
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
