"""The simulator on the SymPy-free runtime: no SymPy loaded, start-up time, manifest-driven plants,
parameters and gains, closed-form target jets, the light settings loader, bounded runs, exit codes and
output-path checks."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from nhgen import project
from nhgen.cli import main
from nhgen.errors import ArgumentError, ModelError

ROOT = project.current().root
_MAIN = "import sys; from nhgen.cli import main; sys.exit(main())"


def _run(*argv, cwd=ROOT, timeout=120):
    return subprocess.run([sys.executable, "-c", _MAIN, *argv], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd)


# ----------------------------------------------------------------------------- no SymPy, start-up
_PROBE = r"""
import importlib.util, json, sys
assert importlib.util.find_spec("sympy") is not None     # installed: its absence below means something
if BLOCK:
    sys.modules["sympy"] = None                           # any `import sympy` now raises ImportError
from nhgen.cli import main
code = main(ARGV)
print(json.dumps({"code": code, "sympy": [m for m, v in sys.modules.items()
                                          if v is not None and (m == "sympy" or m.startswith("sympy."))]}))
"""


@pytest.mark.parametrize("argv,block", [
    (["simulate", "usv-setpoint", "--case", "1", "--quiet"], False),
    (["simulate", "usv-setpoint", "--case", "1", "--quiet"], True),
    (["simulate", "usv-track", "--target", "circle", "--duration", "2", "--quiet"], False),
    (["simulate", "robot-avoid", "--duration", "2", "--quiet"], True),
])
def test_simulate_never_imports_sympy(argv, block, tmp_path):
    """During `nhgen simulate`, sympy is not in sys.modules; with `import sympy` made to fail, the run
    still completes (exit 0 converged, 1 not converged), so no code path needs it."""
    code = _PROBE.replace("BLOCK", repr(block)).replace("ARGV", repr(argv + ["--json", str(tmp_path / "r.json")]))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["sympy"] == []
    assert out["code"] in (0, 1)
    assert json.loads((tmp_path / "r.json").read_text())
    if argv[1] == "usv-setpoint":
        assert out["code"] == 0                              # case 1 converges


def test_startup_under_two_seconds():
    """Start-up of `usv-setpoint --case 1` (interpreter, imports, manifests, controller set-up and ten
    control samples) is under 2 s; the best of three runs, so that a load spike on the shared machine
    does not decide it (bench/bench_sim_startup.py measures medians)."""
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        r = _run("simulate", "usv-setpoint", "--case", "1", "--duration", "0.1", "--quiet")
        best = min(best, time.perf_counter() - t0)
        assert r.returncode == 1, r.stderr                   # 0.1 s: ran, not converged
    assert best < 2.0


# ----------------------------------------------------------------------------- plant and parameters
def _usv_toml():
    with open(ROOT / "models" / "usv.toml", "rb") as fh:
        return tomllib.load(fh)


def _rhs_3_1_to_3_8(x, u, p, linear):
    """(3.1)-(3.8) as printed in the thesis (power-law drag, or linear with a1 = a2 = a3 = 1)."""
    X, Y, psi, vx, vy, om = x
    f, T = u
    a1, a2, a3 = (1.0, 1.0, 1.0) if linear else (p["a1"], p["a2"], p["a3"])
    spow = lambda z, a: math.copysign(abs(z) ** a, z)       # noqa: E731
    gx, gy, gz = p["d1"] * spow(vx, a1), p["d2"] * spow(vy, a2), p["d3"] * spow(om, a3)
    md = p["m22"] - p["m11"]
    return [vx * math.cos(psi) - vy * math.sin(psi), vx * math.sin(psi) + vy * math.cos(psi), om,
            (f + p["m22"] * vy * om - gx) / p["m11"], (-p["m11"] * vx * om - gy) / p["m22"],
            (T - md * vx * vy - gz) / p["m33"]]


@pytest.mark.parametrize("drag", ["power", "linear"])
def test_usv_plant_is_3_1_to_3_8_with_the_model_file_values(drag):
    from nhgen.sim.plants.usv import UsvPlant
    P = {k: v["value"] for k, v in _usv_toml()["parameters"].items()}
    plant = UsvPlant(drag=drag)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform([-2, -2, -3, 0.0, -0.3, -1], [2, 2, 3, 0.5, 0.3, 1])
        u = rng.uniform([-1, -0.05], [1, 0.05])
        assert plant.rhs(0.0, x, u) == pytest.approx(_rhs_3_1_to_3_8(x, u, P, drag == "linear"), rel=1e-12,
                                                     abs=1e-15)


def test_mismatch_draws_within_table_3_2():
    """--mismatch: every plant parameter within nominal +- uncertainty of the model file (Table 3.2),
    and the draws use the whole box."""
    from nhgen.sim.plants.usv import PLANT_PARAMS, mismatched_parameters
    table = _usv_toml()["parameters"]
    worst = 0.0
    for seed in range(40):
        p = mismatched_parameters(seed)
        for k in PLANT_PARAMS:
            dev = abs(p[k] - table[k]["value"]) / table[k]["uncertainty"]
            assert dev <= 1.0
            worst = max(worst, dev)
    assert worst > 0.9
    assert mismatched_parameters(1) != mismatched_parameters(2)
    assert mismatched_parameters(5) == mismatched_parameters(5)


def test_plant_limits_and_workspace_from_the_manifest():
    from nhgen.sim.plants.usv import UsvPlant, max_surge_speed, max_yaw_rate, workspace
    m = _usv_toml()
    plant = UsvPlant(saturate=True)
    assert (plant.f_max, plant.T_max) == (m["limits"]["f_max"]["value"], m["limits"]["T_max"]["value"])
    assert workspace()["x"] == tuple(m["states"]["x"]["range"])
    P = {k: v["value"] for k, v in m["parameters"].items()}
    # steady states of (3.4), (3.6) with vy = omega = 0 (resp. vx vy = 0)
    assert P["d1"] * max_surge_speed() ** P["a1"] == pytest.approx(plant.f_max, rel=1e-12)
    assert P["d3"] * max_yaw_rate() ** P["a3"] == pytest.approx(plant.T_max, rel=1e-12)


# ----------------------------------------------------------------------------- gains
def test_gains_by_name_against_the_manifest():
    from nhgen.sim.controllers.gains import ControllerSettings
    from nhgen.sim.controllers.usv import setpoint_bundle
    b = setpoint_bundle()
    with pytest.raises(ArgumentError, match=r"unknown gain 'lamda'.*\(gains: T_lim, Ts, beta1, beta2, beta3, "
                                            r"beta_s2, eps_z5, f_lim, gamma1, gamma2, lam, z5_switch\)"):
        ControllerSettings(b, {"lamda": 1.0})
    with pytest.raises(ArgumentError, match=r"gamma2 = 1 is outside its admissible interval \(0, 1\)"):
        ControllerSettings(b, {"gamma2": 1.0})
    with pytest.raises(ArgumentError, match="beta1"):
        ControllerSettings(b, {"beta1": math.nan})
    c = ControllerSettings(b, {"lam": 0.7})
    pv = dict(zip(b.param_names, c.param_vector({"f_lim": 1.5})))
    assert pv["lam"] == 0.7 and pv["f_lim"] == 1.5
    assert pv["m11"] == _usv_toml()["parameters"]["m11"]["value"]      # model nominal untouched
    # the supervisor settings of [hybrid], including the saturated gains table
    with open(ROOT / "models" / "controllers" / "usv_setpoint.toml", "rb") as fh:
        hy = tomllib.load(fh)["hybrid"]
    assert c.hybrid["saturated_gains"] == hy["saturated_gains"] and c.hybrid["dwell"] == hy["dwell"]


# ----------------------------------------------------------------------------- target paths
@pytest.mark.parametrize("kind,speed,radius", [("line", 0.2, 0.5), ("circle", 0.2, 0.5), ("circle", 0.1, 0.3)])
def test_target_jet_derivatives_against_finite_differences(kind, speed, radius):
    """Each derivative of the closed-form jet against a central difference of the order below it."""
    from nhgen.sim.controllers.usv import target_path
    jet = target_path(kind, speed, radius)
    h = 1e-4
    for t in (0.0, 1.3, 7.9, 31.0):
        j0, jp, jm = (np.array(jet(t + d)) for d in (0.0, h, -h))
        for axis in (0, 4):
            for k in range(3):
                fd = (jp[axis + k] - jm[axis + k]) / (2 * h)
                assert fd == pytest.approx(j0[axis + k + 1], abs=1e-7)
        assert math.hypot(j0[1], j0[5]) == pytest.approx(speed, rel=1e-12)       # moves at the target speed
        if kind == "circle":
            assert math.hypot(j0[0] - 1.0, j0[4] - 1.0) == pytest.approx(radius, rel=1e-12)


# ----------------------------------------------------------------------------- settings loader
def test_light_loader_constants_match_sympy():
    """The one trajectory/Kanayama loader (nhgen.model.settings, no SymPy) evaluates every constant
    expression of the shipped files (30*pi/180 and the like) as SymPy's safe parser does."""
    import tomllib

    from nhgen.model import settings
    from nhgen.model.expr import parse_expr
    files = sorted((ROOT / "models" / "trajectories").glob("*.toml")) + [ROOT / "models/controllers/kanayama.toml"]
    assert len(files) >= 6
    seen = 0

    def walk(node, key, path):
        nonlocal seen
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{key}.{k}" if key else k, path)
        elif isinstance(node, list):
            for v in node:
                walk(v, key, path)
        elif isinstance(node, (int, float, str)) and not isinstance(node, bool) and not key.startswith(
                ("trajectory.", "controller.")) and not key.endswith((".unit", ".description", ".source")):
            want = float(parse_expr(node, {}, path, key))
            assert settings.constant(node, path, key) == pytest.approx(want, rel=1e-15, abs=0), (path.name, key)
            seen += 1

    for f in files:
        walk(tomllib.loads(f.read_text()), "", f)
        settings.load_kanayama(f) if f.name == "kanayama.toml" else settings.load_trajectory(f)
    assert seen > 50


