"""``nhgen check`` answers right (issue 10): each expected answer is known independently.

The independent answers are hand computations written out here (brackets by
``_hand_bracket``, a component-wise routine that shares no code with
``nhgen.symbolic.lie``, and ranks by numpy's SVD at chosen points).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import sympy as sp

from nhgen import project
from nhgen.analysis import check_model
from nhgen.cli import main
from nhgen.spec.functions import spow
from nhgen.symbolic.dynamics import ControlAffineSystem, control_affine
from nhgen.symbolic.lie import accessibility, brockett, real_zero

x1, x2, x3 = sp.symbols("x1 x2 x3", real=True)
u1, u2 = sp.symbols("u1 u2", real=True)


def _sys(F, gs, xs, us, name="probe"):
    return ControlAffineSystem(name, tuple(xs), tuple(us), sp.Matrix(F), tuple(sp.Matrix(g) for g in gs))


def _hand_bracket(f, g, x):
    """[f, g]_i = sum_j (dg_i/dx_j f_j - df_i/dx_j g_j), written component by component."""
    n = len(x)
    return sp.Matrix([sum(sp.diff(g[i], x[j]) * f[j] - sp.diff(f[i], x[j]) * g[j] for j in range(n))
                      for i in range(n)])


def _numeric_rank(cols, x, point):
    syms = sorted(set().union(*(c.free_symbols for c in cols)), key=str)
    f = sp.lambdify(syms, sp.Matrix.hstack(*cols), "numpy")
    by_name = {str(k): v for k, v in point.items()}
    M = np.array(f(*[float(by_name[str(s)]) for s in syms]), dtype=float)
    return int(np.linalg.matrix_rank(M, tol=1e-9))


def _drop(rec):
    return sorted(rec["rank_drop_set"])


# -- 1. the rank-drop set is that of the distribution, not of one basis --------------------

def test_drop_set_of_the_distribution_not_of_a_basis():
    """g1 = e1, g2 = e2 + sin(x1) e3 at depth 3: rank 3 everywhere."""
    g1, g2 = sp.Matrix([1, 0, 0]), sp.Matrix([0, 1, sp.sin(x1)])
    xs = (x1, x2, x3)
    b21 = _hand_bracket(g2, g1, xs)                  # -cos(x1) e3
    b121 = _hand_bracket(g1, b21, xs)                # sin(x1) e3
    m1 = sp.Matrix.hstack(g1, g2, b21).det()
    m2 = sp.Matrix.hstack(g1, g2, b121).det()
    assert sp.simplify(m1 ** 2 + m2 ** 2) == 1       # two maximal minors with no common zero
    r = accessibility(_sys([0, 0, 0], [g1, g2], xs, (u1, u2)), 3)
    assert r.rank == 3 and r.rank_drop == []
    # at depth 2 only [g2,g1] is there: the rank drops where cos(x1) = 0, on both branches
    r2 = accessibility(_sys([0, 0, 0], [g1, g2], xs, (u1, u2)), 2)
    assert sorted(c.text for c in r2.rank_drop) == ["cos(x1) = 0"]
    assert _numeric_rank([g1, g2, b21], xs, {x1: sp.pi / 2, x2: 0.3, x3: 0.1}) == 2


def test_usv_pfl_depth_3_drops_where_z5_and_z6_vanish():
    rec = check_model("usv", depth=3)
    assert rec["rank_drop_set"] == ["z5 = 0 and z6 = 0"] and rec["rank_drop_possible"] == []
    # independently: the depth-3 fields of the PFL system (3.17), by the hand routine
    from nhgen.analysis import analysed_system
    from nhgen.model import load_model
    s = analysed_system(load_model("usv"))
    z = s.states
    F, (g1, g2) = s.drift, s.fields
    lvl1 = [g1, g2]
    lvl2 = [_hand_bracket(X, Y, z) for Y in lvl1 for X in (F, g1, g2)]
    lvl3 = [_hand_bracket(X, Y, z) for Y in lvl2 for X in (F, g1, g2)]
    cols = lvl1 + lvl2 + lvl3
    mr, dr = sp.Symbol("mr", positive=True), sp.Symbol("dr", positive=True)
    par = {sp.Symbol(str(p), positive=True): v for p, v in ((mr, sp.Rational(49, 60)), (dr, sp.Rational(65, 12)))}
    par = {s_: v for s_ in set().union(*(c.free_symbols for c in cols)) for p, v in par.items() if str(s_) == str(p)}
    base = {z[0]: 0.3, z[1]: -0.2, z[2]: 0.7, z[3]: 0.4}
    assert _numeric_rank(cols, z, {**par, **base, z[4]: 0, z[5]: 0.6}) == 6     # z5 = 0 alone: full
    assert _numeric_rank(cols, z, {**par, **base, z[4]: 0.5, z[5]: 0}) == 6     # z6 = 0 alone: full
    assert _numeric_rank(cols, z, {**par, **base, z[4]: 0, z[5]: 0}) < 6        # both: it drops


def test_vessel_in_body_velocities_depth_3_drops_where_u_and_r_vanish():
    x, y, psi, u, v, r = sp.symbols("x y psi u v r", real=True)
    m11, m22, m33, d1, d2, d3 = sp.symbols("m11 m22 m33 d1 d2 d3", positive=True)
    f, T = sp.symbols("f T", real=True)
    rhs = sp.Matrix([u * sp.cos(psi) - v * sp.sin(psi), u * sp.sin(psi) + v * sp.cos(psi), r,
                     (f + m22 * v * r - d1 * u) / m11, (-m11 * u * r - d2 * v) / m22,
                     (T - (m22 - m11) * u * v - d3 * r) / m33])
    s = control_affine("vessel", rhs, (x, y, psi, u, v, r), (f, T))
    res = accessibility(s, 3)
    assert [c.text for c in res.rank_drop] == ["r = 0 and u = 0"]
    g1, g2 = s.fields
    X = s.states
    cols = [g1, g2] + [_hand_bracket(A, B, X) for B in (g1, g2) for A in (s.drift, g1, g2)]
    cols += [_hand_bracket(A, B, X) for B in cols[2:] for A in (s.drift, g1, g2)]
    par = {m11: 2, m22: 3, m33: sp.Rational(1, 5), d1: 1, d2: 4, d3: sp.Rational(1, 3)}
    pt = {x: 0.1, y: 0.2, psi: 0.3, v: 0.4}
    assert _numeric_rank(cols, X, {**par, **pt, u: 0, r: 0.5}) == 6
    assert _numeric_rank(cols, X, {**par, **pt, u: 0.5, r: 0}) == 6
    assert _numeric_rank(cols, X, {**par, **pt, u: 0, r: 0}) < 6


# -- 2. factors with no real zero are no drop set ---------------------------------------------

@pytest.mark.parametrize("factor", [-x1 ** 2 - 1, sp.exp(x1), x1 ** 2 + x2 ** 2 + 3])
def test_factor_without_real_zero_is_no_drop(factor):
    s = _sys([0, 0], [[1, 0], [0, factor]], (x1, x2), (u1, u2))
    r = accessibility(s, 1)
    # det(g1, g2) = factor, and factor < 0 or > 0 everywhere by hand
    assert sp.simplify(sp.Matrix.hstack(*s.fields).det() - factor) == 0
    assert r.rank == 2 and r.rank_drop == []


def test_real_zero_decisions():
    assert real_zero(x1 ** 2 - 2, [x1]) is True          # x1 = sqrt(2)
    assert real_zero(sp.sin(x1) + 2, [x1]) is False      # |sin| <= 1
    assert real_zero(sp.cos(x1) + 1, [x1]) is True       # x1 = pi
    assert real_zero(sp.cos(x1) + 1 + x2 ** 2, [x1, x2]) is True
    assert real_zero(sp.exp(x1) - x1 ** 2 - 2, [x1]) is True   # e^0 - 2 < 0 < e^3 - 11
    # (x1 - 1/2)^2 + x2^2 + 3/4 > 0, but not in the even-monomial form: undecided, never "no zero"
    assert real_zero(x1 ** 2 - x1 + 1 + x2 ** 2, [x1, x2]) in (False, None)


def test_undecided_factor_is_reported_as_possible():
    s = _sys([0, 0], [[1, 0], [0, x1 ** 2 - x1 + 1 + x2 ** 2]], (x1, x2), (u1, u2))
    r = accessibility(s, 1)
    assert all(c.possible for c in r.rank_drop)


# -- 3. accessibility is not strong accessibility ---------------------------------------------

def test_drift_counts_for_accessibility():
    """x1' = 1, x2' = u: F = e1 and g = e2 span R^2 (accessible); [F, g] = 0 (not strongly)."""
    F, g = sp.Matrix([1, 0]), sp.Matrix([0, 1])
    assert _hand_bracket(F, g, (x1, x2)) == sp.zeros(2, 1)
    r = accessibility(_sys(F, [g], (x1, x2), (u1,)), 3)
    assert r.accessible and r.full.rank == 2
    assert not r.strongly_accessible and r.strong.rank == 1 and r.strong.complete


# -- 4. spow at zero, Brockett on power-law drag ------------------------------------------------

def test_spow_at_zero_with_symbolic_exponent():
    p, q = sp.Symbol("p", positive=True), sp.Symbol("q")
    assert spow(0, p) == 0 and spow(x1, p).subs(x1, 0) == 0
    assert spow(0, q) != 0       # p <= 0 is not 0 at 0: left unevaluated


@pytest.fixture(scope="module")
def usv_model_toml(tmp_path_factory):
    text = (project.current().models / "usv.toml").read_text()
    text = text.replace('system = "pfl"', 'system = "model"')
    text = text.replace("equilibrium = { z1 = 0, z2 = 0, z3 = 0, z4 = 0, z5 = 0, z6 = 0, u1 = 0, u2 = 0 }",
                        "equilibrium = { x = 0, y = 0, psi = 0, vx = 0, vy = 0, omega = 0, f = 0, T = 0 }")
    p = tmp_path_factory.mktemp("usv") / "usv_model.toml"
    p.write_text(text)
    return p


def test_brockett_fails_on_the_usv_physical_equations(usv_model_toml):
    """(3.1)-(3.8), power drag: eps in the sway rate needs vx = vy = omega = 0 near psi = 0, then vy' = 0."""
    rec = check_model(usv_model_toml)
    assert rec["brockett_necessary_condition"] is False and rec["brockett_method"] == "groebner"
    assert rec["ok"] and rec["variant"] == "power"
    assert rec["accessible"] and rec["strongly_accessible"]


