"""The host C batch backend (``nhgen.runtime.load_cbatch``, ``<bundle>_batch.c``).

Bit-identical to the float32 mirror (so to the scalar C, which tests/test_verify.py checks
against the mirror), status included, on random points of every registered bundle, on
NaN/inf rows, on the sample bundle's constructed guard points and on points exactly on the
singular set of the USV laws; within the float tolerance of the double numpy backend; the
same bits whatever the thread split; the libm variant really uses libm and stays within
tolerance; the cache is keyed honestly; bad input is one line.  The float tolerance against
SymPy is checked on the USV laws on nhgen verify's points."""
from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from conftest import derived, registered_bundles, require_tool
from nhgen import runtime
from nhgen.errors import ArgumentError, ModelError
from nhgen.runtime import cbatch, load_cbatch, load_mirror, load_numpy
from nhgen.toolchain import ToolMissing

FLOAT_RTOL, FLOAT_FLOOR = 5e-5, 1e-5   # nhgen.verify.compare's float tolerance


@pytest.fixture(scope="module", autouse=True)
def _cache(tmp_path_factory):
    """One fresh library cache for this module (the user's cache is left alone)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("NHGEN_CACHE_DIR", str(tmp_path_factory.mktemp("cbatch_cache")))
    yield
    mp.undo()


def _points(manifest: dict, fn: dict, n: int, rng) -> list[np.ndarray]:
    """Random arguments from the manifest alone: each symbol in its range, a parameter
    without one at nominal +- 5 %, anything else in [-1, 1]; rounded to float32."""
    syms = manifest["symbols"]
    nominal = dict(zip(manifest["parameters"]["names"], manifest["parameters"]["nominal"]))
    out = []
    for a in fn["inputs"]:
        cols = []
        for s in a["symbols"]:
            lo, hi = syms.get(s, {}).get("range") or (
                sorted((0.95 * nominal[s], 1.05 * nominal[s])) if s in nominal else (-1.0, 1.0))
            cols.append(rng.uniform(lo, hi, n))
        out.append(np.stack(cols, axis=1).astype(np.float32).astype(np.float64))
    return out


def _with_nonfinite(args: list[np.ndarray]) -> list[np.ndarray]:
    """Extra rows: NaN, +inf, -inf and 1e39 (inf once rounded to float32) in the first
    component of each argument."""
    extra = []
    for j in range(len(args)):
        for bad in (math.nan, math.inf, -math.inf, 1e39):
            row = [a[:1].copy() for a in args]
            row[j][0, 0] = bad
            extra.append(row)
    return [np.vstack([a] + [e[j] for e in extra]) for j, a in enumerate(args)]


def _bits(outs) -> np.ndarray:
    return np.hstack([np.asarray(o, dtype=np.float32) for o in outs]).view(np.uint32)


@pytest.mark.parametrize("model,bundle", registered_bundles())
def test_bit_identical_to_the_mirror_on_random_points(model, bundle):
    require_tool("gcc")
    lib = load_cbatch(model, bundle)
    mir = load_mirror(model, bundle)
    rng = np.random.default_rng(7)
    for fn in lib.manifest["functions"]:
        args = _with_nonfinite(_points(lib.manifest, fn, 3000, rng))
        *outs, status = lib.call(fn["name"], *args)
        with np.errstate(over="ignore"):     # the mirror's cast of 1e39 to float32
            *m_outs, m_status = getattr(mir, fn["name"])(*args)
        assert np.array_equal(_bits(outs), _bits(m_outs)), (model, bundle, fn["name"])
        assert np.array_equal(status, np.asarray(m_status)), (model, bundle, fn["name"])
        assert status.dtype == np.int64 and outs[0].dtype == np.float32
        assert (status[-4 * len(args):] == 2).all()           # the NaN/inf rows: NONFINITE


@pytest.mark.parametrize("bundle", ["setpoint_smc", "tracking_smc"])
def test_usv_laws_within_the_verify_tolerance(bundle):
    """On nhgen verify's points (FunctionSpec ranges, NaN/inf rows) against SymPy's float64
    evaluation: the float tolerance and the reference status (compare.compare_values), and
    the double numpy backend within the same tolerance."""
    from nhgen.verify.compare import compare_values, reference, sample, special_points, split_args

    require_tool("gcc")
    b = derived("usv", bundle)
    lib = load_cbatch("usv", bundle)
    bat = load_numpy("usv", bundle, batch=True)
    rng = np.random.default_rng(0)
    for f in b.functions:
        X = sample(f, 1000, rng)
        X = np.vstack([X, special_points(f, X)])
        *outs, status = lib.call(f.name, *split_args(f, X))
        ref = reference(f, X)
        res = compare_values("c_batch", outs, status, ref, double=False)
        assert res.ok, (f.name, res)
        assert (status == 2).sum() >= 3 * len(f.inputs)
        *d_outs, d_status = getattr(bat, f.name)(*split_args(f, X))
        same = status == np.asarray(d_status)
        assert same.all() or np.all(ref.border[~same]), f.name
        got, want = np.hstack(outs).astype(float)[same], np.hstack(d_outs)[same]
        scale = np.maximum(1.0, np.abs(want).max(0))
        assert np.all(np.abs(got - want) <= FLOAT_RTOL * np.abs(want) + FLOAT_FLOOR * scale), f.name


def test_thread_split_and_broadcast_give_the_same_bits():
    require_tool("gcc")
    one = load_cbatch("usv", "tracking_smc", threads=1)
    two = load_cbatch("usv", "tracking_smc", threads=2)
    fn = one.manifest["functions"][0]
    n = 4 * cbatch.MIN_ROWS_PER_THREAD + 17                      # an uneven split
    args = _points(one.manifest, fn, n, np.random.default_rng(3))
    params = one.param_vector()
    r1 = one.tracking_law(*args[:3], params)                     # float64, (k,) parameters: step 0
    r2 = two.tracking_law(*args[:3], np.tile(params, (n, 1)))    # (N, k): row step 1 struct
    r3 = two.tracking_law(*[a.astype(np.float32) for a in args[:3]], params[None, :].astype(np.float32))
    r4 = two.tracking_law(*[np.asfortranarray(a) for a in args[:3]], params)   # column-major views
    wide = np.hstack(args[:3])                                    # column slices of one array
    r5 = two.tracking_law(wide[:, :6], wide[:, 6:8], wide[:, 8:], params)
    for r in (r2, r3, r4, r5):
        assert np.array_equal(_bits(r1[:-1]), _bits(r[:-1])) and np.array_equal(r1[-1], r[-1])
    rev = two.tracking_law(*[a[::-1] for a in args[:3]], params)  # negative row strides
    assert np.array_equal(_bits(rev[:-1]), _bits([o[::-1] for o in r1[:-1]]))
    # a single point: all arguments (k,) -> outputs (m,), a scalar status
    single = two.tracking_law(*[a[5] for a in args[:3]], params)
    assert single[0].shape == (2,) and int(single[-1]) == int(r1[-1][5])
    assert np.array_equal(_bits([single[0][None]]), _bits([r1[0][5:6]]))
    # through the runtime's keyword interface
    law = runtime.load_bundle("usv", "tracking_smc", "cbatch").function("tracking_law")
    out = law(state=args[0], integrals=args[1], target=args[2])
    assert np.array_equal(_bits([out["input"]]), _bits([r1[0]]))


def test_constructed_guard_points_of_the_sample_bundle(toy_root):
    """d = 0, -0, inside the band, |d| = eps, the second guard exactly 0, NaN/inf: the same
    status and bits as the mirror (tests/test_verify.py checks the same rows on every backend)."""
    from test_verify import NOM, SINGULAR_ROWS

    require_tool("gcc")
    X = np.array([s + NOM + [0.1] for s, _ in SINGULAR_ROWS], dtype=np.float32).astype(np.float64)
    want = [st for _, st in SINGULAR_ROWS]
    args = [X[:, :4], X[:, 4:8], X[:, 8:]]
    lib = load_cbatch("demo", "toy", root=toy_root)
    *outs, status = lib.toy_law(*args)
    *m_outs, m_status = load_mirror("demo", "toy", root=toy_root).toy_law(*args)
    assert list(status) == want == list(m_status)
    assert np.array_equal(_bits(outs), _bits(m_outs))
    u = outs[0].astype(float)
    assert np.array_equal(u[np.array(want) == 2], np.tile([0.0, 5.0], (want.count(2), 1)))


@pytest.mark.parametrize("bundle", ["setpoint_smc", "tracking_smc"])
def test_usv_laws_on_their_singular_set(bundle):
    """Points exactly on d = 0 of every guard (compare.singular_set_points): SINGULAR (or
    NONFINITE) as the mirror, finite outputs, the mirror's bits."""
    from nhgen.verify.compare import singular_set_points, split_args

    require_tool("gcc")
    b = derived("usv", bundle)
    lib = load_cbatch("usv", bundle)
    mir = load_mirror("usv", bundle)
    rng = np.random.default_rng(1)
    singular = 0
    for f in b.functions:
        for g, X, kind in singular_set_points(f, 4, rng):
            args = split_args(f, X)
            *outs, status = lib.call(f.name, *args)
            *m_outs, m_status = getattr(mir, f.name)(*args)
            assert set(status) <= {1, 2} and np.array_equal(status, m_status), (f.name, g)
            assert np.all(np.isfinite(np.hstack(outs)))
            assert np.array_equal(_bits(outs), _bits(m_outs)), (f.name, g)
            singular += int((status == 1).sum())
    assert singular > 0


