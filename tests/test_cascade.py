"""Predictive sliding-mode cascade (thesis Chapter 5): nhgen.cascade and ``nhgen simulate usv-cascade``."""
from __future__ import annotations

import math

import numpy as np
import pytest

from nhgen.cascade import Cascade, rollout, search_bounds, setup, simulate
from nhgen.cascade.core import declared_interval
from nhgen.cli import main
from nhgen.errors import ArgumentError


def test_prediction_matches_the_plant_run_with_the_same_gains():
    """One horizon (2 s) of the batched prediction, three gain sets at once, against the scenario
    runner: scalar numpy backend of the law, plant integrated by solve_ivp (rtol 1e-8)."""
    from nhgen import project
    from nhgen.sim.generic import load_scenario, run_scenario

    B, x0, _, eps = setup("line", duration=2.0)
    names = ("lambda1", "Phi2", "kr")
    sets = [{"lambda1": 1.0, "Phi2": 0.1, "kr": 0.8}, {"lambda1": 2.5, "Phi2": 0.05, "kr": 1.6},
            {"lambda1": 0.4, "Phi2": 0.3, "kr": 0.3}]
    base = np.asarray(B.P["law_params"], dtype=float)
    lp = np.repeat(base[None, :], len(sets), axis=0)
    for i, g in enumerate(sets):
        for n in names:
            lp[i, B.law_names.index(n)] = g[n]
    nsteps = B.nsteps
    pred = rollout(B, x0, np.zeros(2), 0.0, lp, nsteps - 1, eps)      # states at the last sample
    pred_full = rollout(B, x0, np.zeros(2), 0.0, lp, nsteps, eps)     # costs over the sampled instants
    for i, g in enumerate(sets):
        sc = load_scenario(project.current().scenarios / "usv_track_line.toml")
        sc["duration"] = 2.0
        sc["initial_keys"] = dict(sc["initial_keys"], integrals="zero")
        sc["controller_keys"] = {"gains": g}
        res = run_scenario(sc, progress=False)
        ref = np.array(list(res["final_state"].values()))
        assert np.max(np.abs(pred["x"][i] - ref)) < 1e-6, (g, pred["x"][i], ref)
        # the ITSE accumulator against the sampled series of the independent run
        s = res["_series"]
        pos = np.array([B.P["path"].position(t) for t in s["t"]])
        e = np.hypot(s["x"][:, 0] - pos[:, 0], s["x"][:, 1] - pos[:, 1])
        itse = float(np.sum(B.dt * s["t"] * e * e))
        assert pred_full["itse"][i] == pytest.approx(itse, rel=1e-5)
        energy = float(np.sum(B.dt * np.sum(s["u"] ** 2, axis=1)))
        assert pred_full["energy"][i] == pytest.approx(energy, rel=1e-5)
    # different gains give different predictions (the parameters do reach the law)
    assert np.max(np.abs(pred["x"][0] - pred["x"][1])) > 1e-3


def test_chosen_parameters_stay_inside_their_declared_intervals():
    from nhgen import runtime

    law_b = runtime.load_bundle("usv", "tracking_smc", "batch")
    for objective in ("itse", "energy"):
        rep, ser = simulate("circle", objective, horizon=0.5, outer_period=0.25, duration=3.0, candidates=16)
        assert rep["updates"] == 12
        for j, n in enumerate(rep["tuned"]):
            lo, hi = rep["bounds"][n]
            iv = declared_interval(law_b, n)
            assert iv[0] < lo <= rep["nominal"][n] <= hi < iv[1]
            vals = np.array(rep["parameter_evolution"][n])
            assert np.all((vals >= lo) & (vals <= hi)), (n, vals)
        # the layer did move at least one parameter off its nominal value
        assert any(np.any(np.array(rep["parameter_evolution"][n]) != rep["nominal"][n]) for n in rep["tuned"])
    # every candidate set the outer layer generates is inside the box, whatever sigma
    B, x0, I0, eps = setup("line", duration=1.0)
    C = Cascade(B, "itse", eps, 0.5, 0.5, candidates=64)
    for sigma in (0.02, 0.7, 5.0):
        C.sigma = sigma
        th = C.candidates()
        assert np.all(th >= C.bounds[:, 0] * (1 - 1e-12)) and np.all(th <= C.bounds[:, 1] * (1 + 1e-12))


def test_cascade_itse_below_fixed_gain_smc_on_the_line():
    """Measured: the issue's target is at most 0.8 of the fixed-gain SMC's ITSE on the same plant."""
    rep, ser = simulate("line", "itse", horizon=2.0, outer_period=0.5, duration=10.0, candidates=16)
    c, f = rep["cascade"]["cost"]["itse"], rep["fixed_gain_smc"]["cost"]["itse"]
    assert c <= 0.8 * f, (c, f)
    assert rep["cascade"]["converged"] and rep["failed_updates"] == 0
    # the reported ITSE is the one of the true error series (t e^2, left sums at the control instants)
    s = ser["cascade"]
    assert c == pytest.approx(float(np.sum(rep["control_period_s"] * s["t"] * s["e"] ** 2)), rel=1e-9)


