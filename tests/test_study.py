"""nhgen study: the batched closed loop against the scalar scenario runner, runs independent of chunking,
failed runs recorded, reports, resume, bad input, and a real Dask cluster losing a worker mid-study."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SCEN = REPO / "models" / "scenarios"


def short(tmp_path, kind="circle", duration=3.0, hold=1.0):
    text = (SCEN / f"usv_track_{kind}.toml").read_text()
    text = text.replace("duration = 20.0", f"duration = {duration}").replace("hold = 5.0", f"hold = {hold}")
    f = tmp_path / f"{kind}.toml"
    f.write_text(text)
    return f


def spec_for(file, runs, vary=("all",), seed=3, distribution="uniform", initial=(), axes=(), per=1):
    from nhgen.sim import generic
    from nhgen.study import plan
    sc = generic.load_scenario(file)
    P = generic.prepare(sc)
    bnd = plan.parameter_bounds(P, list(vary), {}, 1.0, file) if vary else {}
    return {"kind": "sweep" if axes else "montecarlo", "scenario": str(file), "root": str(REPO), "seed": seed,
            "distribution": distribution, "vary": [[k, v[0], v[1]] for k, v in bnd.items()],
            "initial": [list(i) for i in initial], "axes": [list(a) for a in axes], "per_point": per,
            "runs_total": runs}, P


def test_batched_runs_match_the_scalar_runner_run_for_run(tmp_path):
    from nhgen.sim import generic
    from nhgen.study import plan
    f = short(tmp_path, "circle", duration=6.0, hold=1.0)
    spec, P = spec_for(f, 3, initial=[("psi", 0.3)])
    res = plan.run_chunk(spec, 0, 3)
    names = P["plant_b"].param_names
    for i in range(2):
        sc = generic.load_scenario(f)
        sc["parameters"] = {n: float(res["plant_params"][i, j]) for j, n in enumerate(names)}
        sc["initial"] = {s: float(res["initial_state"][i, j]) for j, s in enumerate(P["states"])}
        ref = generic.run_scenario(sc, progress=False)
        # RK4 at the control period against solve_ivp (rtol 1e-8) under the same zero-order hold
        np.testing.assert_allclose(res["final_state"][i], list(ref["final_state"].values()), atol=1e-7)
        np.testing.assert_allclose(res["peak_input"][i], [ref["max_abs_input"][n] for n in P["inputs"]], rtol=1e-6)
        assert bool(res["converged"][i]) == ref["converged"]
        assert (ref["reach_time_s"] is None) == math.isnan(res["reach_time"][i])
        if ref["reach_time_s"] is not None:
            assert abs(res["reach_time"][i] - ref["reach_time_s"]) < 1e-9
        assert res["guard_steps"][i] == ref["singular_steps"]
        assert abs(res["error_max_hold"][i] - ref["tracking_error_max_hold_m"]) < 1e-7


def test_runs_do_not_depend_on_chunking_and_stay_in_bounds(tmp_path):
    from nhgen.study import plan
    f = short(tmp_path, "line", duration=1.0, hold=0.5)
    spec, P = spec_for(f, 12, distribution="normal")
    whole = plan.run_chunk(spec, 0, 12)
    parts = [plan.run_chunk(spec, lo, hi) for lo, hi in ((0, 5), (5, 6), (6, 12))]
    for k, v in whole.items():
        assert np.array_equal(v, np.concatenate([p[k] for p in parts]), equal_nan=True), k
    names = P["plant_b"].param_names
    for name, nom, unc in spec["vary"]:
        col = whole["plant_params"][:, names.index(name)]
        assert np.all(np.abs(col - nom) <= unc) and np.ptp(col) > 0
    other = plan.run_chunk(dict(spec, seed=4), 0, 12)
    assert not np.array_equal(other["plant_params"], whole["plant_params"])


def test_diverging_run_is_recorded_failed_and_the_others_unchanged(tmp_path):
    from nhgen.study import plan
    f = short(tmp_path, "line", duration=1.0, hold=0.5)
    spec, P = spec_for(f, 4)
    sc, P2, batch = plan.load(spec)
    pp, lp, x0 = plan.draw(spec, P2, 0, 4)
    ref = batch.run(pp, lp, x0)
    pp[1, P2["plant_b"].param_names.index("m33")] = 1e-30     # yaw inertia ~0: omega runs away in one step
    res = batch.run(pp, lp, x0)
    assert res["failed"][1] and not res["converged"][1] and res["fail_code"][1] in (1, 2, 3)
    assert 0 < res["fail_time"][1] <= 1.0
    for k in ("final_state", "peak_input", "reach_time", "hold_ratio"):
        keep = [0, 2, 3]
        assert np.array_equal(res[k][keep], ref[k][keep], equal_nan=True), k


def test_path_derivatives_against_finite_differences(tmp_path):
    from nhgen.sim import generic
    for kind in ("line", "circle"):
        P = generic.prepare(generic.load_scenario(SCEN / f"usv_track_{kind}.toml"))
        path, h = P["path"], 1e-4
        for t in (0.3, 2.7):
            for k in range(3):
                d = (np.array(path.derivative(t + h, k)) - np.array(path.derivative(t - h, k))) / (2 * h)
                np.testing.assert_allclose(d, path.derivative(t, k + 1), atol=1e-6)
    bad = (SCEN / "usv_track_line.toml").read_text().replace('path = "line"', 'path = "spiral"')
    (tmp_path / "b.toml").write_text(bad)
    from nhgen.errors import ModelError
    with pytest.raises(ModelError, match="target.path"):
        generic.prepare(generic.load_scenario(tmp_path / "b.toml"))


def test_wilson_interval_against_its_closed_form():
    from nhgen.study.report import wilson
    z = 1.959963984540054
    for k, n in ((0, 40), (37, 40), (500, 1000)):
        p = k / n
        c = (p + z * z / (2 * n)) / (1 + z * z / n)
        w = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        lo, hi = wilson(k, n)
        assert abs(lo - (c - w)) < 1e-9 and abs(hi - (c + w)) < 1e-9


def _cli(args, capsys):
    from nhgen.cli import main
    code = main(["--project", str(REPO), *args])
    return code, capsys.readouterr()


def test_montecarlo_cli_outputs_resume_and_replay(tmp_path, capsys):
    from nhgen.sim import generic
    f = short(tmp_path, "circle", duration=6.0, hold=1.0)
    out = tmp_path / "out"
    args = ["study", "montecarlo", str(f), "--runs", "6", "--vary", "m22,m33", "--scheduler", "none",
            "--chunk", "3", "--out", str(out), "--json", str(tmp_path / "s.json"), "--plot", str(tmp_path / "p.png"),
            "--worst", "2", "--quiet"]
    code, cap = _cli(args, capsys)
    assert code == 0, cap.err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["runs"] == 6 and 0 <= s["success_ci95_wilson"][0] <= s["success_rate"] <= s["success_ci95_wilson"][1]
    assert set(s["varied"]) == {"m22", "m33"} and set(s["sensitivity"]) == {"m22", "m33"}
    assert (tmp_path / "p.png").stat().st_size > 10_000
    first = dict(np.load(out / "results.npz"))
    chunks = sorted((out / "chunks").glob("*.npz"))
    assert len(chunks) == 2
    chunks[1].unlink()                                    # an interrupted study: one chunk missing
    kept = chunks[0].stat().st_mtime_ns
    code, cap = _cli(args[:-1], capsys)
    assert code == 0 and "resuming: 3 runs" in cap.out
    assert chunks[0].stat().st_mtime_ns == kept
    again = dict(np.load(out / "results.npz"))
    for k in first:
        assert np.array_equal(first[k], again[k], equal_nan=True), k
    w = s["worst"][0]
    sc = generic.load_scenario(out / "worst" / f"run_{w['run']}.toml")
    ref = generic.run_scenario(sc, progress=False)
    i = w["run"]
    np.testing.assert_allclose(first["final_state"][i], list(ref["final_state"].values()), atol=1e-7)
    assert ref["converged"] == bool(first["converged"][i])


def test_sweep_grid_and_heat_map(tmp_path, capsys):
    f = short(tmp_path, "line", duration=6.0, hold=1.0)
    code, cap = _cli(["study", "sweep", str(f), "--param", "kr=0.4:1.2:3", "--param", "initial.psi=0:1:2",
                      "--scheduler", "none", "--chunk", "6", "--json", str(tmp_path / "s.json"), "--plot", str(tmp_path / "h.png"),
                      "--quiet"], capsys)
    assert code == 0, cap.err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["runs"] == 6 and np.array(s["grid"]["success_rate"]).shape == (3, 2)
    assert s["axes"][0]["kind"] == "gain" and s["axes"][1]["kind"] == "initial"
    assert (tmp_path / "h.png").stat().st_size > 10_000


@pytest.mark.parametrize("extra, words", [
    (["--vary", "m99"], ["--vary", "m99"]),
    (["--runs", "0"], ["--runs"]),
    (["--vary", "m33", "--bound", "m33=0.05"], ["--bound", "non-positive"]),
    (["--scheduler", "tcp://127.0.0.1:9", "--timeout", "1"], ["--scheduler", "cannot reach", "1 s"]),
    (["--out", "/proc/nhgen-study"], ["--out"]),
    (["--param", "m33=0:0.1:3"], ["--param", "non-positive"]),
])
def test_bad_input_one_line_exit_2(tmp_path, extra, words, capsys):
    f = short(tmp_path, "line", duration=0.5, hold=0.2)
    kind = "sweep" if "--param" in extra else "montecarlo"
    t0 = time.monotonic()
    try:
        code, cap = _cli(["study", kind, str(f), "--runs", "2", "--quiet", "--scheduler", "none", *extra], capsys)
    except SystemExit as exc:                       # argparse's own one-line errors
        code, cap = exc.code, capsys.readouterr()
    assert code == 2, (cap.out, cap.err)
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nhgen: error:") and "Traceback" not in cap.err, cap.err
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert time.monotonic() - t0 < 20
    assert not list(tmp_path.glob("**/*.npz"))      # nothing half-written


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_killed_worker_loses_no_run(tmp_path):
    from conftest import require_tool
    require_tool("py:distributed")
    from nhgen.study import execute
    f = short(tmp_path, "line", duration=2.0, hold=0.5)
    spec, _ = spec_for(f, 24)
    serial = execute.execute(spec, 2, "none", progress=False, info=lambda m: None)
    dask = str(Path(sys.executable).with_name("dask"))
    port = _free_port()
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--no-nanny",
                                           "--no-dashboard", "--host", "127.0.0.1"], cwd=REPO, env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        from distributed import Client
        with Client(f"tcp://127.0.0.1:{port}", timeout="20s") as c:
            c.wait_for_workers(2, timeout=20)
        killed = []

        def kill_one(lo, res):
            if not killed:
                os.killpg(procs[2].pid, signal.SIGKILL)
                killed.append(lo)
        res = execute.execute(spec, 2, f"tcp://127.0.0.1:{port}", out=tmp_path / "o", progress=False,
                              on_chunk=kill_one, info=lambda m: None)
        assert killed and procs[2].wait(timeout=5) is not None
        for k in serial:
            assert np.array_equal(serial[k], res[k], equal_nan=True), k
        assert len(list((tmp_path / "o" / "chunks").glob("*.npz"))) == 12
    finally:
        for p in procs[::-1]:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)


def test_batched_hybrid_setpoint_against_the_simulator_supervisor(tmp_path):
    """The vectorised supervisor (Section 3.3.4) against nhgen simulate usv-setpoint's own one, case 1."""
    from nhgen.sim.usv_scenarios import run_setpoint
    from nhgen.study import plan
    text = (SCEN / "usv_setpoint_case1.toml").read_text().replace("duration = 40.0", "duration = 12.01")
    f = tmp_path / "c1.toml"
    f.write_text(text.replace("hold = 5.0", "hold = 1.0"))
    spec, P = spec_for(f, 1, vary=())
    res = plan.run_chunk(spec, 0, 1)
    _, ctl, _, sim, _ = run_setpoint(case="1", drag="power", duration=12.0, progress=False)
    assert len(ctl.retrigger_times) == res["retriggers"][0] == 1
    np.testing.assert_allclose(res["final_state"][0], sim.x[-1], atol=2e-5)