@pytest.mark.parametrize("value,msg", [
    ('"__import__(\'os\')"', "not a constant expression"),
    ('"ellipse_a"', "unknown name"),
    ('"2^3"', "is not a power here"),
    ('"(((((((((((((((((((((((((((((((((((((((((((((((((((((1)))))))))))))))))))))))))))))))))))))))))))))))))))))"',
     None),
    ('"' + "-" * 60 + '1"', "nested deeper"),
    ('"10**400"', "exponent larger than 64"),
    ('"(10**60)**60"', "cannot evaluate|not a finite"),
    ('"sqrt(-1)"', "cannot evaluate"),
    ('"1/0"', "cannot evaluate"),
    ("nan", "finite"),
    ("true", "boolean"),
])
def test_light_loader_rejects_bad_constants(tmp_path, value, msg):
    src = (ROOT / "models" / "trajectories" / "coordination.toml").read_text()
    src = src.replace('phi = "30*pi/180"', f"phi = {value}")
    p = tmp_path / "c.toml"
    p.write_text(src)
    from nhgen.model.settings import load_trajectory
    if msg is None:                                 # deep but legal brackets: parsed, and exact
        assert load_trajectory(p)["ellipse.phi"] == 1.0
        return
    with pytest.raises(ModelError, match=msg) as exc:
        load_trajectory(p)
    assert str(p) in str(exc.value) and "ellipse.phi" in str(exc.value)


