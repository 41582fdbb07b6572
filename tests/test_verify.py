"""Numeric verification: every backend against SymPy, singular set and NaN behaviour."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import derived, guarded_bundles, registered_bundles, require_tool
from nhgen import project

GENERATED_DIR = project.current().generated
from nhgen.runtime import load_casadi, load_mirror, load_numpy
from nhgen.codegen.render import render_bundle
from nhgen.codegen.sample import sample_bundle
from nhgen.verify.compare import eval_batch, eval_casadi, eval_scalar, format_report, run_c, build_c, verify_bundle

NOM = [2.0, 0.5, 0.6, 1.5]



def test_toy_bundle_all_backends_1000_points(toy_root):
    require_tool("gcc")
    b = sample_bundle()
    rep = verify_bundle(b, root=toy_root, points=1000, arm=False)
    lines = format_report(b, rep, 1000)
    assert all(line.startswith("ok") for line in lines), "\n".join(lines)
    assert set(rep["toy_law"]) == {"numpy", "numpy_batch", "casadi", "float32_mirror", "c_host",
                                   "c_host_ctypes"}
    assert rep["toy_law"]["c_host"].bit_mismatch == 0
    assert rep["toy_law"]["c_host_ctypes"].bit_mismatch == 0


SINGULAR_ROWS = [
    # x, y, theta, v | k, lambda, gamma, phi | x_r     expected status
    ([0.3, 0.2, 0.1, 0.0], 1),        # v exactly 0: +eps
    ([0.3, 0.2, 0.1, -0.0], 1),       # -0 counts as 0: +eps
    ([0.3, 0.2, 0.1, 5e-4], 1),       # 0 < v < eps
    ([0.3, 0.2, 0.1, -5e-4], 1),      # -eps < v < 0: -eps
    ([0.5, 0.0, 0.1, 0.5], 1),        # x^2 + y^2 - 1/4 exactly 0 (second guard)
    ([0.3, 0.2, 0.1, 0.5], 0),
    ([0.3, 0.2, 0.1, 0.001], 0),      # |v| = eps is not singular (float32(0.001) >= eps in both)
    ([math.nan, 0.2, 0.1, 0.5], 2),
    ([0.3, math.inf, 0.1, 0.5], 2),
    ([0.3, 0.2, 0.1, math.nan], 2),   # NaN in a guarded denominator: NONFINITE wins
]


def test_singular_set_and_nonfinite_identical_everywhere(toy_root):
    require_tool("gcc")
    b = sample_bundle()
    spec = b.functions[0]
    X = np.array([s + NOM + [0.1] for s, _ in SINGULAR_ROWS], dtype=np.float32).astype(np.float64)
    want = np.array([st for _, st in SINGULAR_ROWS])
    results = {
        "numpy": eval_scalar(load_numpy("demo", "toy", root=toy_root), spec, X),
        "batch": eval_batch(load_numpy("demo", "toy", batch=True, root=toy_root), spec, X),
        "casadi": eval_casadi(load_casadi("demo", "toy", root=toy_root), spec, X),
        "mirror": eval_batch(load_mirror("demo", "toy", root=toy_root), spec, X),
    }
    exe = build_c(b, toy_root, toy_root / "build", "host")
    results["c_host"] = run_c(exe, b, {"toy_law": X, "toy_kinematics": X[:, :4]}, "host")["toy_law"]
    for name, (outs, status) in results.items():
        assert list(np.asarray(status)) == list(want), name
        u = np.asarray(outs[0], dtype=float)
        # NONFINITE: safe values (0, 7) clamped to the limits [-5, 5] -> (0, 5); w -> 0
        assert np.array_equal(u[want == 2], np.tile([0.0, 5.0], ((want == 2).sum(), 1))), name
        assert np.all(np.asarray(outs[1], dtype=float)[want == 2] == 0.0), name
        # the guard used +eps at v = +-0 and sign(v) eps inside the band: -lambda cos^3 v / g
        assert np.all(np.isfinite(u)), name
    ref = np.asarray(results["numpy"][0][0])
    for name in ("batch", "casadi"):
        np.testing.assert_allclose(np.asarray(results[name][0][0], float), ref, rtol=1e-12, atol=1e-12)
    for name in ("mirror", "c_host"):
        np.testing.assert_allclose(np.asarray(results[name][0][0], float), ref, rtol=5e-5, atol=1e-5)
    assert np.array_equal(np.asarray(results["mirror"][0][0], np.float32).view(np.uint32),
                          np.asarray(results["c_host"][0][0], np.float32).view(np.uint32))


def test_guard_value_at_zero_is_plus_eps(toy_root):
    mod = load_numpy("demo", "toy", root=toy_root)
    # u1 = -k spow(s, gamma) - lambda cos^3(theta) v / guard(v): with v = 0 the second term is 0
    # whatever the guard returns, so probe through a bundle whose output is 1/guard(d)
    import sympy as sp
    from nhgen.spec.ir import Argument, Bundle, FunctionSpec, Output
    from nhgen.spec.functions import guard

    d = sp.Symbol("d")
    spec = FunctionSpec("inv", (Argument("a", (d,)),), (Output("y", (1 / guard(d, sp.Float(0.25)),)),))
    files = render_bundle(Bundle("demo", "inv", (spec,)), backends=("numpy",)).files
    ns: dict = {}
    exec(compile(files["demo/numpy/inv.py"], "inv", "exec"), ns)
    assert ns["inv"]([0.0]) == ((4.0,), 1)
    assert ns["inv"]([-0.1]) == ((-4.0,), 1)
    assert ns["inv"]([0.5]) == ((2.0,), 0)
    assert mod.STATUS_SINGULAR == 1


@pytest.mark.slow
@pytest.mark.parametrize("model,bundle", registered_bundles())
def test_registered_laws_verify(model, bundle):
    """Every registered law, every double backend and the host C, at 1000 random points."""
    require_tool("gcc")
    b = derived(model, bundle)
    rep = verify_bundle(b, points=1000, arm=False)
    lines = format_report(b, rep, 1000)
    bad = [line for line in lines if not line.startswith("ok")]
    # bit-exactness of C and mirror, and the double backends, hold for every law
    for per in rep.values():
        for name in ("numpy", "numpy_batch", "casadi"):
            assert per[name].ok, "\n".join(lines)
        for name in ("c_host", "c_host_ctypes"):
            assert per[name].bit_mismatch == 0, "\n".join(lines)
            assert per[name].status_mismatch == 0, "\n".join(lines)
    # float backends within 5e-5 |ref| + 1e-5 max|ref_j| at every point (docs/codegen.md,
    # "float32 accuracy": the worst case is the tracking law's yaw moment, condition number
    # up to ~1e5 where it cancels, covered by the absolute floor tied to the output's range)
    assert not bad, "\n".join(bad)


def _singular_cases():
    # Known defect, kept visible: the EKF camera update divides the adjugate by guard(det S, 1e-30).
    # Its zero set (zero covariance and zero camera noise, outside the filter's domain) is found by
    # the all-inputs-at-zero point of singular_set_points; there the double backends report
    # SINGULAR with finite outputs, but in float32 the Joseph form's (1/eps)^2 = 1e60 overflows and
    # the NXT C and its mirror report NONFINITE.  strict: the day the backends agree, this fails.
    known = {("diffdrive", "ekf"), ("usv", "ekf")}
    return [pytest.param(m, b, marks=pytest.mark.xfail(strict=True, reason="float32 overflow of (1/eps)^2 at "
                                                                        "det(S) = 0 in the EKF update"))
            if (m, b) in known else (m, b) for m, b in guarded_bundles()]


@pytest.mark.parametrize("model,bundle", _singular_cases())
def test_registered_laws_on_their_singular_set(model, bundle, tmp_path):
    """Points exactly on d = 0 for every guard (brentq along random lines, or least squares
    for a norm; rounded to float32).  Every backend gives the same status, SINGULAR (or
    NONFINITE where the law has a further unguarded singularity there), and finite outputs;
    the C through ctypes is bit-identical to the mirror.  Where d changes sign through its zero
    set, on SINGULAR rows the double backends return the law evaluated with guard = +eps or
    -eps (the sign follows the rounding of d ~ 0) to 1e-9, and the float backends are bounded
    by that value plus the output's range over regular points.  The float backends are not
    accurate there in general: a numerator that also vanishes on the singular set is divided
    by eps (docs/codegen.md, "Singular-set points")."""
    from nhgen.verify.compare import (build_shared, reference_with_guard, run_ctypes, sample,
                                      singular_set_points)

    require_tool("gcc")
    b = derived(model, bundle)
    scal = load_numpy(model, bundle)
    bat = load_numpy(model, bundle, batch=True)
    cas = load_casadi(model, bundle)
    mir = load_mirror(model, bundle)
    lib = build_shared(b, GENERATED_DIR, tmp_path)
    rng = np.random.default_rng(1)
    checked = 0
    for f in b.functions:
        regular, _ = eval_batch(bat, f, sample(f, 200, rng))
        span = np.maximum(1.0, np.abs(np.hstack(regular)).max(0))  # output range, regular points
        for g, X, kind in singular_set_points(f, 4, rng):
            got = {
                "numpy": eval_scalar(scal, f, X), "numpy_batch": eval_batch(bat, f, X),
                "casadi": eval_casadi(cas, f, X), "mirror": eval_batch(mir, f, X),
                "c_host_ctypes": run_ctypes(lib, b, {f.name: X})[f.name],
            }
            want = np.asarray(got["numpy"][1])
            assert set(want) <= {1, 2}, (f.name, g, want)
            sing = want == 1
            refs = None
            if kind == "crossing":
                refs = [np.hstack(reference_with_guard(f, X, g, s)) for s in (1.0, -1.0)]
                scale = np.maximum(1.0, np.maximum(np.abs(refs[0]).max(0), np.abs(refs[1]).max(0)))
            for name, (outs, status) in got.items():
                where = (model, bundle, f.name, name, g)
                v = np.hstack([np.asarray(o, dtype=float) for o in outs])
                assert list(np.asarray(status)) == list(want), where
                assert np.all(np.isfinite(v)), where
                if refs is None:
                    continue
                if name in ("numpy", "numpy_batch", "casadi"):
                    ok = [np.all(np.abs(v - r) <= 1e-9 * np.abs(r) + 1e-10 * scale, axis=1) for r in refs]
                    assert np.all((ok[0] | ok[1])[sing]), where
                else:
                    bound = np.maximum(np.abs(refs[0]), np.abs(refs[1])) + span
                    assert np.all((np.abs(v) <= bound)[sing]), where
            m = np.hstack([np.asarray(o, np.float32) for o in got["mirror"][0]]).view(np.uint32)
            c = np.hstack([np.asarray(o, np.float32) for o in got["c_host_ctypes"][0]]).view(np.uint32)
            assert np.array_equal(m, c), (f.name, g)
            checked += int(sing.sum())
    assert checked > 0


@pytest.mark.arm
def test_verify_cli_reports_arm_instructions_and_fails_on_unaligned(capsys, monkeypatch):
    """``nhgen verify`` runs every function under Unicorn (TI925T): one line per function with
    the instructions per call; an unaligned access makes the run fail (exit 1)."""
    from nhgen.laws import registry
    from nhgen.toolchain import gcc, qemu, unicorn
    from nhgen.verify.compare import verify_cli

    for t in ("gcc", gcc.ARM_CC, qemu.QEMU, "py:unicorn", "py:elftools"):
        require_tool(t)
    assert verify_cli(["diffdrive"], points=20) == 0
    out = capsys.readouterr().out.splitlines()
    for name, fn in registry()["diffdrive"].items():
        for f in fn().functions:
            line = [ln for ln in out if f"diffdrive/{name}/{f.name} " in ln and "c_armv4t_unicorn" in ln]
            assert len(line) == 1 and line[0].startswith("ok") and "instructions/call min" in line[0], out

    def unaligned(self, name, *a, **k):
        raise unicorn.UnalignedAccess(f"{name}: unaligned 4-byte access at 0x70000002")

    monkeypatch.setattr(unicorn.UnicornCaller, "call", unaligned)
    assert verify_cli(["diffdrive"], points=20) == 1
    out = capsys.readouterr().out.splitlines()
    fails = [ln for ln in out if ln.startswith("FAIL")]
    assert fails and all("c_armv4t_unicorn" in ln and "unaligned" in ln for ln in fails), out