def test_search_bounds_refuse_a_box_without_the_nominal_value():
    from nhgen import runtime

    law_b = runtime.load_bundle("usv", "tracking_smc", "batch")
    with pytest.raises(ArgumentError, match="excludes the nominal value"):
        search_bounds(law_b, ("lambda1",), {"lambda1": (2.0, 3.0)})
    with pytest.raises(ArgumentError, match="declared interval"):
        search_bounds(law_b, ("kr",), {"kr": (-1.0, 3.0)})
    with pytest.raises(ArgumentError, match="not a gain"):
        search_bounds(law_b, ("m11",))


def test_saturated_plant_inputs_within_the_propeller_limits_and_coarse_prediction_close():
    """With --saturate the applied inputs never exceed f_max, T_max (and reach them); the cascade with
    the coarse 0.05 s prediction step still has a lower ITSE than the fixed-gain SMC."""
    fine, _ = simulate("line", "itse", 2.0, 0.5, 2.5, 16, 0, saturate=True)
    coarse, _ = simulate("line", "itse", 2.0, 0.5, 2.5, 16, 0, saturate=True, predict_period=0.05)
    lim = fine["input_limits"]
    assert lim is not None and all(a <= b * (1 + 1e-12) for a, b in zip(fine["cascade"]["max_abs_input"], lim))
    assert max(fine["cascade"]["max_abs_input"][0] / lim[0], fine["cascade"]["max_abs_input"][1] / lim[1]) > 0.99
    assert coarse["cascade"]["cost"]["itse"] < coarse["fixed_gain_smc"]["cost"]["itse"]


@pytest.mark.parametrize("argv, needle", [
    (["--objective", "fastest"], "--objective: unknown objective 'fastest'"),
    (["--horizon", "0"], "--horizon: must be a positive number"),
    (["--horizon", "-1"], "--horizon: must be a positive number"),
    (["--outer-period", "0.015"], "--outer-period: 0.015 s is not a whole multiple of the control period 0.01 s"),
    (["--target", "spiral"], "--target: unknown target 'spiral'"),
    (["--predict-period", "0.015"], "--predict-period: 0.015 s is not a whole multiple of the control period"),
    (["--horizon", "2", "--predict-period", "0.3"], "--horizon: 2 s is not a whole multiple of the control period 0.3 s"),
    (["--bound", "lambda1=2,3"], "--bound: lambda1: [2, 3] excludes the nominal value 1"),
])
def test_bad_input_is_a_one_line_error(tmp_path, capsys, argv, needle):
    js = tmp_path / "out.json"
    code = main(["simulate", "usv-cascade", *argv, "--duration", "1", "--json", str(js), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and needle in err and "Traceback" not in err
    assert not js.exists()


def test_cli_writes_report_and_plot(tmp_path, capsys):
    js, png = tmp_path / "r.json", tmp_path / "r.png"
    code = main(["simulate", "usv-cascade", "--target", "line", "--objective", "time", "--horizon", "0.5",
                 "--outer-period", "0.5", "--duration", "2", "--candidates", "8", "--json", str(js),
                 "--plot", str(png), "--quiet"])
    import json

    rep = json.loads(js.read_text())
    assert code == (0 if rep["converged"] else 1)
    assert png.stat().st_size > 10_000
    ev = rep["parameter_evolution"]
    assert len(ev["t"]) == 4 and len(ev["solve_time_ms"]) == 4 and rep["solve_time_ms"]["median"] > 0
    assert ev["t"] == pytest.approx([0.0, 0.5, 1.0, 1.5]) and not any(ev["failed"])
    assert math.isfinite(rep["cost_ratio"]["time"])


def test_offline_optimum_no_worse_than_the_nominal_gains_and_inside_the_box():
    """The offline column: the search never accepts a worse whole-run cost than the set it holds,
    and it starts at the nominal gains, so its ITSE is at most the fixed-gain SMC's (same run)."""
    from nhgen.cascade.core import optimise_offline

    params, fig = optimise_offline("line", "itse", iterations=2, candidates=8, duration=2.0)
    B, x0, I0, eps = setup("line", duration=2.0)
    fixed = rollout(B, x0, I0, 0.0, np.asarray(B.P["law_params"], dtype=float)[None, :], B.nsteps, eps)
    assert fig["cost"]["itse"] <= float(fixed["itse"][0])
    nominal = B.P["law_params"]
    for n, v in params.items():
        nom = nominal[B.law_names.index(n)]
        assert nom / 4 * (1 - 1e-12) <= v <= 4 * nom * (1 + 1e-12)
