"""The generated EKFs (diffdrive/ekf, usv/ekf): Jacobians, filterpy as an oracle, NEES/NIS,
the delayed-camera buffer, bad input, C against the float32 mirror, and robot-ekf."""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from scipy.stats import chi2

from nhgen.errors import ArgumentError, ModelError
from nhgen.estimate.filter import DelayedEKF
from nhgen.model.estimator import load_estimator
from nhgen.runtime import load_bundle

MODELS = ("diffdrive", "usv")


def _fns(model, backend="numpy"):
    b = load_bundle(model, "ekf", backend)
    return b, b.function("ekf_predict").impl, b.function("ekf_camera_update").impl, b.function("ekf_jacobians").impl


def _point(model, rng):
    """A state and an input inside the model's ranges (the vessel moving forward)."""
    if model == "diffdrive":
        return rng.uniform([-1, -1, -3], [1, 1, 3]), rng.uniform(-0.2, 0.2, 2)
    return (rng.uniform([-1, -1, -3, 0.05, -0.1, -0.8], [1, 1, 3, 0.5, 0.1, 0.8]),
            rng.uniform([-1.0, -0.05], [1.0, 0.05]))


def _cov(n, rng):
    A = rng.normal(size=(n, n)) * 0.01
    return A @ A.T + 1e-4 * np.eye(n)


def _tri(P):
    return tuple(P[np.triu_indices(P.shape[0])])


def _mat(v, n):
    P = np.empty((n, n))
    P[np.triu_indices(n)] = v
    P.T[np.triu_indices(n)] = v
    return P


