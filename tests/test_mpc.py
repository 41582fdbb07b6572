"""NMPC (nhgen.mpc, thesis Chapter 4): prediction against the plant, constraints on every applied
input, the fallback path, RTI against IPOPT, and one-line errors for bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nhgen.errors import ArgumentError
from nhgen.model import load_model
from nhgen.mpc import IpoptSolver, Ocp, RtiSolver, load_vehicle
from nhgen.mpc.reference import SetpointReference, feedback_guess
from nhgen.mpc.scenarios import run_mpc
from nhgen.mpc.solvers import SolveResult
from nhgen.sim.plants.usv import UsvPlant
from nhgen.sim.scenarios.usv import CASES


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("usv")


@pytest.fixture(scope="module")
def problem(vehicle):
    """Setpoint case 1 from rest: the OCP, its parameters and the feasible first guess."""
    ocp = Ocp(vehicle, 20, 0.1)
    c = CASES["1"]
    x0 = np.array([*c["start"], 0.0, 0.0, 0.0])
    ref = SetpointReference(ocp, c["setpoint"])
    xref, uref = ref(0.0, x0)
    p = ocp.params(x0, xref, uref, np.zeros(2))
    return ocp, p, x0, feedback_guess(ocp, ref, 0.0, x0)


def test_limits_come_from_the_model(vehicle):
    m = load_model("usv")
    assert vehicle.u_upper.tolist() == [m.limits["f_max"].value, m.limits["T_max"].value]
    assert vehicle.u_lower.tolist() == [-m.limits["f_max"].value, -m.limits["T_max"].value]
    assert vehicle.state_names == tuple(s.name for s in m.states)
    veh = load_vehicle("usv", "thrust-table")
    B = m.parameters["B"].value
    # (3.29): f1 = f/2 - T/B, f2 = f/2 + T/B, linear in (f, T)
    np.testing.assert_allclose(veh.G, [[0.5, -1.0 / B], [0.5, 1.0 / B]], rtol=1e-12)
    thrust = m.actuators["thrust_table"]["thrust"]
    assert veh.g_lower[0] == min(thrust) and veh.g_upper[0] == min(max(thrust), m.limits["f_prop_max"].value)


def test_first_guess_is_feasible(problem):
    ocp, p, x0, w0 = problem
    assert ocp.violation(w0, p) < 1e-12          # a rollout through F with inputs inside the box


def test_prediction_matches_plant_over_one_horizon(problem):
    """The IPOPT plan's inputs, applied with zero-order hold to the plant (generated numpy rhs,
    adaptive RK45 at tight tolerance), reproduce the predicted states of the RK4 shooting nodes."""
    ocp, p, x0, w0 = problem
    res = IpoptSolver(ocp).solve(w0, p)
    assert res.success, res.status
    X, U = ocp.states(res.w), ocp.interval_inputs(res.w)
    plant = UsvPlant()
    x = x0.copy()
    dev = 0.0
    for k in range(ocp.N):
        sol = solve_ivp(lambda t, xx: plant.rhs(t, xx, U[k]), (0.0, ocp.dt), x, rtol=1e-10, atol=1e-12)
        x = sol.y[:, -1]
        dev = max(dev, float(np.max(np.abs(x - X[k + 1]))))
    travelled = float(np.hypot(*(X[-1, :2] - X[0, :2])))
    assert travelled > 0.3                        # the plan moves: the comparison is not at rest
    assert dev < 2e-4, dev                        # RK4 at dt = 0.1 s over 2 s


def test_rti_converges_to_ipopt(problem):
    ocp, p, x0, w0 = problem
    ref = IpoptSolver(ocp).solve(w0, p)
    assert ref.success, ref.status
    w, iters = RtiSolver(ocp, "osqp").converge(w0, p)
    assert iters < 200
    assert ocp.violation(w, p) < 1e-8
    assert float(np.max(np.abs(w - ref.w))) < 1e-5
    J, Jref = float(ocp.cost_fn(w, p)), float(ocp.cost_fn(ref.w, p))
    assert abs(J - Jref) <= 1e-7 * Jref
    # an active-set QP solver gives the same SQP solution
    w2, _ = RtiSolver(ocp, "qpoases").converge(w0, p)
    assert float(np.max(np.abs(w2 - ref.w))) < 1e-5


def test_constraints_hold_on_every_applied_input():
    """Setpoint case 2 (f_max = 1.8 N) with an unsaturated plant: every applied input lies inside the
    NMPC's input set, and the bounds are active (the check is not vacuous)."""
    ctl, plant, res, rep = run_mpc("setpoint", "2", duration=3.0, saturate=False, progress=False)
    v = ctl.ocp.vehicle
    assert v.u_upper[0] == 1.8
    assert np.all(res.u >= v.u_lower) and np.all(res.u <= v.u_upper)
    assert np.any(np.isclose(np.abs(res.u), v.u_upper, rtol=0, atol=1e-9))
    assert rep["inputs_within_bounds"] and rep["failures"] == 0
    # per-propeller thrust table (3.29): f1, f2 within the table's range on every sample
    ctl, _, res, rep = run_mpc("setpoint", "1", duration=2.0, input_set="thrust-table", progress=False)
    v = ctl.ocp.vehicle
    forces = res.u @ v.G.T
    assert np.all(forces >= v.g_lower[0] - 1e-12) and np.all(forces <= v.g_upper[0] + 1e-12)
    assert np.any(np.isclose(forces, v.g_upper[0], atol=1e-6) | np.isclose(forces, v.g_lower[0], atol=1e-6))