def test_libm_variant_uses_libm_within_tolerance():
    require_tool("gcc")
    own = load_cbatch("usv", "tracking_smc")
    libm = load_cbatch("usv", "tracking_smc", libm=True)
    assert own.path != libm.path
    fn = own.manifest["functions"][0]
    args = _points(own.manifest, fn, 4000, np.random.default_rng(5))
    a, b = own.tracking_law(*args), libm.tracking_law(*args)
    *ref, ref_st = load_numpy("usv", "tracking_smc", batch=True).tracking_law(*args)
    diff = (_bits(a[:-1]) != _bits(b[:-1])).any(axis=1)
    assert diff.sum() > 100          # not the own math: other bits on many rows
    same = (b[-1] == np.asarray(ref_st))
    assert same.mean() > 0.99
    got, want = np.hstack(b[:-1]).astype(float), np.hstack(ref)
    scale = np.maximum(1.0, np.abs(want[same]).max(0))
    assert np.all(np.abs(got - want)[same] <= FLOAT_RTOL * np.abs(want[same]) + FLOAT_FLOOR * scale)


def test_cache_is_built_once_and_keyed_by_the_sources(tmp_path, monkeypatch):
    require_tool("gcc")
    monkeypatch.setenv("NHGEN_CACHE_DIR", str(tmp_path / "cache"))
    from nhgen import project

    gen = project.current().generated
    root = tmp_path / "gen"
    shutil.copytree(gen / "usv", root / "usv")
    shutil.copytree(gen / "c_common", root / "c_common")
    first = load_cbatch("usv", "pfl", root=root)
    built = sorted((tmp_path / "cache").rglob("*.so"))
    assert built == [first.path]
    stamp = first.path.stat().st_mtime_ns
    again = load_cbatch("usv", "pfl", root=root)
    assert again.path == first.path and again.path.stat().st_mtime_ns == stamp
    # a change to the shared math header is a new library
    h = root / "c_common" / "nh_math.h"
    h.write_text(h.read_text() + "\n/* changed */\n")
    third = load_cbatch("usv", "pfl", root=root)
    assert third.path != first.path and len(list((tmp_path / "cache").rglob("*.so"))) == 2
    # the cache stays bounded: CACHE_KEEP libraries per bundle and math choice
    monkeypatch.setattr(cbatch, "CACHE_KEEP", 2)
    h.write_text(h.read_text() + "\n/* changed again */\n")
    fourth = load_cbatch("usv", "pfl", root=root)
    assert sorted((tmp_path / "cache").rglob("*.so")) == sorted([third.path, fourth.path])
    # a hand-edited bundle source is refused, naming the file
    c = root / "usv" / "c" / "pfl_batch.c"
    c.write_text(c.read_text() + "\n")
    with pytest.raises(ModelError, match="pfl_batch.c.*does not match its manifest"):
        load_cbatch("usv", "pfl", root=root)


