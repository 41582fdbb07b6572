"""``nhgen check``: bounded resources and bad input (issue 18: defects 3, 4, 5, 9, 19, 20, 29, 30).

Every bad input ends in one line and exit code 2; every check that found a
problem says so and exits 1; nothing runs unbounded.
"""
from __future__ import annotations

import json
import time

import pytest
import sympy as sp

from nhgen import project
from nhgen.analysis import check_model
from nhgen.cli import main
from nhgen.errors import ArgumentError, ModelError
from nhgen.symbolic.dynamics import BudgetExceeded, ControlAffineSystem, bounded_simplify, step, time_budget
from nhgen.symbolic.lie import MAX_DEPTH, MAX_GROEBNER_VARS, brockett


def _model(name):
    return (project.current().models / f"{name}.toml").read_text()


def _write(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nhgen: error:"), err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


# -- defect 3: bracket depth bounded, early stop, progress ------------------------------------

def test_large_depth_stops_early_at_full_rank():
    msgs = []
    t0 = time.monotonic()
    rec = check_model("diffdrive", depth=MAX_DEPTH, progress=msgs.append)
    assert time.monotonic() - t0 < 20
    assert rec["depth_reached"] == 2 and rec["bracket_depth"] == MAX_DEPTH
    assert "full rank everywhere" in rec["strong_accessibility_stop"]
    assert any("depth 1" in m for m in msgs) and any("depth 2" in m for m in msgs)


@pytest.mark.parametrize("arg, needle", [("0", "positive integer"), ("-3", "positive integer"),
                                         ("abc", "positive integer"), (str(MAX_DEPTH + 1), f"at most {MAX_DEPTH}")])
def test_depth_argument_is_checked(capsys, arg, needle):
    assert main(["check", "diffdrive", "--depth", arg]) == 2
    _one_line_error(capsys, "--depth", needle)


def test_depth_in_the_model_is_bounded(tmp_path, capsys):
    p = _write(tmp_path, _model("diffdrive").replace("bracket_depth = 2", "bracket_depth = 100"))
    assert main(["check", str(p)]) == 2
    _one_line_error(capsys, "checks.bracket_depth", f"at most {MAX_DEPTH}")


# -- defect 4: Groebner bounded by the number of variables and by time --------------------------

def test_groebner_variable_limit_gives_a_reasoned_no_verdict():
    n = MAX_GROEBNER_VARS + 2
    xs = sp.symbols(f"q0:{n}", real=True)
    u = sp.Symbol("u", real=True)
    # a chain q_i' = q_{i+1}^2 (rank-deficient Jacobian at 0), the last driven by u
    drift = sp.Matrix([xs[i + 1] ** 2 for i in range(n - 1)] + [0])
    g = sp.Matrix([0] * (n - 1) + [1])
    s = ControlAffineSystem("chain", xs, (u,), drift, (g,))
    t0 = time.monotonic()
    br = brockett(s, {**{str(q): 0 for q in xs}, "u": 0})
    assert time.monotonic() - t0 < 10
    assert br.holds is None and br.status == "inconclusive" and f"limit of {MAX_GROEBNER_VARS}" in br.reason


def test_timeout_stops_with_the_step_named(capsys):
    assert main(["check", "usv", "--timeout", "0.3"]) == 2
    _one_line_error(capsys, "check usv: timed out after 0.3 s in step")


@pytest.mark.parametrize("arg", ["0", "-1", "nan", "inf", "soon"])
def test_timeout_argument_is_checked(capsys, arg):
    assert main(["check", "diffdrive", f"--timeout={arg}"]) == 2
    _one_line_error(capsys, "--timeout")


# -- defect 5: simplification hangs are bounded ------------------------------------------------

def test_simplify_of_nested_sin_is_bounded():
    x = sp.Symbol("x", real=True)
    e = x
    for _ in range(60):
        e = sp.sin(e)
    t0 = time.monotonic()
    assert bounded_simplify(e, 0.5) == e
    assert time.monotonic() - t0 < 5


def test_hard_budget_names_the_running_step():
    x, y = sp.symbols("x y")
    t0 = time.monotonic()
    with pytest.raises(BudgetExceeded, match="in step 'expanding'"):
        with time_budget(0.5, "demo"):
            step("expanding")
            sp.simplify(sp.expand((x + y + 1) ** 400))
    assert time.monotonic() - t0 < 5


# -- defect 9: a singular actuator map fails the check ---------------------------------------

def test_singular_actuator_map_fails_the_check(tmp_path, capsys):
    text = _model("usv").replace('T = "B*(f2 - f1)/2"', 'T = "B*(f2 + f1)/2"')
    p = _write(tmp_path, text)
    assert main(["check", str(p), "--json"]) == 1
    rec = json.loads(capsys.readouterr().out)
    assert rec["actuator_map"]["singular"] and not rec["ok"]
    assert any("actuator map is singular" in f for f in rec["failures"])


# -- defect 19: no Brockett verdict where the fields are undefined -----------------------------

def test_equilibrium_outside_a_range_is_refused(tmp_path, capsys):
    text = _model("kinematic_car").replace("phi = 0, v = 0", "phi = 1.5707963267948966, v = 0")
    p = _write(tmp_path, text)
    assert main(["check", str(p)]) == 2
    _one_line_error(capsys, "checks.equilibrium.phi", "outside the declared range")


def test_no_verdict_where_the_fields_are_undefined(tmp_path, capsys):
    text = _model("kinematic_car").replace("range = [-0.6, 0.6]", "range = [-2.0, 2.0]")
    text = text.replace("phi = 0, v = 0", "phi = 1.5707963267948966, v = 0")
    p = _write(tmp_path, text)
    assert main(["check", str(p)]) == 2
    _one_line_error(capsys, "checks.equilibrium", "undefined at the point", "cos(phi) = 0")
    # through --point the rank report goes on, without a verdict
    rec = check_model(p, point={"x": 0, "y": 0, "theta": 0, "phi": 1.5707963267948966})
    assert rec["brockett_necessary_condition"] is None and rec["brockett_status"] == "undefined"
    assert not rec["ok"]


def test_point_argument_gives_rank_and_no_verdict_off_equilibrium(capsys):
    assert main(["check", "usv", "--json", "--point", "z1=0,z2=0,z3=0,z4=0,z5=1,z6=0"]) == 1
    rec = json.loads(capsys.readouterr().out)
    assert rec["brockett_necessary_condition"] is None and rec["brockett_status"] == "not_equilibrium"
    assert rec["point_strong_accessibility_rank"] == 6
    assert any("Brockett" in f for f in rec["failures"])


@pytest.mark.parametrize("arg, needle", [("x=0,y=0", "theta"), ("x=0,y=0,theta=0,q=1", "unknown name"),
                                         ("x=9,y=0,theta=0", "outside its range"), ("x=a", "not a number"),
                                         ("x", "NAME=VALUE")])
def test_point_argument_is_checked(capsys, arg, needle):
    assert main(["check", "diffdrive", "--point", arg]) == 2
    _one_line_error(capsys, "--point", needle)


def test_declared_point_that_is_no_equilibrium_is_refused(tmp_path, capsys):
    text = _model("usv").replace("z4 = 0, z5 = 0, z6 = 0, u1", "z4 = 0, z5 = 1, z6 = 0, u1")
    p = _write(tmp_path, text)
    assert main(["check", str(p)]) == 2
    _one_line_error(capsys, "checks.equilibrium", "not an equilibrium")


# -- defect 20: a zero nominal value in a denominator ---------------------------------------------

def test_zero_nominal_denominator_fails_the_check(tmp_path, capsys):
    text = _model("diffdrive").replace('l = { value = 0.12,  uncertainty = 0.002,', 'l = { value = 0.0,')
    text = text.replace('source = "NXT chassis track", positive = true,', 'source = "NXT chassis track",')
    p = _write(tmp_path, text)
    assert main(["check", str(p), "--json"]) == 1
    rec = json.loads(capsys.readouterr().out)
    assert not rec["ok"] and any("l = 0" in f and "undefined at the nominal parameters" in f for f in rec["failures"])


def test_zero_nominal_factor_that_kills_the_rank(tmp_path, capsys):
    text = _model("diffdrive").replace('r = { value = 0.028, uncertainty = 0.0005,', 'r = { value = 0.0,')
    text = text.replace('source = "NXT 56 mm wheel", positive = true,', 'source = "NXT 56 mm wheel",')
    p = _write(tmp_path, text)
    assert main(["check", str(p), "--json"]) == 1
    rec = json.loads(capsys.readouterr().out)
    assert rec["nominal_strong_accessibility_rank"] == 0 and not rec["ok"]


# -- defect 29: the non-affine error names the file and the key --------------------------------

def test_non_affine_error_names_file_and_key(tmp_path, capsys):
    text = _model("diffdrive").replace('theta = "omega"              # (2.2)', 'theta = "omega*wR"')
    p = _write(tmp_path, text)
    assert main(["check", str(p)]) == 2
    _one_line_error(capsys, str(p), "equations.theta", "not affine in the input")


# -- defect 30: every model is reported ---------------------------------------------------------

def test_all_reports_every_model(tmp_path, capsys, monkeypatch):
    bad = _write(tmp_path, _model("diffdrive").replace('x     = "v*cos(theta)"', 'x     = "v*cos(q)"'), "bad.toml")
    import nhgen.analysis_cli as cli
    monkeypatch.setattr(cli, "available_models", lambda: ["diffdrive", str(bad), "kinematic_car"])
    assert main(["check", "--all", "--json"]) == 2
    out = capsys.readouterr()
    recs = [json.loads(line) for line in out.out.splitlines()]
    assert [r["model"] for r in recs] == ["diffdrive", str(bad), "kinematic_car"]
    assert recs[0]["ok"] and recs[2]["ok"] and "error" in recs[1]
    assert out.err.count("nhgen: error:") == 1 and "undefined symbol 'q'" in out.err


def test_a_failed_check_among_many_exits_1(tmp_path, capsys):
    shallow = _write(tmp_path, _model("diffdrive").replace("bracket_depth = 2", "bracket_depth = 1"))
    assert main(["check", "kinematic_car", str(shallow)]) == 1
    assert "result                ok" in capsys.readouterr().out


# -- wording ----------------------------------------------------------------------------------

def test_declared_failure_reads_as_declared(capsys):
    assert main(["check", "diffdrive"]) == 0
    out = capsys.readouterr().out
    assert "fails (as declared)" in out and "FAILS" not in out


@pytest.mark.parametrize("key, value, needle", [
    ("expect_rank_drop", '["x = "]', "expect_rank_drop"),
    ("expect_rank_drop", '["q = 0"]', "undefined symbol 'q'"),
    ("expect_rank_drop", '["r = 0"]', "does not involve a state"),
    ("expect_rank_drop", '"x = 0"', "expected a list of equations"),
    ("expect_growth", "[3, 2]", "increases strictly"),
    ("expect_growth", '["2"]', "positive integers"),
    ("expect_accessible", '"yes"', "true or false"),
])
def test_bad_expectations_are_one_line_errors(tmp_path, capsys, key, value, needle):
    import re
    text = re.sub(rf"(?m)^{key} = .*$", "", _model("diffdrive"))
    text = text.replace("[checks]\n", f"[checks]\n{key} = {value}\n", 1)
    p = _write(tmp_path, text)
    assert main(["check", str(p)]) == 2
    _one_line_error(capsys, needle)


def test_errors_are_nhgen_errors():
    with pytest.raises(ArgumentError):
        check_model("diffdrive", point={"nope": 1})
    with pytest.raises(ModelError):
        from nhgen.analysis import parse_rank_drop
        from nhgen.analysis import analysed_system
        from nhgen.model import load_model
        m = load_model("diffdrive")
        parse_rank_drop(["theta == 0"], analysed_system(m), {}, m.path)


# -- hostile [checks] values: 0, 1 or 2, never a traceback ------------------------------------

def test_random_checks_values_end_in_an_exit_code(tmp_path_factory):
    import re

    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    keys = ["bracket_depth", "expect_rank", "expect_growth", "expect_rank_drop", "expect_accessible",
            "expect_brockett", "equilibrium", "system"]
    scalar = st.one_of(st.integers(-5, 40), st.floats(allow_nan=False, allow_infinity=False, width=32),
                       st.booleans(), st.text(alphabet="xyzthea =0123+-*()", max_size=12))
    value = st.one_of(scalar, st.lists(scalar, max_size=3),
                      st.dictionaries(st.sampled_from(["x", "y", "theta", "wR", "q"]), st.integers(-3, 3), max_size=3))

    def toml(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(toml(a) for a in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {toml(a)}" for k, a in v.items()) + " }"
        return repr(v)

    base = _model("diffdrive")
    folder = tmp_path_factory.mktemp("hostile_checks")

    @settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.sampled_from(keys), value)
    def run(key, v):
        text = re.sub(rf"(?m)^{key} = .*$", "", base).replace("[checks]\n", f"[checks]\n{key} = {toml(v)}\n", 1)
        p = folder / "h.toml"
        p.write_text(text)
        assert main(["check", str(p), "--json", "--timeout", "30"]) in (0, 1, 2)

    run()
