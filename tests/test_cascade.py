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
        rep, ser = simulate("circle", objective, horizon=0.5, outer_period=0.25, duration=3.0, compile=False)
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
    C = Cascade(B, "itse", eps, 0.5, 0.5, candidates=64, method="es")
    for sigma in (0.02, 0.7, 5.0):
        C.sigma = sigma
        th = C.candidates()
        assert np.all(th >= C.bounds[:, 0] * (1 - 1e-12)) and np.all(th <= C.bounds[:, 1] * (1 + 1e-12))


def test_cascade_itse_below_fixed_gain_smc_on_the_line():
    """Measured: the issue's target is at most 0.8 of the fixed-gain SMC's ITSE on the same plant."""
    rep, ser = simulate("line", "itse", horizon=2.0, outer_period=0.5, duration=10.0, compile=False)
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
    fine, _ = simulate("line", "itse", 2.0, 0.5, 2.5, saturate=True, compile=False)
    coarse, _ = simulate("line", "itse", 2.0, 0.5, 2.5, saturate=True, predict_period=0.05, compile=False)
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
    (["--horizon", "11"], "--horizon: must be in (0, 10] s, got 11.0"),
    (["--bound", "lambda1=2,3"], "--bound: lambda1: [2, 3] excludes the nominal value 1"),
    (["--outer-period", "0"], "--outer-period: must be a positive number"),
    (["--outer-period", "-0.5"], "--outer-period: must be a positive number"),
    (["--objective", "energy"], "--objective: energy is not an objective of the line target"),
    (["--target", "circle", "--constrained"], "--objective: itse --constrained is not an objective of the circle"),
    (["--constrained", "--saturate"], "--constrained: the input limits are constraints of the outer problem"),
    (["--unlimited", "--saturate"], "--unlimited: leaves the propeller limits out; it cannot go with --saturate"),
    (["--unlimited", "--constrained"], "--unlimited: leaves the propeller limits out; it cannot go with --constrained"),
    (["--blocks", "7"], "--blocks: must be an integer in [1, 20] dividing the 300 prediction steps"),
    (["--method", "newton"], "--method: unknown method 'newton'"),
    (["--iterations", "0"], "--iterations: must be >= 1, got 0"),
    (["--first-iterations", "51"], "--first-iterations: must be an integer in [1, 50], got 51"),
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
                 "--outer-period", "0.5", "--duration", "2", "--vm", "--json", str(js),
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
    from nhgen.cascade.core import BOX_FACTOR

    nominal = B.P["law_params"]
    for n, v in params.items():
        nom = nominal[B.law_names.index(n)]
        assert nom / BOX_FACTOR * (1 - 1e-12) <= v <= BOX_FACTOR * nom * (1 + 1e-12)


def _horizon(target, saturate, horizon, nb, compile=False):
    from nhgen.cascade.predict import ClosedLoopPrediction

    B, x0, I0, eps = setup(target, saturate=saturate)
    C = Cascade(B, "itse", eps, horizon, horizon, compile=False, blocks=nb)
    x = x0 + np.array([0.0, 0.0, 0.0, 0.05, 0.01, 0.02])      # moving, so no velocity is exactly 0
    pred = ClosedLoopPrediction(B, C.idx, C.p_steps, C.p_dt, nb, compile=compile)
    TG, POS, tk = C.horizon_data(1.0)
    rng = np.random.default_rng(3)
    z = np.log(C.nominal)[:, None] + 0.3 * rng.standard_normal((len(C.idx), nb))
    return B, C, pred, (x, I0), (TG, POS, tk), z, eps


