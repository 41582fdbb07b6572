"""Closed-loop USV simulations on the generated laws (Chapter 3)."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from nhgen.errors import SimulationError
from nhgen.sim.loop import reach_time
from nhgen.sim.scenarios.usv import run_setpoint, run_track


@pytest.fixture(scope="module")
def case1_linear():
    return run_setpoint(1, drag="linear", duration=12.0, progress=False)


def test_case1_reaches_setpoint_and_tau1(case1_linear):
    setup, ctl, plant, res, rep = case1_linear
    assert rep["final_position_error"] < 1e-3
    assert rep["final_heading_error_deg"] < 0.1
    # (3.26) keeps its z5 down to z5_switch: s3, s4 settle (tau2), the surge mode only finishes s2
    assert 4.0 < rep["tau2"] < 7.0
    # the surge force is bounded inside the law (f_lim): the 1/z5 of (3.26) no longer spikes
    assert rep["peak_force"] <= 5.0 + 1e-9
    assert rep["retrigger_times"] == []
    # tau1 from (3.21): |s1(0)|^(1-g)/(beta1 (1-g)) = 2 sqrt(pi/2); to the band 1e-3: minus 2 sqrt(1e-3)
    assert rep["tau1_analytic"] == pytest.approx(2 * math.sqrt(math.pi / 2), rel=1e-9)
    assert rep["tau1"] == pytest.approx(2 * (math.sqrt(math.pi / 2) - math.sqrt(1e-3)), abs=0.03)


@pytest.mark.parametrize("rate,tol", [(100.0, 0.05), (1000.0, 0.006)])
def test_s1_obeys_its_reaching_law(rate, tol):
    """s1dot = -beta1 sgn(s1)|s1|^gamma1 (3.22), by finite differences of the simulated s1.

    The residual is the zero-order hold of the physical yaw moment (the PFL
    input u1 drifts within a sample as vx vy and omega change): it shrinks
    with the sample period."""
    _, _, _, res, _ = run_setpoint(1, drag="linear", duration=2.2, rate=rate, progress=False)
    t, s1 = res.t, res.info["s1"]
    k = (t > 0.1) & (t < 2.0)
    ds = np.gradient(s1, t)[k]
    law = -1.0 * np.sign(s1[k]) * np.abs(s1[k]) ** 0.5
    assert np.max(np.abs(ds - law)) < tol * np.max(np.abs(law))


def test_s3_s4_pair_obeys_its_reaching_law(case1_linear):
    """s4 = ds3/dt and ds4/dt = w(s3, s4) (3.26) while the main surge law is active."""
    _, _, _, res, _ = case1_linear
    t, s3, s4, mode = res.t, res.info["s3"], res.info["s4"], res.info["mode"]
    ds3 = np.gradient(s3, t)
    k = (t > 1.0) & (t < 3.0) & (mode > 0.5)
    assert k.sum() > 50
    assert np.max(np.abs(ds3[k] - s4[k])) < 0.05 * np.max(np.abs(s4[k])) + 1e-3
    g, a, Ts = 0.5, 0.5 / 1.5, 0.01          # thesis gains, 100 Hz
    phi = s3 + np.sign(s4) * np.abs(s4) ** (2 - g) / (2 - g)

    def capped(q, p, c):  # sgn(q)|q|^p where |q|^(1-p) >= c, the line q/c below (slope cap at the sample time)
        return np.sign(q) * np.abs(q) ** p * np.minimum(np.abs(q) ** (1 - p) / c, 1.0)

    rho = np.abs(s4) ** (1 - g)
    w = -2.0 * capped(phi, a, 2.0 * Ts * (16 * Ts + 2 * rho)) - 1.1 * capped(s4, g, 2 * 1.1 * Ts)
    ds4 = np.gradient(s4, t)
    kk = k & (np.abs(s4) > 0.05)
    # a percentile bound over the samples, not a median: a systematic deviation on a quarter of them fails
    assert np.percentile(np.abs(ds4[kk] - w[kk]), 75) < 0.1 * np.max(np.abs(w[kk]))


def test_equal_headings_hybrid_start():
    """z1 = z5 = 0 at rest: the supervisor perturbs the heading first, then reaches the setpoint."""
    _, ctl, _, res, rep = run_setpoint(start=(0.5, 0.5, math.pi / 2), setpoint=(0.5, 1.5, math.pi / 2),
                                       drag="linear", duration=15.0, progress=False)
    assert ctl.switch_time is not None and ctl.switch_time > 0
    assert rep["final_position_error"] < 0.03
    assert rep["final_heading_error_deg"] < 1.0
    assert np.all(np.isfinite(res.u))


@pytest.fixture(scope="module", params=["line", "circle"])
def track_run(request):
    return request.param, run_track(request.param, duration=25.0, progress=False)


def test_track_converges(track_run):
    """Line and circle (Figs. 3.11, 3.12) on the full power-law plant, unsaturated."""
    target, (ctl, _, res, rep) = track_run
    assert rep["converged"]
    assert rep["convergence_time"] < 8.0
    assert rep["rms_position_error"] < 0.005                 # after entering the 2 cm band
    assert rep["rms_position_error_last_half"] < 1e-4       # the reference (2.12) at the vessel: no offset
    assert rep["final_position_error"] < 1e-4
    # integrals started on the surfaces: no surge overshoot, b = m22 vrx - m11 vx stays away from 0 (3.50)
    assert rep["guard_samples"] == 0 and rep["min_abs_b"] > 0.05
    assert rep["peak_force"] < 1.18                          # inside the experiment's f_max
    assert np.all(np.isfinite(res.u))


def test_track_zero_integrals_guarded_not_stopped():
    """With I1(0) = I2(0) = 0 the surge speed overshoots and b crosses its singular set:
    the guarded law keeps running and the report counts the guarded samples; with
    stop_on_singular it stops with a clear report."""
    _, _, res, rep = run_track("line", duration=12.0, start_on_surface=False, progress=False)
    assert rep["guard_samples"] > 0 and rep["b_near_zero"]
    # the first guarded sample is a sample where |b| < eps_b (3.50)
    i = int(np.argmin(np.abs(res.t - rep["first_guard"]["t"])))
    assert abs(res.info["b"][i]) < rep["eps_b"]
    assert np.all(np.abs(res.info["b"][:i]) >= rep["eps_b"])
    assert np.all(np.isfinite(res.x))
    with pytest.raises(SimulationError, match="singular set b"):
        run_track("line", duration=5.0, start_on_surface=False, stop_on_singular=True, progress=False)


def test_track_pose_measurement_saturated():
    """--measure pose: velocities by filtered differences of noisy poses, propeller limits on."""
    _, plant, _, rep = run_track("line", duration=20.0, measure="pose", velocity_filter=0.2, saturate=True,
                                 progress=False)
    assert rep["converged"]
    assert rep["rms_position_error_last_half"] < 0.005
    assert rep["peak_force"] <= plant.f_max + 1e-12 and rep["peak_moment"] <= plant.T_max + 1e-12


def test_track_model_mismatch():
    """--mismatch: plant parameters drawn within the Table 3.2 bounds, law on the nominal ones."""
    _, plant, _, rep = run_track("circle", duration=20.0, mismatch=3, progress=False)
    assert rep["converged"]
    assert rep["rms_position_error_last_half"] < 1e-3
    assert rep["guard_samples"] == 0


def test_setpoint_saturated_converges():
    """--saturate, case 2 (f_max 1.8 N, T_max 0.06 N m), linear plant: approach leg(s),
    then (3.26) with the saturated gains, to the setpoint."""
    _, ctl, plant, res, rep = run_setpoint(2, drag="linear", saturate=True, progress=False)
    assert rep["final_position_error"] < 1e-3
    assert rep["final_heading_error_deg"] < 0.1
    assert math.isfinite(rep["tau2"])
    assert rep["peak_force"] <= 1.8 + 1e-9 and rep["peak_moment"] <= 0.06 + 1e-9
    assert ctl.approach_time is not None


def test_setpoint_model_mismatch():
    """--mismatch: plant parameters within the Table 3.2 bounds, law on the nominal ones."""
    _, _, _, _, rep = run_setpoint(1, drag="linear", mismatch=2, duration=12.0, progress=False)
    assert rep["final_position_error"] < 1e-3
    assert rep["final_heading_error_deg"] < 0.1


def test_setpoint_pose_measurement_bounded():
    """--measure pose: velocities from filtered differences of noisy poses.  The outcome is
    bounded, not exact; the dwell time of the hybrid law keeps omega noise near z5_switch
    from chattering between the two surge solves (docs/usv.md)."""
    _, _, _, res, rep = run_setpoint(1, drag="linear", measure="pose", progress=False)
    assert np.all(np.isfinite(res.x))
    assert rep["final_position_error"] < 0.03
    assert rep["final_heading_error_deg"] < 1.0
    assert rep["peak_force"] <= 5.0 + 1e-9


_MAIN = "import sys; from nhgen.cli import main; sys.exit(main())"


def _cli(*args):
    return subprocess.run([sys.executable, "-c", _MAIN, *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args,needle", [
    (["usv-setpoint", "--case", "3"], "--case"),
    (["usv-setpoint", "--case", "1", "--gain", "gamma1=1.5"], "gamma1 = 1.5 is outside its admissible interval (0, 1)"),
    (["usv-setpoint", "--case", "1", "--gain", "lam=-1"], "lam"),
    (["usv-setpoint", "--gain", "bogus=1"], "gains: T_lim, Ts, beta1"),      # lists the valid names
    (["usv-setpoint", "--start", "0,0,0", "--setpoint", "9,9,0"], "unreachable"),
    (["usv-setpoint", "--start", "0,0,0", "--setpoint", "nan,1,0"], "finite"),
    (["usv-track", "--target", "square"], "unknown target"),
    (["usv-track", "--gain", "Phi1=0"], "Phi1"),
    (["usv-setpoint", "--case", "1", "--plot", "out.bmp"], "plot format"),
    (["usv-setpoint", "--case", "1", "--pose-noise=-1,0"], "--pose-noise"),
    (["usv-setpoint", "--case", "1", "--pose-noise", "1,2,3"], "--pose-noise"),
    (["usv-setpoint", "--case", "1", "--pose-noise", "nan,0"], "--pose-noise"),
    (["usv-setpoint", "--case", "1", "--velocity-filter", "nan"], "--velocity-filter"),
    (["usv-setpoint", "--case", "1", "--velocity-filter=-1"], "--velocity-filter"),
    (["usv-setpoint", "--case", "1", "--mismatch", "-1"], "--mismatch"),
    (["usv-setpoint", "--case", "1", "--noise-seed", "-1"], "--noise-seed"),
    (["usv-setpoint", "--case", "1", "--duration", "0.001"], "--duration"),
    (["usv-track", "--speed", "50"], "unreachable"),
    (["usv-track", "--target", "circle", "--radius", "1e9"], "leaves the workspace"),
    (["usv-track", "--target", "circle", "--radius", "1e-6"], "turn rate"),
    (["usv-setpoint", "--duration", "1e9"], "control steps"),
    (["usv-setpoint", "--rate", "1e9"], "above the limit"),
    (["usv-track", "--duration", "1e7"], "control steps"),
])
def test_bad_input_one_line_exit_2(args, needle, tmp_path, capsys):
    from nhgen.cli import main
    out = tmp_path / "r.json"
    try:
        code = main(["simulate", *args, "--json", str(out)])
    except SystemExit as exc:          # argparse's own errors (type=, choices=)
        code = exc.code
    err = capsys.readouterr().err
    assert not out.exists()
    assert code == 2, err
    assert needle in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_cli_json(tmp_path):
    out = tmp_path / "c2.json"
    r = _cli("simulate", "usv-setpoint", "--case", "2", "--drag", "linear", "--duration", "12", "--quiet",
             "--json", str(out), "--plot", str(tmp_path / "c2.png"))
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    for key in ("tau1", "tau2", "final_position_error", "final_heading_error_deg", "peak_force", "peak_moment"):
        assert key in rep
    assert rep["final_position_error"] < 0.005 and rep["converged"]
    assert (tmp_path / "c2.png").stat().st_size > 1000


def test_nonfinite_law_output_stops_with_report():
    """A NaN measurement makes the generated law return status 2: the run stops naming the law."""
    def nan_measure(t, x):
        y = x.copy()
        if t > 0.5:
            y[5] = math.nan
        return y
    import nhgen.sim.controllers.usv as S
    from nhgen.sim.loop import run_zoh
    from nhgen.sim.plants.usv import UsvPlant, STATE_NAMES
    plant = UsvPlant(drag="linear")
    ctl = S.SetpointController((0.47, 0.28, 0.0), (2.0, 2.0, math.pi / 2))
    with pytest.raises(SimulationError, match=r"status 2.*t = 0\.5"):
        run_zoh(plant.rhs, ctl, np.array([0.47, 0.28, 0.0, 0, 0, 0]), 1.0, 0.01, measure=nan_measure,
                state_names=STATE_NAMES, progress=False)
    jet = S.TargetJet(*S.target_expressions("line", 0.2))
    tc = S.TrackingController(jet, 0.01)
    with pytest.raises(SimulationError, match="tracking_law.*status 2"):
        run_zoh(plant.rhs, tc, np.array([0.4, 0.5, 0.5, 0, 0, 0]), 1.0, 0.01, measure=nan_measure,
                state_names=STATE_NAMES, progress=False)


def test_reach_time_helper():
    t = np.linspace(0, 1, 11)
    assert reach_time(t, np.r_[np.ones(5), np.zeros(6)], 0.5) == pytest.approx(0.5)


def test_setpoint_default_plant_is_the_law_model():
    """usv-setpoint defaults to linear drag, the PFL form (3.9)-(3.17) its law is derived on; the
    help of each scenario states its own default; --case defaults to 1; --law is gone."""
    import argparse
    from nhgen.sim.scenarios.usv import register_scenarios, setpoint_setup
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    register_scenarios(sub)
    a = p.parse_args(["usv-setpoint"])
    assert a.drag == "linear" and not hasattr(a, "law")
    assert setpoint_setup(a.case).label == "usv-setpoint case 1"
    assert p.parse_args(["usv-track"]).drag == "power"
    helps = {name: sp.format_help() for name, sp in sub.choices.items()}
    assert "default linear: the PFL form" in " ".join(helps["usv-setpoint"].split())
    assert "default power: the full plant" in " ".join(helps["usv-track"].split())
    assert "(default 1" in helps["usv-setpoint"]
    with pytest.raises(SystemExit):
        p.parse_args(["usv-setpoint", "--law", "power"])


# ----------------------------------------------------------------------------- tracking surfaces (3.38), (3.52)
_LAYERS = {"s1": ("Phi1", "eta1", "k1", "m11"), "s2": ("Phi2", "eta2", "k2", "m22*m33")}


def _scale(ctl, text):
    P = ctl.bundle.params()            # the law's nominal model parameters (manifest)
    return P["m11"] if text == "m11" else P["m22"] * P["m33"]


def _check_boundary_layer(ctl, res, name, margin=1.1):
    """Once |s| <= Phi it stays inside margin * Phi for the rest of the run (the reaching
    condition s sdot <= -eta |s| outside the layer, (3.41), (3.54)).  The margin covers the
    zero-order hold: the input of a sample is computed at its start."""
    Phi = ctl.ctl.gains[_LAYERS[name][0]].value
    a = np.abs(res.info[name])
    inside = np.flatnonzero(a <= Phi)
    assert inside.size, f"{name} never enters its boundary layer"
    assert np.max(a[inside[0]:]) <= margin * Phi
    return inside[0]


def test_tracking_surfaces_stay_in_their_layers(track_run):
    """Started on the surfaces (s1 = s2 = 0 at t = 0), both stay in their boundary layers."""
    _, (ctl, _, res, _) = track_run
    for name in ("s1", "s2"):
        assert _check_boundary_layer(ctl, res, name) == 0


@pytest.mark.parametrize("name,psi_deg", [("s1", 30.0), ("s2", 90.0)])
def test_tracking_surfaces_obey_their_reaching_laws(name, psi_deg):
    """Outside the layer, scale * sdot = -k sat(s/Phi) ((3.38) with scale m11, (3.52) with m22 m33),
    and k = beta (H + scale eta) + (beta - 1)|h| >= scale eta (3.42), (3.55), so d|s|/dt <= -eta on the
    nominal plant.  Zero initial integrals and a start on the target (speed 0.1 m/s) put s1 (heading
    along the line) or s2 (heading across it) outside its layer; b stays clear of its guard.

    ZOH tolerance: the input is held over a sample and the integrals are integrated by forward
    Euler in the controller, so the per-sample rate differs from the continuous one by O(dt).  At
    100 Hz the measured difference from -k/scale is at most 0.9e-3 (s1, first samples: 1.7 % of
    eta1) and 4.9e-3 (s2: 4.8 % of k2/scale).  The tolerances are 5 % of eta for the rate bound and
    10 % of k/scale for the law itself; the law's own margin over eta is only 1-2 % for s1, so a
    reaching rate of eta/scale, or a k without the scale * eta term, fails."""
    ctl, _, res, rep = run_track("line", speed=0.1, start=(0.5, 0.6, math.radians(psi_deg)), duration=6.0,
                                 start_on_surface=False, progress=False)
    assert rep["guard_samples"] == 0
    Phi_name, eta_name, k_name, scale_text = _LAYERS[name]
    Phi, eta = ctl.ctl.gains[Phi_name].value, ctl.ctl.gains[eta_name].value
    scale = _scale(ctl.ctl, scale_text)
    t, s = res.t, res.info[name]
    a = np.abs(s)
    out = (a[:-1] > Phi) & (a[1:] > Phi)                       # both ends of the sample outside the layer
    # at rest on the target, s1(0) = e_vx = -0.1 m/s = -2 Phi1 exactly (heading along the line)
    assert abs(s[0]) >= 2 * Phi - 1e-12 and out.sum() > 50
    rate = np.diff(a) / np.diff(t)
    assert np.max(rate[out]) <= -eta + 0.05 * eta              # reaching condition (3.41), (3.54)
    k = res.info[k_name][:-1][out]
    assert np.max(np.abs(np.diff(s)[out] / np.diff(t)[out] + np.sign(s[:-1][out]) * k / scale)) <= 0.1 * np.min(k / scale)
    enter = _check_boundary_layer(ctl, res, name)
    assert t[enter] < 4.0                                       # entered, and the rest of the run is checked


# ----------------------------------------------------------------------------- (3.26): finite-time argument
def _ft2_field():
    """The (s3, s4) closed loop of (3.26), default form and the file's gains, from the derivation API."""
    import sympy as sp
    from nhgen.symbolic.smc import finite_time_2, load_controller
    ctl = load_controller("usv_setpoint")
    r = next(r for r in ctl.reaching if r.surface == "s3")
    G = {k: ctl.gains[k].value for k in ("beta2", "beta3", "gamma2")}
    s3, s4 = sp.symbols("s3 s4", real=True)
    w = finite_time_2(r.args["form"], s3, s4, G["beta2"], G["beta3"], G["gamma2"])
    w = w.replace(lambda e: e.func.__name__ == "spow", lambda e: sp.sign(e.args[0]) * sp.Abs(e.args[0]) ** e.args[1])
    fw = sp.lambdify((s3, s4), w, "math")
    return (lambda t, s: [s[1], fw(s[0], s[1])]), G["gamma2"]