def test_fallback_path():
    """Injected failures: at the first solve there is no plan, so the safe input; later the shifted
    previous plan; a 'successful' solve returning NaN is caught too.  Every failure is logged and no
    NaN reaches the plant."""
    def hook(ctl):
        ctl.fail_next = {0, 5}
        ctl.record_plans = True
        orig = ctl.solver.solve

        def solve(w, p, _n=[0]):
            _n[0] += 1
            r = orig(w, p)
            if _n[0] == 9:                        # the 9th solve "succeeds" with NaN
                return SolveResult(np.full_like(r.w, np.nan), True, "nan injected", 1, r.time)
            return r
        ctl.solver.solve = solve

    ctl, _, res, rep = run_mpc("setpoint", "1", duration=1.5, progress=False, controller_hook=hook)
    assert np.all(np.isfinite(res.u))
    f = ctl.failures
    assert [round(e["t"], 6) for e in f] == [0.0, 0.5, 0.8]
    assert f[0]["fallback"] == "safe input" and np.all(res.u[0] == 0.0)
    assert f[1]["fallback"] == "shifted previous solution"
    # the input applied at t = 0.5 is the plan made at t = 0.4 for its second interval
    t_plan, _, U_prev = [pl for pl in ctl.plans if abs(pl[0] - 0.4) < 1e-9][0]
    np.testing.assert_allclose(res.u[5], np.clip(U_prev[1], ctl.ocp.vehicle.u_lower, ctl.ocp.vehicle.u_upper))
    assert "not finite" in f[2]["status"] and f[2]["fallback"] == "shifted previous solution"
    assert "x=" in f[0]["state"] and rep["failures"] == 3
    assert res.info["fallback"][0] == 2.0 and res.info["fallback"][5] == 1.0


def test_shift_is_dynamically_consistent(problem):
    ocp, p, x0, w0 = problem
    ws = ocp.shift(w0)
    X, U = ocp.states(ws), ocp.interval_inputs(ws)
    np.testing.assert_allclose(X[:-1], ocp.states(w0)[1:])
    np.testing.assert_allclose(X[-1], np.asarray(ocp.F(X[-2], U[-1])).ravel(), rtol=1e-12)


@pytest.mark.parametrize("argv, needle", [
    (["--horizon", "0"], "--horizon"),
    (["--dt", "0.15", "--rate", "10"], "not a whole multiple of the control period"),
    (["--weight", "q_x=-1"], "weights must be finite and >= 0"),
    (["--weight", "r_f=nan"], "weights must be finite and >= 0"),
    (["--weight", "q_z=1"], "unknown weight"),
    (["--state-bound", "vx=1,0"], "infeasible bound set"),
    (["--solver", "sqp"], "unknown solver"),
    (["--blocks", "1,2"], "sum to 3"),
    (["--case", "3"], "unknown case"),
])
def test_bad_input_is_one_line_exit_2(argv, needle, capsys):
    from nhgen.cli import main
    try:
        code = main(["simulate", "usv-mpc", "--target", "setpoint", "--case", "1", *argv, "--duration", "1"])
    except SystemExit as exc:          # argparse type errors
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("nhgen: error:") and needle in err[0], err


def test_api_errors_name_the_argument(vehicle):
    with pytest.raises(ArgumentError, match="--horizon"):
        Ocp(vehicle, 0, 0.1)
    with pytest.raises(ArgumentError, match="--dt"):
        Ocp(vehicle, 10, math.inf)
    with pytest.raises(ArgumentError, match="infeasible"):
        Ocp(vehicle, 10, 0.1, state_bounds={"vx": (0.5, 0.1)})