def test_light_loader_file_errors(tmp_path):
    from nhgen.model.settings import load_kanayama, load_trajectory
    with pytest.raises(ArgumentError, match="unknown trajectory 'nope' \\(known: avoidance"):
        load_trajectory("nope")
    bad = tmp_path / "t.toml"
    bad.write_text('[trajectory]\nname = "x"\nkind = "avoidance"\n[obstacles]\nradius = 1\n')
    with pytest.raises(ModelError, match="obstacles.radius.*unknown key"):
        load_trajectory(bad)
    bad.write_text("[gains\n")
    with pytest.raises(ModelError, match="TOML syntax error"):
        load_kanayama(bad)
    with pytest.raises(ModelError, match="not a regular file|is a directory"):
        load_kanayama(tmp_path)


# ----------------------------------------------------------------------------- CLI: bounds, exit codes, outputs
@pytest.mark.parametrize("argv,needle", [
    (["robot-track", "--duration", "1e7"], "control steps"),
    (["robot-coordinate", "--rate", "1e8"], "above the limit of 10000 Hz"),
    (["robot-coordinate", "--rate", "5000", "--duration", "1e3"], "control steps"),
    (["usv-setpoint", "--duration", "1e9"], "control steps; the limit is 500000 per run"),
    (["usv-track", "--rate", "2e6", "--duration", "0.5"], "above the limit of 10000 Hz"),
    (["usv-track", "--rate", "10000", "--duration", "100"], "control steps"),
])
def test_duration_times_rate_is_bounded(capsys, tmp_path, argv, needle):
    t0 = time.perf_counter()
    j = tmp_path / "r.json"
    try:
        code = main(["simulate", *argv, "--json", str(j), "--quiet"])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and needle in err and err.count("\n") == 1
    assert not j.exists()
    assert time.perf_counter() - t0 < 10.0                 # refused before running, not after