def test_batched_saturated_tracking_against_the_simulator(tmp_path):
    """[plant] saturate: limits on the plant, the law's f_lim/T_lim and its anti-windup, against
    nhgen simulate usv-track --saturate (the circle needs T at T_max)."""
    from nhgen.sim.usv_scenarios import run_track
    from nhgen.study import plan
    text = (SCEN / "usv_track_circle_saturated.toml").read_text().replace("duration = 20.0", "duration = 6.01")
    f = tmp_path / "cs.toml"
    f.write_text(text.replace("hold = 5.0", "hold = 1.0"))
    spec, P = spec_for(f, 1, vary=())
    res = plan.run_chunk(spec, 0, 1)
    _, plant, sim, rep = run_track("circle", saturate=True, duration=6.0, progress=False)
    assert res["peak_input"][0, 1] == plant.T_max == rep["peak_moment"]
    np.testing.assert_allclose(res["final_state"][0], sim.x[-1], atol=1e-6)


@pytest.mark.slow
def test_local_cluster_equals_serial_and_edited_scenario_is_not_resumed(tmp_path, capsys):
    require = __import__("conftest").require_tool
    require("py:distributed")
    f = short(tmp_path, "line", duration=1.0, hold=0.5)
    base = ["study", "montecarlo", str(f), "--runs", "8", "--vary", "all", "--chunk", "2", "--quiet"]
    code, _ = _cli([*base, "--scheduler", "none", "--out", str(tmp_path / "a")], capsys)
    assert code == 0
    code, cap = _cli([*base, "--scheduler", "local", "--workers", "2", "--out", str(tmp_path / "b")], capsys)
    assert code == 0, cap.err
    a, b = np.load(tmp_path / "a" / "results.npz"), np.load(tmp_path / "b" / "results.npz")
    for k in a.files:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    f.write_text(f.read_text().replace("speed = 0.2", "speed = 0.15"))    # another study now
    code, cap = _cli([*base, "--scheduler", "none", "--out", str(tmp_path / "a")], capsys)
    assert code == 2 and "holds another study" in cap.err


