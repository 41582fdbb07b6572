"""nhgen as a toolkit: projects, manifests and the SymPy-free runtime, a new vehicle
declared only as data, and the installed wheel outside any checkout (issue: toolkit)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import require_tool

REPO = Path(__file__).resolve().parent.parent
VESSEL = REPO / "tests" / "fixtures" / "vessel"
PY = sys.executable
NHGEN = str(Path(sys.executable).with_name("nhgen"))


def run(args, cwd, env=None, timeout=300):
    e = {k: v for k, v in os.environ.items() if k not in ("NHGEN_PROJECT",)}
    e.update(env or {})
    return subprocess.run(args, cwd=cwd, env=e, capture_output=True, text=True, timeout=timeout)


def one_line_error(p, *words):
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nhgen: error:") and "Traceback" not in p.stderr, p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


# ----------------------------------------------------------------------------- projects
def test_project_discovery_order(tmp_path, monkeypatch):
    from nhgen import project
    a, b = tmp_path / "a", tmp_path / "b"
    for d, name in ((a, "alpha"), (b, "beta")):
        (d / "sub" / "deeper").mkdir(parents=True)
        (d / "nhgen.toml").write_text(f'[project]\nname = "{name}"\n[paths]\ngenerated = "out"\n')
    monkeypatch.delenv("NHGEN_PROJECT", raising=False)
    monkeypatch.chdir(a / "sub" / "deeper")
    try:
        project.use(None)
        assert project.current().name == "alpha" and project.current().generated == a / "out"
        monkeypatch.setenv("NHGEN_PROJECT", str(b))
        project.use(None)
        assert project.current().name == "beta"
        project.use(a)                                   # --project wins over the environment
        assert project.current().name == "alpha"
    finally:
        project.use(None)


def test_project_errors(tmp_path):
    p = run([NHGEN, "check", "usv"], cwd=tmp_path)
    one_line_error(p, "--project", "nhgen.toml", "nhgen init")
    one_line_error(run([NHGEN, "--project", str(tmp_path / "none"), "check", "usv"], cwd=tmp_path), "--project")
    (tmp_path / "nhgen.toml").write_text('[paths]\nmodels = "../outside"\n')
    one_line_error(run([NHGEN, "check", "usv"], cwd=tmp_path), "nhgen.toml", "paths.models")
    (tmp_path / "nhgen.toml").write_text('[paths]\nmodles = "m"\n')
    one_line_error(run([NHGEN, "check", "usv"], cwd=tmp_path), "paths.modles", "unknown key")
    (tmp_path / "nhgen.toml").write_text('[project\n')
    one_line_error(run([NHGEN, "check", "usv"], cwd=tmp_path), "nhgen.toml", "TOML")


def test_init_scaffolds_and_refuses_overwrite(tmp_path):
    p = run([NHGEN, "init", str(tmp_path / "proj"), "--examples"], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    proj = tmp_path / "proj"
    assert (proj / "models" / "usv.toml").read_text() == (REPO / "models" / "usv.toml").read_text()
    assert (proj / "models" / "controllers" / "usv_setpoint.toml").is_file()
    assert not (proj / "models" / "controllers" / "usv_setpoint_power.toml").exists()   # studies stay out
    before = (proj / "nhgen.toml").read_bytes()
    one_line_error(run([NHGEN, "init", str(proj)], cwd=tmp_path), "already exists")
    assert (proj / "nhgen.toml").read_bytes() == before


# ----------------------------------------------------------------------------- manifests and runtime
@pytest.fixture(scope="module")
def vessel_project(tmp_path_factory):
    """The vessel project (a vehicle nhgen does not ship) derived into a temp folder."""
    root = tmp_path_factory.mktemp("vessel") / "proj"
    shutil.copytree(VESSEL, root)
    p = run([NHGEN, "derive", "--all"], cwd=root)
    assert p.returncode == 0, p.stderr
    return root


def test_manifest_one_parameter_layout(vessel_project):
    """The manifest's layout is the numpy argument, the C struct and <bundle>_params_default."""
    import re
    for bundle in ("dynamics", "surge_heading_smc"):
        man = json.loads((vessel_project / "generated" / "vessel" / f"{bundle}.manifest.json").read_text())
        names, nominal = man["parameters"]["names"], man["parameters"]["nominal"]
        for f in man["functions"]:
            for a in f["inputs"]:
                if a["is_parameters"]:
                    assert a["symbols"] == names, (bundle, f["name"])
        h = (vessel_project / "generated" / "vessel" / "c" / f"{bundle}.h").read_text()
        fields = re.findall(r"^    float (\w+);  /\* (\w+) \*/$", h, re.M)
        assert [s for _, s in fields] == names
        block = h.split("_params_default = {", 1)[1].split("};", 1)[0]
        values = [float(v.rstrip("F")) for v in re.findall(r"([-0-9.e+]+F),", block)]
        assert np.array_equal(np.float32(values), np.float32(nominal))   # the same float32 bits
        # nominal values come from the model and controller files
        assert dict(zip(names, nominal)).get("m11", 25.8) == 25.8