# -- 5. a rank-deficient table does not claim "nowhere" ----------------------------------------

def test_rank_deficient_table_says_so(tmp_path, capsys):
    p = tmp_path / "invol.toml"
    p.write_text(_INVOLUTIVE.format(extra="expect_rank = 2"))
    assert main(["check", str(p)]) == 0
    out = capsys.readouterr().out
    assert "rank drops where      - (rank 2 < 3 everywhere)" in out
    assert "nowhere" not in out


_INVOLUTIVE = """
[model]
name = "involutive"
[states]
a = {{}}
b = {{}}
c = {{}}
[inputs]
u = {{}}
v = {{}}
[equations]
a = "u"
b = "v"
c = "0"
[checks]
bracket_depth = 4
{extra}
"""


# -- 6. a system that is not accessible can be declared ------------------------------------------

@pytest.mark.parametrize("extra, code", [
    ("expect_rank = 2", 0),
    ("expect_accessible = false\nexpect_strongly_accessible = false\nexpect_growth = [2]", 0),
    ("expect_accessible = true", 1),
    ("", 1),                                  # undeclared: accessibility is expected
])
def test_not_accessible_can_be_declared(tmp_path, capsys, extra, code):
    p = tmp_path / "invol.toml"
    p.write_text(_INVOLUTIVE.format(extra=extra))
    assert main(["check", str(p), "--json"]) == code
    rec = json.loads(capsys.readouterr().out)
    assert rec["accessibility_rank"] == 2 and rec["accessible"] is False and rec["growth"] == [2]