def test_measurement_noise_per_run_seed_replays_and_is_chunk_independent(tmp_path):
    from nhgen.sim import generic
    from nhgen.study import plan
    text = short(tmp_path, "circle", duration=2.0, hold=0.5).read_text()
    f = tmp_path / "noisy.toml"
    f.write_text(text.replace("[target]", "[measure]\nnoise = { x = 0.002, y = 0.002, psi = 0.01 }\n\n[target]"))
    spec, P = spec_for(f, 4, vary=("m33",))
    whole, part = plan.run_chunk(spec, 0, 4), plan.run_chunk(spec, 1, 3)
    for k in whole:
        assert np.array_equal(whole[k][1:3], part[k], equal_nan=True), k
    assert len(set(whole["noise_seed"].tolist())) == 4
    quiet = plan.run_chunk(dict(spec, scenario=str(short(tmp_path, "circle", duration=2.0, hold=0.5))), 0, 1)
    assert np.max(np.abs(quiet["final_state"][0] - whole["final_state"][0])) > 1e-4    # the noise acts
    sc = generic.load_scenario(f)
    sc["parameters"] = {"m33": float(whole["plant_params"][0, P["plant_b"].param_names.index("m33")])}
    sc["measure_keys"] = dict(sc["measure_keys"], seed=int(whole["noise_seed"][0]))
    ref = generic.run_scenario(sc, progress=False)
    np.testing.assert_allclose(whole["final_state"][0], list(ref["final_state"].values()), atol=1e-7)