@pytest.mark.parametrize("saturate", [False, True])
def test_casadi_prediction_and_gradient_match_the_numpy_rollout_and_central_differences(saturate):
    """The compiled-form prediction (generated CasADi law and rhs under mapaccum, 2 blocks) against the
    batched numpy rollout (errors, inputs, final state, and the ITSE, time and energy sums), and the
    gradients from its AD Jacobian against central differences of the numpy rollout in log-parameter space."""
    from nhgen.cascade.solve import Objective

    B, C, pred, (x, I), (TG, POS, tk), z, eps = _horizon("line", saturate, 0.5, 2)
    n, nb, d = C.p_steps, 2, len(C.idx)
    out = pred.evaluate(z, np.r_[x, I], TG, POS, C.base, B.P["pvec_arr"], jac=True)

    def numpy_run(zz):       # rows: parameter sets; the block schedule stepped segment by segment
        rows = zz.shape[0]
        xs, Is = np.repeat(x[None], rows, 0), np.repeat(I[None], rows, 0)
        out = {"itse": np.zeros(rows), "time": np.zeros(rows), "energy": np.zeros(rows), "e": [], "u": []}
        for j in range(nb):
            lp = C.params_matrix(np.exp(zz[:, :, j]))
            r = rollout(B, xs, Is, 1.0 + j * n // nb * B.dt, lp, n // nb, eps, want=True)
            for k in ("itse", "time", "energy"):
                out[k] += r[k]
            out["e"].append(r["series"]["e"]); out["u"].append(r["series"]["u"])
            xs, Is = r["x"], r["I"]
        out["e"], out["u"], out["xI"] = np.concatenate(out["e"]), np.concatenate(out["u"]), np.hstack([xs, Is])
        return out

    ref = numpy_run(z[None])
    e_ca = np.hypot(out["D"][0, :n], out["D"][1, :n])
    assert np.max(np.abs(e_ca - ref["e"][:, 0])) < 1e-12
    assert np.max(np.abs(out["U"].T - ref["u"][:, 0])) < 1e-12
    assert np.max(np.abs(out["xI_end"] - ref["xI"][0])) < 1e-12
    # each objective's cost from the residuals, and its gradient 2 J^T r against central differences
    # of the numpy rollout in log-parameter space (all 2 d nb perturbed sets in one batched rollout)
    h = 1e-6
    zz = np.repeat(z[None], 2 * d * nb, 0)
    for k in range(d * nb):
        i, j = k % d, k // d
        zz[2 * k, i, j] += h
        zz[2 * k + 1, i, j] -= h
    pert = numpy_run(zz)
    for kind in ("itse", "time", "energy"):
        cost, r, Jr, _, _ = Objective(kind, eps, B.dt).terms(out, tk)
        assert cost == pytest.approx(float(ref[kind][0]), rel=1e-10), kind
        fd = (pert[kind][0::2] - pert[kind][1::2]) / (2 * h)
        grad = 2.0 * Jr.T @ r
        assert np.max(np.abs(grad - fd)) <= 1e-5 * np.max(np.abs(fd)), (kind, grad, fd)
        assert np.max(np.abs(fd)) > 1e-6 * cost                   # the parameters do move the cost


def test_compiled_prediction_equals_the_casadi_vm():
    """The C build of the prediction (here at -O0, a quicker build than the default -O2) gives the
    virtual machine's numbers, Jacobian included."""
    B, C, vm, (x, I), (TG, POS, tk), z, eps = _horizon("circle", True, 0.2, 1)
    from nhgen.cascade.predict import ClosedLoopPrediction
    c = ClosedLoopPrediction(B, C.idx, C.p_steps, C.p_dt, 1, compile="-O0")
    assert c.backend == "casadi-c", c.note
    a = vm.evaluate(z, np.r_[x, I], TG, POS, C.base, B.P["pvec_arr"], jac=True)
    b = c.evaluate(z, np.r_[x, I], TG, POS, C.base, B.P["pvec_arr"], jac=True)
    for k in ("D", "U", "xI_end", "jac"):
        assert np.max(np.abs(a[k] - b[k])) <= 1e-12 * max(1.0, np.max(np.abs(a[k]))), k
    assert np.max(np.abs(b["jac"])) > 0


def test_constrained_itse_keeps_the_inputs_within_the_propeller_limits():
    """--constrained: plant and law unclipped, |f| <= f_max and |T| <= T_max as path constraints of the outer
    problem.  Without them the cascade exceeds the limits on the same run; with them the true run stays
    within, and the cascade still tracks better than the fixed-gain SMC."""
    free, sf = simulate("line", "itse", 1.0, 0.5, 3.0, compile=False)
    cons, sc = simulate("line", "itse", 1.0, 0.5, 3.0, constrained=True, compile=False)
    lim = np.array(cons["model_input_limits"])
    assert cons["input_limits"] is None and cons["saturate"] is False          # nothing clips on the plant
    assert np.max(np.abs(sf["cascade"]["u"]) / lim) > 1.05                       # the unconstrained one exceeds
    peak = np.max(np.abs(sc["cascade"]["u"]), axis=0)
    assert np.all(peak <= lim * (1 + 1e-9)) and cons["input_limits_hold_on_true_run"]
    assert cons["peak_input_over_limit"] == pytest.approx(list(peak / lim))
    assert cons["cascade"]["cost"]["itse"] < cons["fixed_gain_smc"]["cost"]["itse"]


def test_a_failed_outer_solve_keeps_the_last_parameters_and_the_inner_law_runs_on(monkeypatch):
    """A prediction that turns non-finite (updates at 1.0 s and 1.5 s) or a QP that fails (at 2.5 s): the
    update is reported failed, the parameters of the previous update stay applied, the run completes."""
    from nhgen.cascade import predict, solve

    state = {"t": None}
    orig_h, orig_ev, orig_step = Cascade.horizon_data, predict.ClosedLoopPrediction.evaluate, solve.GaussNewton.step

    def horizon_data(self, t):
        state["t"] = t
        return orig_h(self, t)

    def evaluate(self, *a, **k):
        out = orig_ev(self, *a, **k)
        if 1.0 <= state["t"] < 2.0:
            out["D"] = out["D"] * np.nan
        return out

    def step(self, *a, **k):
        return None if abs(state["t"] - 2.5) < 1e-9 else orig_step(self, *a, **k)

    monkeypatch.setattr(Cascade, "horizon_data", horizon_data)
    monkeypatch.setattr(predict.ClosedLoopPrediction, "evaluate", evaluate)
    monkeypatch.setattr(solve.GaussNewton, "step", step)
    rep, ser = simulate("line", "itse", 0.5, 0.5, 4.0, compile=False)
    ev = rep["parameter_evolution"]
    assert rep["failed_update_times_s"] == pytest.approx([1.0, 1.5, 2.5]) and rep["failed_updates"] == 3
    for tf in (1.0, 1.5, 2.5):
        i = ev["t"].index(pytest.approx(tf))
        assert ev["failed"][i] and ev["predicted_cost"][i] is None
        assert all(ev[n][i] == ev[n][i - 1] for n in rep["tuned"])       # the last parameters kept
    assert not ev["failed"][1] and not ev["failed"][-1]
    assert len(ser["cascade"]["t"]) == 400 and np.all(np.isfinite(ser["cascade"]["u"]))   # never stopped


def test_cli_default_is_the_boat_with_its_propeller_limits(tmp_path):
    """Without --unlimited or --constrained the run clips at the propeller limits of the model
    (f_max, T_max): the applied inputs of both controllers stay within them and reach them; with
    --unlimited the cascade's demanded forces exceed them (the unclipped Chapter 3 loop)."""
    import json

    reps = {}
    for flag in ([], ["--unlimited"]):
        js = tmp_path / f"r{len(flag)}.json"
        code = main(["simulate", "usv-cascade", "--target", "line", "--horizon", "0.5", "--duration", "1.5",
                     "--vm", *flag, "--json", str(js), "--quiet"])
        assert code in (0, 1)
        reps[bool(flag)] = json.loads(js.read_text())
    lim = reps[False]["input_limits"]
    assert reps[False]["saturate"] is True and reps[True]["saturate"] is False
    for who in ("cascade", "fixed_gain_smc"):
        peak = reps[False][who]["max_abs_input"]
        assert all(p <= l * (1 + 1e-6) for p, l in zip(peak, lim)), (who, peak, lim)
    assert max(p / l for p, l in zip(reps[False]["cascade"]["max_abs_input"], lim)) > 0.99
    assert max(p / l for p, l in zip(reps[True]["cascade"]["max_abs_input"], lim)) > 1.5