def test_runtime_refuses_edited_module_and_manifest(vessel_project, tmp_path):
    from nhgen import runtime
    from nhgen.errors import ModelError
    gen = tmp_path / "generated"
    shutil.copytree(vessel_project / "generated", gen)
    b = runtime.load_bundle("vessel", "dynamics", root=gen)
    out = b.function("rhs")(state=(0, 0, 0, 1.0, 0, 0), input=(0, 0))
    assert out["status"] == 0 and out["xdot"][0] == pytest.approx(1.0)
    mod = gen / "vessel" / "numpy" / "dynamics.py"
    mod.write_text(mod.read_text().replace("STATUS_OK = 0", "STATUS_OK = 0  # edited"))
    with pytest.raises(ModelError, match="dynamics.py.*does not match its manifest"):
        runtime.load_bundle("vessel", "dynamics", root=gen)
    man = gen / "vessel" / "surge_heading_smc.manifest.json"
    data = json.loads(man.read_text())
    data["parameters"]["nominal"][0] += 1.0
    man.write_text(json.dumps(data))
    with pytest.raises(ModelError, match="manifest.json.*does not match the module"):
        runtime.load_bundle("vessel", "surge_heading_smc", root=gen)
    man.write_text("{}")
    with pytest.raises(ModelError, match="format"):
        runtime.load_bundle("vessel", "surge_heading_smc", root=gen)


def test_generic_dynamics_against_finite_differences(vessel_project):
    """A = d rhs/dx, B = d rhs/du and f + G u = rhs, checked on the generated code by central differences."""
    from nhgen import runtime
    b = runtime.load_bundle("vessel", "dynamics", root=vessel_project / "generated")
    rhs, jac = b.function("rhs"), b.function("jacobians")
    drift, G = b.function("drift"), b.function("input_matrix")
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform(-1, 1, 6)
        u = rng.uniform(-5, 5, 2)
        out = jac(state=x, input=u)
        A = np.array(out["A"]).reshape(6, 6)
        B = np.array(out["B"]).reshape(6, 2)
        h = 1e-6
        for j in range(6):
            e = np.zeros(6); e[j] = h
            fd = (np.array(rhs(state=x + e, input=u)["xdot"]) - np.array(rhs(state=x - e, input=u)["xdot"])) / (2 * h)
            assert np.allclose(A[:, j], fd, atol=1e-6)
        for j in range(2):
            e = np.zeros(2); e[j] = h
            fd = (np.array(rhs(state=x, input=u + e)["xdot"]) - np.array(rhs(state=x, input=u - e)["xdot"])) / (2 * h)
            assert np.allclose(B[:, j], fd, atol=1e-6)
        f = np.array(drift(state=x)["f"])
        g = np.array(G(state=x)["G"]).reshape(6, 2)
        assert np.allclose(f + g @ u, rhs(state=x, input=u)["xdot"], atol=1e-12)


@pytest.mark.arm
def test_new_vehicle_chain(vessel_project, tmp_path):
    """A vehicle declared only in TOML: check, derive --check, verify (ARMv4T included) and a
    closed loop that converges, with its reaching law checked along the simulated run."""
    for t in ("arm-none-eabi-gcc", "qemu-arm", "py:unicorn"):
        require_tool(t)
    root = vessel_project
    p = run([NHGEN, "check", "vessel", "--json"], cwd=root)
    assert p.returncode == 0, p.stdout + p.stderr
    rep = json.loads(p.stdout)
    assert rep["accessibility_rank"] == 6 and rep["brockett_necessary_condition"] is False
    p = run([NHGEN, "derive", "--check"], cwd=root)
    assert p.returncode == 0 and "up to date" in p.stderr, p.stderr
    p = run([NHGEN, "verify", "--all", "--points", "40"], cwd=root)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr
    assert "vessel/surge_heading_smc/surge_heading_smc_law c_armv4t " in p.stdout
    assert p.stdout.count("ok   ") >= 2 * 7 and "FAIL" not in p.stdout
    js = tmp_path / "r.json"
    p = run([NHGEN, "simulate", "models/scenarios/vessel_surge_heading.toml", "--json", str(js)], cwd=root)
    assert p.returncode == 0, p.stdout + p.stderr
    rep = json.loads(js.read_text())
    assert rep["converged"] and rep["reach_time_s"] is not None and rep["reach_time_s"] < 15.0
    fs = rep["final_state"]
    assert abs(fs["u"] - 1.0) < 0.02 and abs(fs["psi"] - 0.8) < 0.05      # surge speed and heading held
    # a target the actuators cannot reach in the time: runs, does not converge, exit 1
    sc = (root / "models/scenarios/vessel_surge_heading.toml").read_text().replace("duration = 40.0", "duration = 2.0")
    (tmp_path / "short.toml").write_text(sc)
    p = run([NHGEN, "simulate", str(tmp_path / "short.toml")], cwd=root)
    assert p.returncode == 1 and "NOT converged" in p.stdout, p.stdout + p.stderr
    bad = sc.replace("m11 = 1.03", "m11 = 1.5")
    (tmp_path / "bad.toml").write_text(bad)
    one_line_error(run([NHGEN, "simulate", str(tmp_path / "bad.toml")], cwd=root), "plant.mismatch.m11", "bounds")
    (tmp_path / "bad2.toml").write_text(sc.replace('controller = "surge_heading_smc"', 'controller = "nope"'))
    one_line_error(run([NHGEN, "simulate", str(tmp_path / "bad2.toml")], cwd=root), "bad2.toml")


