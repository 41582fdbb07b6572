"""The derive-time fast path: SymPy's CSE preprocessing once per distinct node (the same result
as ``sympy.cse(optimizations="basic")``), tree walks once per node, the PFL form derived once,
and bundles derived in worker processes with the same files and the same one-line errors."""
from __future__ import annotations

import dataclasses
import os

import pytest
import sympy as sp
import sympy.core.sorting as sorting

from nhgen.codegen import dag
from nhgen.codegen.sample import sample_bundle
from nhgen.spec.functions import guard, sat, spow

x, y, z, k = sp.symbols("x y z k", real=True)
p = sp.Symbol("p", positive=True)


def _chain(depth: int) -> sp.Expr:
    """A tree that doubles at every level but has about 6 distinct nodes per level (as the
    chain rule builds them)."""
    e = x - y
    for i in range(depth):
        e = (e - k * z) * (sp.sin(e) - y / guard(e + 1, sp.Float(1e-3))) - sp.Rational(3, 2) * e
    return e


EXPRESSIONS = [
    -x - y,                                   # a common -1
    x / 2 + 1, 2 * x + 4 * y * z,             # rational content, clear=False
    sp.exp(-(x + 2)) + sp.exp(-(x + 2)) * y,  # the unevaluated exponent factor_terms protects
    sp.sqrt(2) * x + sp.sqrt(8) * y,          # radicals (radical=False)
    (2 + 2 * x) * (3 + 3 * x) - y,            # content of a product of sums
    spow(x - y, p) - k * sp.Abs(x - y) ** (p - 1) * (y - x),
    sat((y - x) / sp.Float(0.25)) + sp.atan2(y - z, x - z) ** 2,
    sp.Float(2.5) * x - sp.Float(2.5) * y + 1.0 * z,
    (x - y) ** sp.Rational(3, 2) - (y - x) ** 3 / guard(z - x, sp.Float(1e-6)),
    _chain(3),
]


def _cse(exprs, opts):
    return sp.cse(exprs, symbols=sp.numbered_symbols("_t"), optimizations=opts, order="canonical")


@pytest.mark.parametrize("i", range(len(EXPRESSIONS)))
def test_preprocessing_equals_sympy_basic(i):
    exprs = [EXPRESSIONS[i], EXPRESSIONS[i] * x + EXPRESSIONS[(i + 1) % len(EXPRESSIONS)]]
    with dag.memoised() as opts:
        ours = _cse(exprs, opts)
    assert sp.srepr(ours) == sp.srepr(_cse(exprs, "basic"))


def test_memoised_restores_sympy_on_error():
    saved = {c: c.__dict__["as_content_primitive"] for c in dag._CONTENT_CLASSES}
    count = sorting._node_count
    with pytest.raises(ZeroDivisionError):
        with dag.memoised():
            assert sorting._node_count is not count
            raise ZeroDivisionError
    assert sorting._node_count is count
    assert all(c.__dict__["as_content_primitive"] is f for c, f in saved.items())


def _tree_size(e, memo) -> int:
    if e not in memo:
        memo[e] = 1 + sum(_tree_size(a, memo) for a in e.args)
    return memo[e]


def test_each_distinct_node_once():
    """On a tree of 10^7 nodes and a few hundred distinct ones, ``as_content_primitive`` of a sum
    (the step ``factor_terms`` repeats at every level) runs once per distinct sum and flag."""
    e = _chain(10)
    distinct: dict = {}
    size = _tree_size(e, distinct)
    n_distinct = len(distinct)
    assert size > 10**7 and n_distinct < 300
    assert len(dag.atoms(e, sp.Basic)) == n_distinct
    calls = []
    orig = sp.Add.__dict__["as_content_primitive"]

    def counting(self, radical=False, clear=True):
        calls.append((self, radical, clear))
        return orig(self, radical=radical, clear=clear)

    sp.Add.as_content_primitive = counting
    try:
        with dag.memoised() as opts:
            opts[1][0](opts[0][0](e))
    finally:
        sp.Add.as_content_primitive = orig
    n_calls, n_unique = len(calls), len(set(calls))
    assert 0 < n_calls == n_unique < 300
    assert dag.free_symbols(e) == {x, y, z, k}