def test_exit_codes_and_not_reached(capsys, tmp_path):
    """0 converged, 1 ran but did not converge (a reach time that never came is "not reached" and null)."""
    j = tmp_path / "r.json"
    assert main(["simulate", "usv-setpoint", "--case", "1", "--duration", "1", "--quiet", "--json", str(j)]) == 1
    out = capsys.readouterr().out
    assert "tau1 = not reached" in out and "tau2 = not reached" in out and "nan" not in out
    rep = json.loads(j.read_text())
    assert rep["tau1"] is None and rep["tau2"] is None and rep["converged"] is False
    assert main(["simulate", "usv-setpoint", "--quiet", "--json", str(j)]) == 0      # --case 1 by default
    rep = json.loads(j.read_text())
    assert rep["scenario"] == "usv-setpoint case 1" and rep["converged"] and rep["tau2"] is not None


@pytest.mark.parametrize("extra,needle", [
    (["--plot="], "--plot: empty file name"),
    (["--json="], "--json: empty file name"),
    (["--json", "SAME.png", "--plot", "SAME.png"], "same file"),
    (["--plot", "x.gif"], "unsupported plot format"),
])
@pytest.mark.parametrize("scenario", ["usv-setpoint", "robot-avoid"])
def test_output_paths_checked_before_running(capsys, tmp_path, monkeypatch, extra, needle, scenario):
    monkeypatch.chdir(tmp_path)
    code = main(["simulate", scenario, "--duration", "1", "--quiet", *extra])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []                  # nothing written


def _copy_project(tmp_path):
    dst = tmp_path / "proj"
    dst.mkdir()
    shutil.copy(ROOT / "nhgen.toml", dst / "nhgen.toml")
    shutil.copytree(ROOT / "models", dst / "models")
    shutil.copytree(ROOT / "generated", dst / "generated", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def test_missing_or_truncated_generated_code_is_one_line(tmp_path):
    """No SymPy fallback: a missing generated module says to run `nhgen derive`; a truncated one is refused
    against its manifest.  Exit 2, one line, no traceback."""
    proj = _copy_project(tmp_path)
    mod = proj / "generated" / "usv" / "numpy" / "setpoint_smc.py"
    text = mod.read_text()
    mod.unlink()
    r = _run("--project", str(proj), "simulate", "usv-setpoint", "--quiet")
    assert r.returncode == 2 and "nhgen derive usv" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    mod.write_text(text[: len(text) // 2])
    r = _run("--project", str(proj), "simulate", "usv-setpoint", "--quiet")
    assert r.returncode == 2 and "does not match its manifest" in r.stderr and "Traceback" not in r.stderr
    (proj / "generated" / "diffdrive" / "numpy" / "kanayama.py").unlink()
    r = _run("--project", str(proj), "simulate", "robot-avoid", "--quiet")
    assert r.returncode == 2 and "nhgen derive diffdrive" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_earlier_import_paths_still_work():
    """nhgen.mpc and older callers import these names from the earlier module paths."""
    from nhgen.sim.common import VelocityEstimator, format_state, reach_time, rms, run_zoh, wrap_angle  # noqa: F401
    from nhgen.sim.usv import UsvPlant, mismatched_parameters, pose_noise  # noqa: F401
    from nhgen.sim.usv_scenarios import CASES, TargetJet, run_setpoint, run_track, target_expressions
    from nhgen.sim.robot import Cycle, Ramp, ReferenceGenerator, law  # noqa: F401
    from nhgen.sim.robot_scenarios import register_scenarios  # noqa: F401
    jet = TargetJet(*target_expressions("line", 0.2))
    assert jet(0.0)[:2] == (0.5, 0.2 * math.cos(math.radians(30.0)))
    assert set(CASES) == {"1", "2"} and callable(run_setpoint) and callable(run_track)