def test_simulate_scenario_file_loads_no_sympy(vessel_project):
    code = ("import sys; from nhgen.cli import main; rc = main(['simulate', "
            "'models/scenarios/vessel_surge_heading.toml']); "
            "print('SYMPY' if 'sympy' in sys.modules else 'NOSYMPY'); sys.exit(rc)")
    p = run([PY, "-c", code], cwd=vessel_project)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().endswith("NOSYMPY"), p.stdout


# ----------------------------------------------------------------------------- the wheel
@pytest.mark.slow
def test_wheel_outside_checkout(tmp_path):
    """Build the wheel, install it in a fresh venv outside the checkout, and run the chain."""
    wheels = tmp_path / "wheels"
    p = run([PY, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(REPO)],
            cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    (whl,) = wheels.glob("nhgen-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([PY, "-m", "venv", str(venv)], check=True, timeout=300)
    vpy = venv / "bin" / "python"
    # the dependencies come from the test environment's site-packages (no network needed); nhgen itself
    # only from the wheel
    site = subprocess.run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = subprocess.run([PY, "-c", "import numpy, os; print(os.path.dirname(os.path.dirname(numpy.__file__)))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "deps.pth").write_text(deps + "\n")
    p = run([str(vpy), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(whl)], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    nh = str(venv / "bin" / "nhgen")
    where = run([str(vpy), "-c", "import nhgen; print(nhgen.__file__)"], cwd=tmp_path).stdout
    assert str(venv) in where and str(REPO) not in where, where
    proj = tmp_path / "work" / "proj"
    assert run([nh, "init", str(proj), "--examples"], cwd=tmp_path).returncode == 0
    shutil.copy(VESSEL / "models" / "vessel.toml", proj / "models")
    shutil.copy(VESSEL / "models" / "controllers" / "vessel_surge_heading.toml", proj / "models" / "controllers")
    shutil.copy(VESSEL / "models" / "scenarios" / "vessel_surge_heading.toml", proj / "models" / "scenarios")
    steps = [
        ([nh, "check", "diffdrive"], 0),
        ([nh, "check", "vessel"], 0),
        ([nh, "derive", "usv", "vessel"], 0),
        ([nh, "derive", "--check", "usv", "vessel"], 0),
        ([nh, "verify", "vessel", "--points", "20", "--no-arm"], 0),
        ([nh, "simulate", str(proj / "models/scenarios/vessel_surge_heading.toml")], 0),
        ([nh, "deploy", "nxt", "--app", "usv", "--out", str(tmp_path / "app"), "--dry-run"], 0),
    ]
    for args, want in steps:
        p = run(args, cwd=proj / "models", timeout=600)      # found by walking up from a subfolder
        assert p.returncode == want, (args, p.stdout[-2000:], p.stderr[-2000:])
    assert (proj / "generated" / "vessel" / "dynamics.manifest.json").is_file()
    assert (tmp_path / "app" / "Makefile").is_file()
    assert not any(site in str(q) for q in proj.rglob("*"))
    assert not (Path(site) / "generated").exists()
    one_line_error(run([nh, "check", "usv"], cwd=tmp_path), "nhgen.toml")


def test_derive_cache_is_honest(vessel_project, tmp_path):
    """`derive` skips a bundle only when its manifest records the current inputs and its files are
    untouched: a changed model file, or a hand-edited generated file, is derived again."""
    root = tmp_path / "proj"
    shutil.copytree(vessel_project, root)
    p = run([NHGEN, "derive", "--check"], cwd=root)
    assert p.returncode == 0 and p.stderr.count("unchanged inputs, not derived") == 2, p.stderr
    assert run([NHGEN, "derive", "--check", "--no-cache"], cwd=root).returncode == 0   # the cache gives the same files
    model = root / "models" / "vessel.toml"
    model.write_text(model.read_text().replace("value = 25.8", "value = 26.0"))
    p = run([NHGEN, "derive", "--check"], cwd=root)
    assert p.returncode == 1 and "stale: generated/vessel/" in p.stderr and "not derived" not in p.stderr, p.stderr
    assert run([NHGEN, "derive", "vessel"], cwd=root).returncode == 0
    p = run([NHGEN, "derive", "--check"], cwd=root)
    assert p.returncode == 0 and "not derived" in p.stderr, p.stderr
    c = root / "generated" / "vessel" / "c" / "dynamics.c"
    c.write_text(c.read_text() + "/* edited */\n")
    p = run([NHGEN, "derive", "--check"], cwd=root)
    assert p.returncode == 1 and "stale: generated/vessel/c/dynamics.c" in p.stderr, p.stderr