def test_walks_equal_sympy_methods():
    a = sp.Symbol("a", real=True)
    exprs = [_chain(3), sp.Integral(x * y, (x, 0, 1)) + y, sp.Derivative(sp.Function("f")(x, y), x) * z,
             sp.Lambda(x, x + z)(y), sp.Sum(x * k, (k, 1, 3)) - a]
    for e in exprs:
        assert dag.free_symbols(e) == e.free_symbols, e
        assert dag.atoms(e, sp.Add) == e.atoms(sp.Add), e
        assert dag.atoms(e, guard) == e.atoms(guard), e
    rule = {x - y: sp.Mul._from_args([sp.S.NegativeOne, y - x]), z: sp.Integer(3)}
    for e in exprs[:1] + EXPRESSIONS:
        assert sp.srepr(dag.xreplace(e, rule, {})) == sp.srepr(e.xreplace(rule))


def test_pfl_form_derived_once_and_copied():
    from nhgen.model import load_model
    from nhgen.symbolic import pfl

    m = load_model("usv")
    a = pfl.derive_pfl(m)
    a.zdot[0] = sp.Integer(0)          # a caller's copy: the next caller must not see it
    a.input_map.clear()
    b = pfl.derive_pfl(load_model("usv"))
    fresh = pfl._derive_pfl(load_model("usv"), "pfl")
    assert b.zdot == fresh.zdot and b.input_map == fresh.input_map and b.input_map
    assert b.system.drift == fresh.system.drift and b.inverse == fresh.inverse


# -- the process pool ---------------------------------------------------------------------

def _registry(monkeypatch, bundles):
    from nhgen import laws
    monkeypatch.setattr(laws, "registry", lambda project=None: {"demo": bundles})


def _pid_bundle(name):
    def law():
        b = sample_bundle("demo", name)
        return dataclasses.replace(b, doc=f"{b.doc} pid {os.getpid()}")
    return law


def test_pool_gives_the_serial_files(monkeypatch):
    from nhgen.derive import render_models

    _registry(monkeypatch, {"toy": sample_bundle, "other": lambda: sample_bundle("demo", "other")})
    serial = render_models(["demo"], progress=False, cache=False, jobs=1)
    pooled = render_models(["demo"], progress=False, cache=False, jobs=2)
    assert serial == pooled and "demo/c/other.c" in pooled and "demo/c/toy.c" in pooled

    _registry(monkeypatch, {"a": _pid_bundle("a"), "b": _pid_bundle("b")})
    here = f"pid {os.getpid()}"
    pooled = render_models(["demo"], progress=False, cache=False, jobs=2)
    assert here not in pooled["demo/c/a.c"] and here not in pooled["demo/c/b.c"]
    assert here in render_models(["demo"], progress=False, cache=False, jobs=1)["demo/c/a.c"]


def test_pool_errors_are_the_serial_errors(monkeypatch, tmp_path, capsys):
    from nhgen import cli
    from nhgen.errors import ModelError

    def bad():
        raise ModelError("models/demo.toml", "states.q", "unknown symbol")

    def worse():
        raise ModelError("models/demo.toml", "states.r", "second error")

    _registry(monkeypatch, {"toy": sample_bundle, "bad": bad, "worse": worse})
    for jobs in ("1", "2"):
        assert cli.main(["derive", "demo", "--out", str(tmp_path), "--jobs", jobs]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1] == "nhgen: error: models/demo.toml: states.q: unknown symbol", err
        assert not (tmp_path / "demo").exists()                 # nothing half-written
    assert cli.main(["derive", "demo", "--out", str(tmp_path), "--jobs", "0"]) == 2
    assert capsys.readouterr().err.strip() == "nhgen: error: --jobs: must be at least 1"


def test_pool_worker_killed_is_one_line(monkeypatch, tmp_path, capsys):
    """A worker that dies (here: exits at once) is a one-line error, exit 2, nothing written."""
    from nhgen import cli

    def dies():
        os._exit(9)

    _registry(monkeypatch, {"toy": sample_bundle, "dies": dies})
    assert cli.main(["derive", "demo", "--out", str(tmp_path), "--jobs", "2"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("nhgen derive: demo/toy: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("nhgen: error: a derive worker process ended abruptly (out of memory?) before demo/")
    assert not (tmp_path / "demo").exists()


def test_gate_threshold_is_the_chi_square_quantile():
    """The EKF gate (model/estimator.py) without scipy.stats: equal, bit for bit, to chi2.ppf."""
    from scipy.stats import chi2

    from nhgen.model.estimator import EstimatorSpec

    for gate in (0.9, 0.95, 0.99, 0.999, 0.9973):
        for k in range(1, 7):
            spec = EstimatorSpec.__new__(EstimatorSpec)
            object.__setattr__(spec, "gate", gate)
            object.__setattr__(spec, "measures", tuple(f"s{i}" for i in range(k)))
            assert spec.gate_threshold == float(chi2.ppf(gate, k)), (gate, k)