@pytest.mark.parametrize("model", MODELS)
def test_jacobians_against_central_differences(model):
    b, pred, _, jac = _fns(model)
    p = b.param_vector()
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, u = _point(model, rng)
        n, m = x.size, u.size
        F, G, st = jac(tuple(x), tuple(u), p)
        assert st == 0
        P0 = _tri(np.eye(n))

        def f(xx, uu):
            return np.array(pred(tuple(xx), P0, tuple(uu), p)[0])

        h = 1e-6
        Fn = np.column_stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(n)])
        Gn = np.column_stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(m)])
        np.testing.assert_allclose(np.reshape(F, (n, n)), Fn, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(np.reshape(G, (n, m)), Gn, rtol=1e-6, atol=1e-8)


def _noise_Q(model, b, x, u, G):
    """The process noise the estimator file declares, built independently of the generated code."""
    pr = b.params()
    n = x.size
    if model == "diffdrive":
        var = np.diag([(pr["enc_slip"] * u[0]) ** 2 + pr["enc_sigma"] ** 2,
                       (pr["enc_slip"] * u[1]) ** 2 + pr["enc_sigma"] ** 2])
        return G @ var @ G.T
    names = b.data["estimator"]["states"]
    return np.diag([pr[f"q_{s}"] ** 2 * pr["dt"] for s in names]) + 0 * np.eye(n)


@pytest.mark.parametrize("model", MODELS)
def test_filter_matches_filterpy_over_a_trajectory(model):
    """filterpy's ExtendedKalmanFilter (Joseph-form update) with numerical Jacobians as the oracle."""
    from filterpy.kalman import ExtendedKalmanFilter
    b, pred, upd, _ = _fns(model)
    p = b.param_vector()
    pr = b.params()
    est = b.data["estimator"]
    names, meas = est["states"], est["measures"]
    n, mz = len(names), len(meas)
    idx = [names.index(s) for s in meas]
    ang = [i for i, s in enumerate(meas) if s in est["angles"]]
    R = np.diag([pr[f"cam_sigma_{s}"] ** 2 for s in meas])
    rng = np.random.default_rng(7)
    x, u = _point(model, rng)
    P = _cov(n, rng)
    kf = ExtendedKalmanFilter(dim_x=n, dim_z=mz, dim_u=len(u))
    kf.x, kf.P = x.reshape(n, 1).copy(), P.copy()

    def fx(xx, uu):
        return np.array(pred(tuple(xx), _tri(np.eye(n)), tuple(uu), p)[0])

    def residual(a, c):
        y = a - c
        for i in ang:
            y[i] = (y[i] + math.pi) % (2 * math.pi) - math.pi
        return y

    H = np.zeros((mz, n))
    H[range(mz), idx] = 1.0
    gx, gP = x.copy(), P.copy()
    for k in range(60):
        u = _point(model, rng)[1] * (0.3 if model == "diffdrive" else 1.0)
        # oracle predict: numerical Jacobians of the process function, filterpy's covariance step
        h = 1e-6
        xo = kf.x.ravel()
        kf.F = np.column_stack([(fx(xo + h * e, u) - fx(xo - h * e, u)) / (2 * h) for e in np.eye(n)])
        G = np.column_stack([(fx(xo, u + h * e) - fx(xo, u - h * e)) / (2 * h) for e in np.eye(len(u))])
        kf.Q = _noise_Q(model, b, xo, u, G)
        kf.x = fx(xo, u).reshape(n, 1)
        kf.P = kf.F @ kf.P @ kf.F.T + kf.Q
        xn, Pn, st = pred(tuple(gx), _tri(gP), tuple(u), p)
        assert st == 0
        gx, gP = np.array(xn), _mat(Pn, n)
        if k % 5 == 4:
            z = kf.x.ravel()[idx] + rng.normal(size=mz) * np.sqrt(np.diag(R))
            z[ang] += 2 * math.pi          # an unwrapped camera angle: the innovation must be wrapped
            kf.update(z.reshape(mz, 1), lambda xx: H, lambda xx: xx[idx], R=R, residual=residual)
            xs, Ps, nu, nis, st = upd(tuple(gx), _tri(gP), tuple(z), p)
            assert st == 0
            gx, gP = np.array(xs), _mat(Ps, n)
            y = kf.y.ravel()
            # the oracle's Jacobians are central differences (error ~1e-10): states agree to that level
            np.testing.assert_allclose(nu, y, rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(nis[0], float(y @ np.linalg.solve(kf.S, y)), rtol=1e-8)
        np.testing.assert_allclose(gx, kf.x.ravel(), rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(gP, kf.P, rtol=1e-6, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(gP) > 0)


def _monte_carlo(model, runs=25, steps=200, seed=11):
    """The filter on data drawn from its own noise model: NEES per step and NIS per frame."""
    b, pred, upd, jac = _fns(model)
    p, pr = b.param_vector(), b.params()
    est = b.data["estimator"]
    names, meas = est["states"], est["measures"]
    n = len(names)
    idx = [names.index(s) for s in meas]
    sig_z = np.array([pr[f"cam_sigma_{s}"] for s in meas])
    P0 = np.diag([est["initial_sigma"][s] ** 2 for s in names])
    rng = np.random.default_rng(seed)
    nees = np.zeros((runs, steps))
    nis = []
    every = est["camera_every"]
    for r in range(runs):
        xt = np.zeros(n) if model == "diffdrive" else np.array([0, 0, 0, 0.2, 0, 0.0])
        xe = xt + rng.normal(size=n) * np.sqrt(np.diag(P0))
        P = P0.copy()
        for k in range(steps):
            if model == "diffdrive":
                ut = np.array([0.06 + 0.02 * math.sin(0.05 * k + r), 0.05])
                sd = np.sqrt((pr["enc_slip"] * ut) ** 2 + pr["enc_sigma"] ** 2)
                xt = np.array(pred(tuple(xt), _tri(P0), tuple(ut), p)[0])
                um = ut + rng.normal(size=2) * sd            # the encoders see the increments with noise
            else:
                um = np.array([0.5 + 0.3 * math.sin(0.02 * k + r), 0.01 * math.cos(0.03 * k)])
                xt = np.array(pred(tuple(xt), _tri(P0), tuple(um), p)[0])
                xt = xt + rng.normal(size=n) * np.array([pr[f"q_{s}"] for s in names]) * math.sqrt(pr["dt"])
            xn, Pn, _ = pred(tuple(xe), _tri(P), tuple(um), p)
            xe, P = np.array(xn), _mat(Pn, n)
            if k % every == every - 1:
                z = xt[idx] + rng.normal(size=len(idx)) * sig_z
                xs, Ps, nu, s, _ = upd(tuple(xe), _tri(P), tuple(z), p)
                xe, P = np.array(xs), _mat(Ps, n)
                nis.append(s[0])
            e = xt - xe
            nees[r, k] = e @ np.linalg.solve(P, e)
    return nees, np.array(nis), n, len(idx), runs


@pytest.mark.parametrize("model", MODELS)
def test_nees_and_nis_inside_chi_square_bounds(model):
    nees, nis, n, m, runs = _monte_carlo(model)
    anees = nees.mean(axis=0)                    # average over the runs, per step
    lo, hi = chi2.ppf([0.005, 0.995], runs * n) / runs
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside >= 0.9, f"ANEES inside the 99% band on {inside:.0%} of the steps"
    lo, hi = chi2.ppf([0.005, 0.995], nis.size * m) / nis.size
    assert lo <= nis.mean() <= hi, f"mean NIS {nis.mean():.3f} outside [{lo:.3f}, {hi:.3f}]"


def test_overconfident_filter_fails_the_nees_check():
    """The NEES check can fail: the same data against a filter told the noise is 10x smaller."""
    b, pred, upd, _ = _fns("diffdrive")
    p = b.param_vector({"enc_slip": 0.002, "enc_sigma": 0.00015})
    pr = b.params()
    rng = np.random.default_rng(5)
    xt, xe, P = np.zeros(3), np.zeros(3), np.diag([1e-8] * 3)
    vals = []
    for k in range(300):
        ut = np.array([0.06, 0.05])
        sd = np.sqrt((pr["enc_slip"] * ut) ** 2 + pr["enc_sigma"] ** 2)
        xt = np.array(pred(tuple(xt), _tri(P), tuple(ut), p)[0])
        xn, Pn, _ = pred(tuple(xe), _tri(P), tuple(ut + rng.normal(size=2) * sd), p)
        xe, P = np.array(xn), _mat(Pn, 3)
        e = xt - xe
        vals.append(e @ np.linalg.solve(P, e))
    assert np.mean(vals) > chi2.ppf(0.995, 300 * 3) / 300


def test_delayed_frame_equals_the_on_time_filter():
    """Buffer and re-propagate: a frame delivered `latency` steps late gives the estimate of the filter
    that fused it on time (the generated functions called directly)."""
    b, pred, upd, _ = _fns("diffdrive")
    p = b.param_vector()
    ekf = DelayedEKF("diffdrive", [0.0, 0.0, 0.0])
    L = ekf.latency_steps
    assert L == 5
    rng = np.random.default_rng(2)
    us = rng.uniform(0.02, 0.08, size=(30, 2))
    x, P = np.zeros(3), ekf.P0.copy()
    z = (0.01, -0.004, 0.02)
    for k, u in enumerate(us):
        xn, Pn, _ = pred(tuple(x), _tri(P), tuple(u), p)
        x, P = np.array(xn), _mat(Pn, 3)
        if k == 10:
            xs, Ps, *_ = upd(tuple(x), _tri(P), z, p)
            x, P = np.array(xs), _mat(Ps, 3)
        ekf.predict(u)
        if k == 10 + L:
            assert ekf.camera(z) == "fused"       # exposed at step k - L = 10
    np.testing.assert_allclose(ekf.x, x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ekf.P, P, rtol=1e-13, atol=0)


def test_rejections_are_counted_and_never_fused():
    ekf = DelayedEKF("diffdrive", [0.0, 0.0, 0.0])
    for _ in range(20):
        ekf.predict((0.05, 0.05))
    x = ekf.x.copy()
    assert ekf.camera((math.nan, 0.0, 0.0)) == "nonfinite"
    assert ekf.camera((0.5, 0.5, 0.0)) == "gated"                 # 50 cm away: Mahalanobis gate
    assert ekf.camera((0.0, 0.0, 0.0), exposed=ekf.step_index - ekf.buffer_steps - 1) == "stale"
    np.testing.assert_array_equal(ekf.x, x)
    assert ekf.counts["nonfinite"] == ekf.counts["gated"] == ekf.counts["stale"] == 1
    assert ekf.counts["fused"] == 0
    ekf.predict((math.inf, 0.0), t=0.2)                           # a diverged step resets to the start
    assert ekf.counts["resets"] == 1 and ekf.reset_times == [0.2]
    np.testing.assert_array_equal(ekf.x, ekf.x0)
    np.testing.assert_array_equal(ekf.P, ekf.P0)


def _edit(tmp_path, model, old, new):
    src = load_estimator(model).path.read_text()
    assert old in src
    f = tmp_path / f"{model}.toml"
    f.write_text(src.replace(old, new))
    return f


@pytest.mark.parametrize("old, new, key", [
    ("latency = 0.05 ", "latency = 0.2 ", "camera.latency"),
    ("camera = 20 ", "camera = 30 ", "rates.camera"),
    ("sigma = { x = 0.003,", "sigma = { x = 0.0,", "camera.sigma.x"),
    ("theta = 0.03 }", "theta = -0.03 }", "initial.sigma.theta"),
    ("gate = 0.999", "gate = 1.5", "camera.gate"),
    ("latency = 0.05 ", "latency = 0.055 ", "camera.latency"),
    ("measures = [\"x\", \"y\", \"theta\"]", "measures = [\"x\", \"psi\"]", "camera.measures"),
    ("[initial]", "[initial]\nfoo = 1", "initial.foo"),
])
def test_bad_declarations_name_the_file_and_key(tmp_path, old, new, key):
    f = _edit(tmp_path, "diffdrive", old, new)
    with pytest.raises(ModelError) as exc:
        load_estimator(f)
    msg = str(exc.value)
    assert str(f) in msg and key in msg and "\n" not in msg


def test_shipped_declarations_load():
    d, u = load_estimator("diffdrive"), load_estimator("usv")
    assert (d.camera_every, d.latency_steps, d.buffer_steps) == (5, 5, 10)
    assert u.measures == ("x", "y", "psi") and u.process == "euler"
    assert d.gate_threshold == pytest.approx(chi2.ppf(0.999, 3))


def test_c_bit_exact_with_the_float32_mirror():
    if shutil.which("gcc") is None:
        pytest.skip("no host gcc")
    from nhgen.symbolic.estimation_laws import diffdrive_ekf
    from nhgen.verify.compare import verify_bundle
    rep = verify_bundle(diffdrive_ekf(), points=30, arm=False, host_c=True)
    for fname, per in rep.items():
        for backend, r in per.items():
            assert r.ok, (fname, backend)
        assert per["c_host_ctypes"].bit_mismatch == 0, fname
        assert per["c_host"].bit_mismatch == 0, fname


def test_robot_ekf_cli_reports_the_true_pose_first(tmp_path):
    from nhgen.cli import main
    out = tmp_path / "r.json"
    assert main(["simulate", "robot-ekf", "--duration", "6", "--quiet", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["true"]["max_error"] <= 0.01 and data["within_target"]
    assert data["filter"]["fused"] >= 100 and data["filter"]["resets"] == 0
    # the estimator's belief is reported, and it is not the truth
    assert data["belief"]["ekf"]["max_position_error_vs_true"] > 0
    assert main(["simulate", "robot-ekf", "--dropout", "1.5", "--json", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()
    assert main(["simulate", "robot-ekf", "--seed", "x"]) == 2


def test_high_slip_fused_run_beats_its_own_odometry(tmp_path):
    """High slip: the odometry of the same run drifts by decimetres while the fused pose stays within 5 cm."""
    from nhgen.cli import main
    out = tmp_path / "h.json"
    assert main(["simulate", "robot-ekf", "--slip", "high", "--duration", "8", "--quiet", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    b = data["belief"]
    assert data["true"]["max_error"] <= 0.05 and data["filter_slip"] == 0.2
    assert b["encoder"]["max_position_error_vs_true"] > 5 * b["ekf"]["max_position_error_vs_true"]
    from nhgen.model.settings import load_kanayama, load_trajectory
    from nhgen.estimate.robot import simulate_tracking
    with pytest.raises(ArgumentError):
        simulate_tracking(load_trajectory("tracking_demo"), load_kanayama(), feedback="gps", duration=1,
                          progress=False)


def test_usv_ekf_tracking_on_pose_only_meets_the_rms_target(tmp_path):
    """usv-ekf track line: velocities from the delayed 20 Hz pose; RMS after convergence <= 1 cm."""
    from nhgen.cli import main
    out = tmp_path / "u.json"
    assert main(["simulate", "usv-ekf", "--task", "track", "--target", "line", "--duration", "20", "--quiet",
                 "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["converged"] and d["rms_position_error"] <= 0.01 and d["guard_samples"] == 0
    r = d["rms_estimate_error_last_half"]
    assert r["vx"] < 0.01 and r["vy"] < 0.01 and r["omega"] < 0.03      # m/s, m/s, rad/s
    assert d["filter"]["fused"] == 20 * 20 and d["filter"]["resets"] == 0
    assert 2.0 < d["filter"]["mean_nis"] < 4.0                           # 3 expected for the pose
    assert isinstance(d["force_increment_sign_changes_last_half"], int)
    assert main(["simulate", "usv-ekf", "--seed", "-2"]) == 2


def test_robot_ekf_coordination_holds_two_centimetres_on_the_true_pose(tmp_path):
    from nhgen.cli import main
    out = tmp_path / "c.json"
    assert main(["simulate", "robot-ekf", "--task", "coordinate", "--duration", "12", "--quiet",
                 "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["converged"] and d["true"]["max_deviation_after_convergence"] <= 0.02
    assert len(d["robots"]) == 3 and d["min_inter_robot_distance_true"] > 0.3
    assert main(["simulate", "robot-ekf", "--task", "coordinate", "--trajectory", "tracking_demo"]) == 2


def test_robot_ekf_avoidance_keeps_a_positive_true_clearance(tmp_path):
    from nhgen.cli import main
    out = tmp_path / "a.json"
    assert main(["simulate", "robot-ekf", "--task", "avoid", "--quiet", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert len(d["true"]["min_clearance"]) == 2 and min(d["true"]["min_clearance"]) > 0.02
    assert d["time_to_target_reference"] is not None and d["true"]["final_distance_to_target"] < 0.02


def test_ekf_scenarios_run_without_sympy(tmp_path):
    """robot-ekf and usv-ekf run on the generated code through nhgen.runtime: SymPy is never imported."""
    import subprocess
    import sys
    code = ("import sys\nfrom nhgen.cli import main\n"
            "a = main(['simulate', 'robot-ekf', '--duration', '1', '--quiet'])\n"
            "b = main(['simulate', 'usv-ekf', '--task', 'track', '--duration', '1', '--quiet'])\n"
            "print(a, b, 'sympy' in sys.modules, 'filterpy' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1].split()[2:] == ["False", "False"]


def test_relock_after_a_run_of_gated_frames():
    """A filter that refuses every frame (it believes its own drift) restarts from the camera after
    `relock` gated frames in a row, at the frame's exposure step, with the initial covariance."""
    ekf = DelayedEKF("diffdrive", [0.0, 0.0, 0.0])
    n = int(ekf.settings["relock_frames"])
    assert n == 20
    for _ in range(ekf.latency_steps + 1):
        ekf.predict((0.0, 0.0))
    z = (0.5, -0.4, 1.0)
    for i in range(n - 1):
        assert ekf.camera(z) == "gated"
        ekf.predict((0.0, 0.0))
    assert ekf.camera(z) == "relocked"
    np.testing.assert_allclose(ekf.x, z, atol=1e-12)       # zero increments since the exposure
    assert ekf.counts["relocks"] == 1 and ekf.counts["gated"] == n
    assert ekf.camera(z) == "fused"                            # and it fuses again


def _check_figure(fig, scenario):
    """Units on every axis, every drawn line in its panel's legend, a title naming the scenario and a figure."""
    import re
    title = fig._suptitle.get_text() if fig._suptitle is not None else ""
    assert title.startswith(scenario) and re.search(r"\d", title), title
    for a in fig.axes:
        assert re.search(r"\([^)]+\)", a.get_xlabel()) and re.search(r"\([^)]+\)", a.get_ylabel()), a.get_title()
        legend = {t.get_text() for t in a.get_legend().get_texts()}
        for artist in [*a.lines, *a.patches]:
            assert artist.get_label() in legend, (a.get_title(), artist.get_label())


def test_figures_carry_units_legends_and_key_figures(tmp_path):
    import argparse
    from nhgen.estimate import cli
    base = dict(trajectory=None, slip="low", feedback="fused", seed="1", dropout="0", quiet=True)
    out, run_ = cli.run(argparse.Namespace(task="track", duration="3", **base))
    _check_figure(cli.plot(out, run_), "robot-ekf")
    out, runs = cli.run(argparse.Namespace(task="coordinate", duration="8", **base))
    _check_figure(cli.plot_coordination(out, runs), "robot-ekf coordinate")
    out, run_ = cli.run(argparse.Namespace(task="avoid", duration="3", **base))
    _check_figure(cli.plot_avoid(out, run_), "robot-ekf avoid")
    rep, res, loop = cli.run_usv(argparse.Namespace(task="track", case="1", target="line", drag="power", seed="0",
                                                    duration="3", quiet=True))
    _check_figure(cli.plot_usv(rep, res, loop), "usv-ekf track")
