"""Malformed model files: one-line error naming file and key, exit code 2, no traceback."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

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
    # issue 18 -- (5) short expressions that hang in sp.simplify, refused before SymPy sees them
    ("simplify-60-nested-sin", _replace(DIFF, 'theta = "omega"', 'theta = "omega + ' + "sin(" * 60 + "x" + ")" * 60 + '"'),
     "equations.theta", "nested deeper than 32"),
    ("simplify-9-nested-calls", _replace(DIFF, 'theta = "omega"', 'theta = "omega + ' + "sin(" * 9 + "x" + ")" * 9 + '"'),
     "equations.theta", "function calls nested deeper than 8"),
    ("simplify-folded-power", _replace(DIFF, 'theta = "omega"', 'theta = "omega + ((theta + x + y + r)**64)**64"'),
     "equations.theta", "exponent 4096 is too large"),
    ("simplify-power-of-sum", _replace(DIFF, 'theta = "omega"', 'theta = "omega + (theta + x + y + r)**64"'),
     "equations.theta", "expand to more than 10000 terms"),
    ("definitions-doubling", _replace(DIFF, 'v     = "r*(wR + wL)/2"', 'v     = "r*(wR + wL)/2"\nd0 = "x + 1"\n'
                                      + "".join(f'd{i + 1} = "d{i}*(d{i} + 1)"\n' for i in range(40))),
     "definitions.d13", "more than 20000 nodes"),
    ("definitions-nested-sin", _replace(DIFF, 'v     = "r*(wR + wL)/2"', 'v     = "r*(wR + wL)/2"\ns0 = "x"\n'
                                        + "".join(f's{i + 1} = "sin(s{i})"\n' for i in range(60))),
     "definitions.s9", "function calls nested deeper than 8 once its definitions are substituted"),
    ("definitions-numeric-doubling", _replace(DIFF, 'v     = "r*(wR + wL)/2"', 'v     = "r*(wR + wL)/2"\nc0 = "sin(1)"\n'
                                              + "".join(f'c{i + 1} = "sin(c{i}) + cos(c{i})"\n' for i in range(30))),
     "definitions.c8", "function calls nested deeper than 8"),
    ("definitions-deep-fraction", _replace(DIFF, 'v     = "r*(wR + wL)/2"', 'v     = "r*(wR + wL)/2"\nh0 = "x"\n'
                                           + "".join(f'h{i + 1} = "1/(1 + h{i})"\n' for i in range(60))),
     "definitions.h32", "nested deeper than 64 levels"),
    # (6) a zero or complex abbreviation value
    ("abbreviation-division-by-zero", _replace(USV, 'abbreviations = { dr = "d2/m22", mr = "m11/m22" }',
                                               'abbreviations = { dr = "d2/(m22 - 2.4)", mr = "m11/m22" }'),
     "transforms.pfl.abbreviations.dr", "not finite at the nominal parameters"),
    ("abbreviation-zero-parameter", _replace(USV, 'm22 = { value = 2.40,   uncertainty = 0.12,    unit = "kg",     source = "Table 3.2", positive = true,',
                                             'm22 = { value = 0,   unit = "kg",     source = "Table 3.2",'),
     "transforms.pfl.abbreviations.dr", "(m22 = 0)"),
    ("abbreviation-complex", _replace(USV, 'abbreviations = { dr = "d2/m22", mr = "m11/m22" }',
                                      'abbreviations = { dr = "d2/m22", mr = "sqrt(m11 - m22)" }'),
     "transforms.pfl.abbreviations.mr", "not a finite real number"),
    # (7) deep expressions, within the length limit
    ("deep-5000-unary-minus", _replace(DIFF, 'theta = "omega"', 'theta = "' + "-" * 5000 + 'omega"'),
     "equations.theta", "more than 1000 tokens"),
    ("deep-3000-term-sum", _replace(DIFF, 'theta = "omega"', 'theta = "' + "+".join(["r"] * 3000) + '"'),
     "equations.theta", "more than 1000 tokens"),
    ("deep-180-nested-calls", _replace(DIFF, 'theta = "omega"', 'theta = "' + "sin(" * 180 + "omega" + ")" * 180 + '"'),
     "equations.theta", "nested deeper than 32"),
    ("deep-40-nested-unary", _replace(DIFF, 'theta = "omega"', 'theta = "' + "-(" * 40 + "omega" + ")" * 40 + '"'),
     "equations.theta", "nested deeper than 32"),
    # (8) big constants
    ("constant-folded-power", _replace(DIFF, 'theta = "omega"', 'theta = "omega*(10**64)**64"'),
     "equations.theta", "constant larger in magnitude than 1e+30"),
    ("constant-4000-digits", _replace(DIFF, 'theta = "omega"', 'theta = "omega*' + "7" * 4000 + '"'),
     "equations.theta", "numeric literal of 4000 characters"),
    ("constant-nested-exp", _replace(DIFF, 'theta = "omega"', 'theta = "omega*exp(exp(exp(100)))"'),
     "equations.theta", "constant larger in magnitude"),
    ("constant-big-float", _replace(DIFF, 'theta = "omega"', 'theta = "omega*1e300"'),
     "equations.theta", "larger in magnitude than 1e+30"),
    ("parameter-huge-integer", _replace(DIFF, "l = { value = 0.12,  uncertainty = 0.002,", "l = { value = 1" + "0" * 400 + ","),
     "parameters.l.value", "magnitude of about 1e400 is above the limit"),
    ("parameter-big-value", _replace(DIFF, "l = { value = 0.12,  uncertainty = 0.002,", "l = { value = 1e300,"),
     "parameters.l.value", "above the limit 1e+30"),
    # (21) complex constants
    ("complex-sqrt", _replace(DIFF, 'theta = "omega"', 'theta = "omega*sqrt(-1)"'), "equations.theta", "complex constant I"),
    ("complex-log", _replace(DIFF, 'theta = "omega"', 'theta = "omega + log(-2)"'), "equations.theta", "complex constant"),
    ("complex-acos", _replace(DIFF, 'omega = "r*(wR - wL)/l"', 'omega = "acos(3)*r*(wR - wL)/l"'),
     "definitions.omega", "complex constant"),
    # (22) an input in no equation
    ("unused-input", _replace(DIFF, 'wL = { unit = "rad/s",', 'wX = { unit = "rad/s" }\nwL = { unit = "rad/s",'),
     "inputs.wX", "appears in no equation"),
    # (23) checks.equilibrium names
    ("equilibrium-unknown-key", _replace(DIFF, "equilibrium = { x = 0,", "equilibrium = { q = 0, x = 0,"),
     "checks.equilibrium.q", "unknown name"),
    ("equilibrium-model-name-in-pfl", _replace(USV, "equilibrium = { z1 = 0,", "equilibrium = { psi = 0, z1 = 0,"),
     "checks.equilibrium.psi", "transform 'pfl'"),
    # (24) Python keywords
    ("keyword-parameter", _replace(DIFF, 'l = { value = 0.12', 'lambda = { value = 0.12'), "parameters.lambda", "Python keyword"),
    ("keyword-definition", _replace(DIFF, 'v     = "r*(wR + wL)/2"', 'v     = "r*(wR + wL)/2"\nif = "r"'),
     "definitions.if", "Python keyword"),
    ("keyword-model-name", _replace(DIFF, 'name = "diffdrive"', 'name = "class"'), "model.name", "Python keyword"),
    # (25) NFKC
    ("nfkc-name", _replace(DIFF, 'l = { value = 0.12', '"\ufb01" = { value = 0.12'), "parameters.\ufb01", "NFKC"),
    ("nfkc-expression", _replace(DIFF, 'theta = "omega"', 'theta = "omega*\ufb01"'), "equations.theta", "NFKC"),
    ("nfkc-superscript", _replace(DIFF, 'theta = "omega"', 'theta = "omega*r\u00b2"'), "equations.theta", "NFKC"),
    # state-count limit
    ("too-many-states", "[model]\nname = \"chain\"\n[states]\n" + "".join(f"x{i} = {{}}\n" for i in range(17))
     + "[inputs]\nu = {}\n[equations]\n" + "".join(f'x{i} = "x{i + 1}"\n' for i in range(16)) + 'x16 = "u"\n',
     "states", "17 entries, above the limit of 16"),
    ("toml-nested-too-deep", "a = " + "[" * 3000 + "]" * 3000 + "\n", None, "nested too deeply"),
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
    script = Path(sys.executable).with_name("nhgen")     # the installed console script
    proc = subprocess.run([str(script), "check", str(bad)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert f"{bad}: equations.theta: undefined symbol 'q'" in proc.stderr


# --------------------------------------------------------------------------- issue 18, defect 26
def _check_in_thread(path, unblock=None, seconds=20.0):
    """Run ``nhgen check PATH`` in a thread; a hang is a test failure, not a hung suite."""
    result = {}

    def run():
        result["rc"] = main(["check", str(path)])
    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        if unblock is not None:
            unblock()
        t.join(5)
        pytest.fail(f"nhgen check {path} hung for {seconds} s")
    return result["rc"]


def test_fifo_model_file_is_refused_without_waiting(tmp_path, capsys):
    fifo = tmp_path / "model.toml"
    os.mkfifo(fifo)

    def unblock():                       # a writer releases a reader blocked in open()
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
    t0 = time.monotonic()
    rc = _check_in_thread(fifo, unblock)
    err = capsys.readouterr().err
    assert rc == 2 and time.monotonic() - t0 < 10
    assert err.strip() == f"nhgen: error: {fifo}: is not a regular file (a FIFO, socket or device); only regular files are read"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.toml"]


def test_device_as_model_file_is_refused(capsys):
    rc = _check_in_thread("/dev/zero")
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("nhgen: error: /dev/zero: is not a regular file"), err


def test_oversized_model_file_is_refused(tmp_path, capsys):
    from nhgen.model.load import MAX_FILE_BYTES
    big = tmp_path / "big.toml"
    big.write_text(DIFF + "\n" + "#" * (MAX_FILE_BYTES + 1) + "\n")
    rc = main(["check", str(big)])
    err = capsys.readouterr().err
    assert rc == 2 and f"{big}: " in err and f"above the limit of {MAX_FILE_BYTES}" in err
    assert len(err.strip().splitlines()) == 1


def test_shipped_models_within_the_declared_limits():
    """The limits leave the shipped models far from them (each load is also a regression check)."""
    from nhgen.model import available_models, load_model
    from nhgen.model.load import MAX_STATES
    for name in available_models():
        m = load_model(name)
        assert 0 < len(m.states) <= MAX_STATES
