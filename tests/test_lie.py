"""Lie brackets, accessibility rank and Brockett's condition."""
from __future__ import annotations

import json

import sympy as sp

from nhgen.analysis import check_model
from nhgen.cli import main
from nhgen.symbolic.dynamics import ControlAffineSystem, control_affine
from nhgen.symbolic.lie import accessibility, brockett, lie_bracket, lie_derivative

x, y, th = sp.symbols("x y theta", real=True)
v, w = sp.symbols("v w", real=True)


def unicycle():
    return control_affine("unicycle", sp.Matrix([v * sp.cos(th), v * sp.sin(th), w]), (x, y, th), (v, w))


def test_bracket_convention_on_the_unicycle():
    """Murray, Li & Sastry (1994), Ch. 7: [g1, g2] = (sin th, -cos th, 0) with [f,g] = (dg/dx) f - (df/dx) g."""
    s = unicycle()
    g1, g2 = s.fields
    assert lie_bracket(g1, g2, s.states) == sp.Matrix([sp.sin(th), -sp.cos(th), 0])
    # antisymmetry and Jacobi identity (analytic properties of any bracket)
    assert lie_bracket(g2, g1, s.states) == -lie_bracket(g1, g2, s.states)
    X = (g1, g2, sp.Matrix([x * y, sp.sin(x), th ** 2]))
    b = lambda a, c: lie_bracket(a, c, s.states)  # noqa: E731
    jac = b(X[0], b(X[1], X[2])) + b(X[1], b(X[2], X[0])) + b(X[2], b(X[0], X[1]))
    assert jac.applyfunc(sp.simplify) == sp.zeros(3, 1)


def test_lie_derivative_of_the_nonholonomic_constraint():
    """(2.1): the constraint ydot cos th - xdot sin th = 0 holds along g1; its 'velocity' along [g1,g2] is not zero."""
    s = unicycle()
    lam = sp.Matrix([[-sp.sin(th), sp.cos(th), 0]])
    assert sp.simplify((lam * s.fields[0])[0]) == 0
    assert sp.simplify((lam * lie_bracket(*s.fields, s.states))[0]) == -1
    assert lie_derivative(th, s.fields[1], s.states) == 1


def test_unicycle_rank_and_brockett():
    r = accessibility(unicycle(), 2)
    assert r.rank == 3 and r.accessible
    assert len(r.basis) == 3 and sum(b.depth == 2 for b in r.basis) == 1
    assert sp.simplify(r.determinant**2) == 1
    br = brockett(unicycle(), {"x": 0, "y": 0, "theta": 0, "v": 0, "w": 0})
    assert br.holds is False and br.direction == (0, 1, 0)


def test_rank_deficient_system_is_reported():
    # two integrators driven by one input: not accessible
    a, b2, u = sp.symbols("a b u", real=True)
    s = control_affine("parallel", sp.Matrix([u, u]), (a, b2), (u,))
    r = accessibility(s, 4)
    assert r.rank == 1 and not r.accessible and r.determinant is None


def test_linear_controllable_system_satisfies_brockett():
    # double integrator: the Jacobian test proves Brockett's condition holds
    q, p, u = sp.symbols("q p u", real=True)
    s = control_affine("double_integrator", sp.Matrix([p, u]), (q, p), (u,))
    assert brockett(s, {"q": 0, "p": 0, "u": 0}).holds is True
    assert accessibility(s, 2).rank == 2


def test_rank_drop_set_is_found():
    # xdot = g1 u1 + g2 u2 with g2 = (0, x): the rank drops on x = 0
    a, b2, u1, u2 = sp.symbols("a b u1 u2", real=True)
    s = ControlAffineSystem("drop", (a, b2), (u1, u2), sp.zeros(2, 1), (sp.Matrix([1, 0]), sp.Matrix([0, a])))
    r = accessibility(s, 1)
    assert r.rank == 2 and [c.text for c in r.rank_drop] == ["a = 0"]


def test_usv_pfl_rank_condition_matches_3_19():
    rec = check_model("usv")
    assert rec["accessibility_rank"] == 6 and rec["accessible"] and rec["state_dimension"] == 6
    assert rec["brackets"] == ["g1", "g2", "[F,g1]", "[F,g2]", "[g2,[F,g1]]", "[[F,g2],[F,g1]]"]
    mr = sp.Symbol("mr", positive=True)
    det = sp.sympify(rec["determinant"], locals={"mr": mr})
    assert sp.simplify(det - mr) == 0 or sp.simplify(det + mr) == 0
    assert rec["rank_drop_set"] == []
    assert rec["brockett_necessary_condition"] is False and rec["ok"]


def test_diffdrive_needs_one_bracket():
    rec = check_model("diffdrive")
    assert rec["accessibility_rank"] == 3
    assert [b for b in rec["brackets"] if b.startswith("[")] and len(rec["brackets"]) == 3
    assert sum(b.startswith("[") for b in rec["brackets"]) == 1
    assert rec["brockett_necessary_condition"] is False


def test_check_all_json(capsys):
    assert main(["check", "--all", "--json"]) == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    by = {r["model"]: r for r in recs}
    assert {"usv", "diffdrive", "kinematic_car"} <= set(by)
    for r in recs:
        for key in ("model", "state_dimension", "accessibility_rank", "bracket_depth", "accessible",
                    "brackets", "determinant", "brockett_necessary_condition"):
            assert key in r
    assert by["kinematic_car"]["accessibility_rank"] == 4


def test_check_fails_when_an_expectation_fails(tmp_path, capsys):
    from nhgen import project
    MODELS_DIR = project.current().models
    text = (MODELS_DIR / "diffdrive.toml").read_text().replace("bracket_depth = 2", "bracket_depth = 1")
    p = tmp_path / "shallow.toml"
    p.write_text(text)
    assert main(["check", str(p), "--json"]) == 1
    rec = json.loads(capsys.readouterr().out)
    assert rec["accessibility_rank"] == 2 and not rec["ok"]


def test_kinematic_car_fields_undefined_where_cos_phi_vanishes():
    rec = check_model("kinematic_car")
    assert rec["rank_drop_set"] == []
    assert rec["fields_undefined_where"] == ["cos(phi) = 0"]