# -- 7. drift-free with m < n fails Brockett ---------------------------------------------------

def test_drift_free_with_fewer_inputs_fails_brockett():
    s = _sys([0, 0, 0], [[1, 0, 0], [0, sp.exp(x1), x2]], (x1, x2, x3), (u1, u2))
    br = brockett(s, {"x1": 0, "x2": 0, "x3": 0, "u1": 0, "u2": 0})
    assert br.holds is False and br.method == "drift-free"
    w = sp.Matrix(br.direction)            # transverse to g1(0) = e1 and g2(0) = e2
    assert w.dot(sp.Matrix([1, 0, 0])) == 0 and w.dot(sp.Matrix([0, 1, 0])) == 0 and w != sp.zeros(3, 1)


def test_brockett_needs_independent_fields_for_the_drift_free_rule():
    # g = (x1, x2): the lines through (x1, x2) cover the plane; no drift-free verdict
    s = _sys([0, 0], [[x1, x2]], (x1, x2), (u1,))
    br = brockett(s, {"x1": 0, "x2": 0, "u1": 0})
    assert br.method != "drift-free"


# -- growth vector, rank at a point, declared drop sets ---------------------------------------

def test_growth_vectors_of_the_shipped_models():
    """Kinematic car: g1, g2; + [g2,g1]; + [g1,[g2,g1]] (Murray, Li & Sastry (1994), Sec. 8.2): 2, 3, 4."""
    th, ph, L = sp.symbols("theta phi wheelbase", real=True)
    X = (x1, x2, th, ph)
    g1 = sp.Matrix([sp.cos(th), sp.sin(th), sp.tan(ph) / L, 0])
    g2 = sp.Matrix([0, 0, 0, 1])
    b = _hand_bracket(g2, g1, X)
    c = _hand_bracket(g1, b, X)
    pt = {x1: 0.1, x2: 0.2, th: 0.3, ph: 0.2, L: 0.25}
    hand = [_numeric_rank(cols, X, pt) for cols in ([g1, g2], [g1, g2, b], [g1, g2, b, c])]
    assert hand == [2, 3, 4]
    rec = check_model("kinematic_car")
    assert rec["growth"] == hand and rec["degree_of_nonholonomy"] == 3
    assert check_model("diffdrive")["growth"] == [2, 3]


def test_rank_at_a_point():
    # g2 = (0, x1): full rank away from x1 = 0, rank 1 at the point x1 = 0
    s = _sys([0, 0], [[1, 0], [0, x1]], (x1, x2), (u1, u2))
    r = accessibility(s, 1, point={"x1": 0, "x2": 0})
    assert r.strong.point_rank == 1 and r.rank == 2


def test_declared_rank_drop_compared_as_sets(tmp_path):
    text = (project.current().models / "usv.toml").read_text().replace("bracket_depth = 4", "bracket_depth = 3")
    text = text.replace("expect_rank_drop = []", 'expect_rank_drop = ["z6 = 0 and -z5 = 0"]')
    p = tmp_path / "usv3.toml"
    p.write_text(text)
    rec = check_model(p)
    assert rec["expectations"]["expect_rank_drop"]["holds"] and rec["ok"]
