"""Malformed model files: one-line error naming file and key, exit code 2, no traceback."""
from __future__ import annotations

import subprocess
import sys

import pytest

from nhgen import project

MODELS_DIR = project.current().models
from nhgen.cli import main

USV = (MODELS_DIR / "usv.toml").read_text()
DIFF = (MODELS_DIR / "diffdrive.toml").read_text()


def _replace(text, old, new):
    assert old in text, f"fixture drift: {old!r} not in model"
    return text.replace(old, new, 1)


# (case id, model text, expected key in message, expected words)
CASES = [
    ("toml-syntax", USV.replace("[states]", "[states", 1), None, "TOML syntax error"),
    ("empty-file", "", None, "empty model file"),
    ("unknown-top-key", USV + "\n[bogus]\na = 1\n", "bogus", "unknown key"),
    ("unknown-state-key", _replace(USV, 'x     = { unit = "m",', 'x     = { colour = "red", unit = "m",'),
     "states.x.colour", "unknown key"),
    ("unknown-section", _replace(DIFF, "[states]", "[nostates]"), "nostates", "unknown key"),
    ("missing-states", "\n".join(l for l in DIFF.splitlines()
                                  if not l.startswith(("[states]", "x     =", "y     =", "theta ="))),
     "states", "missing section"),
    ("missing-model-name-key", _replace(DIFF, 'name = "diffdrive"\n', ''), "model.name", "missing"),
    ("division-by-zero", _replace(DIFF, 'theta = "omega"', 'theta = "omega/0"'), "equations.theta", "not finite"),
    ("runaway-power", _replace(DIFF, 'theta = "omega"', 'theta = "omega*9**9**9**9"'),
     "equations.theta", "too large"),
    ("overlong-expression", _replace(DIFF, 'theta = "omega"', 'theta = "' + "+".join(["omega"] * 2500) + '"'),
     "equations.theta", "longer than"),
    ("missing-equation", _replace(DIFF, 'theta = "omega"              # (2.2)', ''), "equations.theta", "missing"),
    ("equation-unknown-state", _replace(DIFF, 'theta = "omega"', 'theta = "omega"\nphi = "0"'),
     "equations.phi", "not a declared state"),
    ("undefined-symbol", _replace(DIFF, 'theta = "omega"', 'theta = "omega + q"'),
     "equations.theta", "undefined symbol 'q'"),
    ("does-not-parse", _replace(DIFF, 'theta = "omega"', 'theta = "omega +* 2"'),
     "equations.theta", "does not parse"),
    ("caret-power", _replace(DIFF, 'theta = "omega"', 'theta = "omega^2"'), "equations.theta", "'**'"),
    ("code-injection", _replace(DIFF, 'theta = "omega"', 'theta = "__import__(\'os\').system(\'true\')"'),
     "equations.theta", "unknown function"),
    ("attribute-access", _replace(DIFF, 'theta = "omega"', 'theta = "omega.real"'),
     "equations.theta", "unsupported syntax"),
    ("unknown-function", _replace(DIFF, 'theta = "omega"', 'theta = "erf(omega)"'),
     "equations.theta", "unknown function 'erf'"),
    ("wrong-typed-parameter", _replace(USV, "m11 = { value = 1.96,", 'm11 = { value = "heavy",'),
     "parameters.m11.value", "expected a number"),
    ("negative-mass", _replace(USV, "m11 = { value = 1.96,", "m11 = { value = -1.96,"),
     "parameters.m11.value", "must be positive"),
    ("uncertainty-above-nominal", _replace(USV, "uncertainty = 0.019,", "uncertainty = 2.5,"),
     "parameters.m11.uncertainty", "larger than the nominal"),
    ("negative-uncertainty", _replace(USV, "uncertainty = 0.019,", "uncertainty = -0.1,"),
     "parameters.m11.uncertainty", "must be >= 0"),
    ("missing-parameter-value", _replace(USV, "m11 = { value = 1.96, ", "m11 = { "),
     "parameters.m11.value", "missing nominal value"),
    ("duplicate-name", _replace(DIFF, 'l = { value = 0.12', 'x = { value = 0.12'), "parameters.x", "duplicate name"),
    ("reserved-name", _replace(DIFF, 'l = { value = 0.12', 'sin = { value = 0.12'), "parameters.sin", "reserved"),
    ("bad-range", _replace(DIFF, 'range = [-2.0, 2.0] }', 'range = [2.0, -2.0] }'), "states.x.range", "empty range"),
    ("range-not-pair", _replace(DIFF, 'range = [-2.0, 2.0] }', 'range = [1.0] }'), "states.x.range", "[low, high]"),
    ("unit-not-string", _replace(DIFF, '{ unit = "m",   description = "position", range = [-2.0, 2.0] }',
                                 '{ unit = 3, range = [-2.0, 2.0] }'), "states.x.unit", "expected a string"),
    ("equation-not-string", _replace(DIFF, 'theta = "omega"', 'theta = ["omega"]'),
     "equations.theta", "expected an expression string"),
    ("renamed-model-name", _replace(DIFF, 'name = "diffdrive"', 'label = "diffdrive"'), "model.label", "unknown key"),
    ("pfl-not-square", _replace(USV, 'new_inputs = { u1 = "omega", u2 = "vx" }', 'new_inputs = { u1 = "omega" }'),
     "transforms.pfl.new_inputs", "not square"),
    ("pfl-coordinates-not-square", _replace(USV, 'coordinates.z6 = "vx"', ''),
     "transforms.pfl.coordinates", "not square"),
    ("pfl-wrong-inverse", _replace(USV, 'inverse.psi = "z1 + psis"', 'inverse.psi = "z1 - psis"'),
     "transforms.pfl.inverse", "not the inverse"),
    ("unknown-variant", _replace(USV, 'default_variant = "power"', 'default_variant = "quadratic"'),
     "model.default_variant", "unknown variant"),
    ("variant-overrides-undeclared", _replace(USV, 'definitions = { gx = "d1*vx",', 'definitions = { gq = "d1*vx", gx = "d1*vx",'),
     "variants.linear.definitions.gq", "not declared"),
    ("bad-bracket-depth", _replace(DIFF, "bracket_depth = 2", "bracket_depth = 0"),
     "checks.bracket_depth", "positive integer"),
    ("unknown-check-system", _replace(DIFF, 'system = "model"', 'system = "flat"'), "checks.system", "unknown system"),
    ("actuators-not-square", _replace(USV, 'inputs = ["f1", "f2"]', 'inputs = ["f1", "f2", "f3"]'),
     "actuators.map", "not square"),
    ("nonfinite-parameter", _replace(DIFF, "l = { value = 0.12,", "l = { value = inf,"),
     "parameters.l.value", "must be finite"),
]


@pytest.mark.parametrize("case,text,key,words", CASES, ids=[c[0] for c in CASES])
def test_malformed_model(tmp_path, capsys, case, text, key, words):
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = main(["check", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("nhgen: error: ")
    assert str(path) in line
    if key is not None:
        assert f": {key}:" in line, line
    assert words in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_at_least_twenty_cases():
    assert len(CASES) >= 20


@pytest.mark.parametrize("arg,words", [("no_such_model", "unknown model 'no_such_model'"),
                                       ("missing/dir/model.toml", "no such model file")])
def test_missing_model(capsys, arg, words):
    rc = main(["check", arg])
    err = capsys.readouterr().err
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1


def test_bad_depth_argument(capsys):
    assert main(["check", "diffdrive", "--depth", "0"]) == 2
    assert "--depth" in capsys.readouterr().err


def test_no_traceback_from_the_console_script(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(_replace(DIFF, 'theta = "omega"', 'theta = "omega + q"'))
    proc = subprocess.run([sys.executable, "-m", "nhgen.cli", "check", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert f"{bad}: equations.theta: undefined symbol 'q'" in proc.stderr