def test_no_host_compiler_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(ToolMissing, match="no host C compiler") as exc:
        load_cbatch("usv", "pfl")
    assert "\n" not in str(exc.value)


def test_bad_arguments_name_the_argument():
    require_tool("gcc")
    lib = load_cbatch("usv", "tracking_smc")
    fn = lib.manifest["functions"][0]
    args = _points(lib.manifest, fn, 10, np.random.default_rng(0))
    with pytest.raises(ArgumentError, match="state.*expected \\(6,\\) or \\(N, 6\\)"):
        lib.tracking_law(args[0][:, :5], *args[1:])
    with pytest.raises(ArgumentError, match="different row counts"):
        lib.tracking_law(args[0][:4], *args[1:])
    with pytest.raises(ArgumentError, match="integrals.*not an array of numbers"):
        lib.tracking_law(args[0], [["a", "b"]], *args[2:])
    with pytest.raises(ArgumentError, match="takes 4 arguments"):
        lib.tracking_law(*args[:3])


def test_bench_stops_with_one_line_when_a_peer_package_is_missing():
    """bench/bench_codegen.py: exit 2 and one line naming the package, no traceback."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    code = ("import sys, peers, bench_codegen; peers.PACKAGES['symforce'] = 'symforce_missing_for_test'; "
            "sys.exit(bench_codegen.main(['--no-arm']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root,
                       env={**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{root / 'bench'}"})
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "bench_codegen: error: peer package(s) not installed: symforce_missing_for_test "
        "(pip install 'nhgen[bench]', or run with --no-peers)"]
    assert p.stdout == ""