def _homogeneous_norm(s, g):
    return abs(s[0]) ** (1 / (2 - g)) + abs(s[1])


@pytest.mark.slow
def test_3_26_finite_time_from_the_unit_sphere(case1_linear):
    """Bhat & Bernstein (2005, Th. 7.1): homogeneous of negative degree g - 1 (test_smc) and
    asymptotically stable implies finite-time stable.  Every sampled point of the homogeneous unit
    sphere |s3|^(1/(2-g)) + |s4| = 1 enters the sphere of radius 1/2 within T_half; by the scaling
    s(t) -> (l^(2-g) s3, l s4)(l^(g-1) t), from norm r the radius r/2 is reached within
    T_half r^(1-g), and the geometric series bounds the settling time by
    T_half r^(1-g) / (1 - 2^-(1-g)).  The bound is checked against case 1's (s3, s4) at t = 0."""
    from scipy.integrate import solve_ivp
    field, g = _ft2_field()

    def reach(s0, radius, t_max=60.0):
        ev = lambda t, s: _homogeneous_norm(s, g) - radius          # noqa: E731
        ev.terminal, ev.direction = True, -1
        sol = solve_ivp(field, (0.0, t_max), s0, events=ev, method="DOP853", rtol=1e-10, atol=1e-13)
        return sol.t_events[0][0] if sol.t_events[0].size else math.inf

    M = 200
    times = []
    for k in range(M):                                   # the sphere's perimeter in (sgn(s3)|s3|^(1/(2-g)), s4)
        q, r = divmod(4.0 * k / M, 1.0)
        a, c = ((r, 1 - r), (1 - r, -r), (-r, -(1 - r)), (-(1 - r), r))[int(q)]
        s0 = [math.copysign(abs(a) ** (2 - g), a), c]
        assert _homogeneous_norm(s0, g) == pytest.approx(1.0, abs=1e-12)
        times.append(reach(s0, 0.5))
    T_half = max(times)
    assert math.isfinite(T_half) and T_half < 2.0                 # measured 1.714 s (docs/usv.md)
    _, _, _, res, _ = case1_linear
    s0 = [res.info["s3"][0], res.info["s4"][0]]                   # s3 = dr z3 = -9.32, s4 = -mr z5 s2 = 0 at rest
    r0 = _homogeneous_norm(s0, g)
    bound = T_half * r0 ** (1 - g) / (1 - 2 ** -(1 - g))
    eps = 1e-6 * r0                                               # reach eps, plus the bound of the rest from eps
    t_reach = reach(s0, eps) + T_half * eps ** (1 - g) / (1 - 2 ** -(1 - g))
    assert t_reach <= bound                                      # measured 5.84 s against 12.3 s
    assert t_reach > 0.3 * bound                                  # the bound is not vacuous
