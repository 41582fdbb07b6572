"""NMPC step time and closed-loop cost: our RTI and IPOPT against do-mpc, measured in the same run.

For each of the four experiments of Section 4.3 (setpoint cases 1 and 2, line and circle targets;
the propeller limits in the plant, nominal parameters) one closed-loop run per controller on the
same plant (:class:`nhgen.sim.usv.UsvPlant`), the same horizon (N = 20, dt = 0.1 s), the same
weights and the same input bounds:

* ``rti``   -- nhgen.mpc, one Gauss-Newton SQP step per sample (QP: OSQP by default);
* ``ipopt`` -- nhgen.mpc, the same NLP (RK4 multiple shooting) converged by IPOPT;
* ``dompc`` -- do-mpc (``pip install do-mpc``) with its default setup: orthogonal collocation
  (Radau, degree 2, one element per interval), IPOPT with MUMPS, its own warm start.  The model is
  the same generated CasADi ``rhs``; the objective is the same least-squares stage cost
  ``dt (e'Qe + (u-uref)'R(u-uref))`` (``lterm``), terminal cost (``mterm``) and input-change
  penalty (``set_rterm``); the reference enters as time-varying parameters.

Per controller: solve time per step (median, p99, max, first solve), closed-loop cost (the stage
cost without the rate term integrated along the run, :func:`nhgen.mpc.reference.closed_loop_figures`)
and the experiment's error figures.  Ratios: do-mpc median / RTI median, cost relative to IPOPT and
to do-mpc.  ``--qp-survey`` adds the RTI with every CasADi QP plugin on setpoint case 1 (the choice
of the default QP solver).  ``--fixed`` adds the RTI step on one fixed problem repeated (no plant in
between: the solver's own spread).  One JSON line per experiment; the machine is shared and noisy.

    .venv/bin/python bench/bench_mpc.py [--only setpoint1|setpoint2|line|circle] [--qp-survey] [--fixed]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings

import numpy as np

from nhgen.mpc.cli import _EXP_NAMES
from nhgen.mpc.reference import closed_loop_figures
from nhgen.mpc.scenarios import EXPERIMENTS, build_controller, experiment_label, experiment_setup, run_mpc
from nhgen.mpc.solvers import QP_SOLVERS
from nhgen.sim.common import run_zoh
from nhgen.sim.usv import UsvPlant


def stats(times) -> dict:
    t = 1e3 * np.asarray(times)
    return {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)), "max_ms": float(np.max(t)),
            "first_ms": float(t[0]), "median_after_first_ms": float(np.median(t[1:])), "steps": int(t.size)}


def summary(rep) -> dict:
    keys = ("closed_loop_cost", "final_position_error", "final_heading_error_deg", "rms_position_error",
            "max_position_error", "converged", "failures", "limit_hits", "over_budget")
    return {k: rep[k] for k in keys if k in rep}


class DoMpcController:
    """do-mpc's MPC over the same model, cost, bounds and reference as nhgen.mpc's OCP."""

    def __init__(self, ocp, reference, x0):
        import casadi as ca
        import do_mpc
        self.ocp, self.reference = ocp, reference
        v = ocp.vehicle
        model = do_mpc.model.Model("continuous", "SX")
        xs = [model.set_variable("_x", n) for n in v.state_names]
        us = [model.set_variable("_u", n) for n in v.input_names]
        xr = [model.set_variable("_tvp", f"xref_{n}") for n in v.state_names]
        ur = [model.set_variable("_tvp", f"uref_{n}") for n in v.input_names]
        xdot = v.rhs(ca.vertcat(*xs), ca.vertcat(*us), ca.DM(v.params))[0]
        for i, n in enumerate(v.state_names):
            model.set_rhs(n, xdot[i])
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = ocp.N
        mpc.settings.t_step = ocp.dt
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        W = ocp.weights
        e2 = sum(W.q[i] * (xs[i] - xr[i]) ** 2 for i in range(v.nx))
        lterm = ocp.dt * (e2 + sum(W.r[j] * (us[j] - ur[j]) ** 2 for j in range(v.nu)))
        mpc.set_objective(lterm=lterm, mterm=W.terminal * e2)
        mpc.set_rterm(**{n: float(W.rd[j]) for j, n in enumerate(v.input_names)})
        for j, n in enumerate(v.input_names):
            mpc.bounds["lower", "_u", n] = v.u_lower[j]
            mpc.bounds["upper", "_u", n] = v.u_upper[j]
        self.tvp = mpc.get_tvp_template()
        self.state = np.asarray(x0, float)

        def tvp_fun(t_now):
            X, U = reference(float(np.asarray(t_now).ravel()[0]), self.state)
            for k in range(ocp.N + 1):
                for i, n in enumerate(v.state_names):
                    self.tvp["_tvp", k, f"xref_{n}"] = X[k, i]
                for j, n in enumerate(v.input_names):
                    self.tvp["_tvp", k, f"uref_{n}"] = U[min(k, ocp.N - 1), j]
            return self.tvp
        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        self.mpc = mpc
        self.times = []
        self.started = False

    def __call__(self, t, y, k):
        self.state = np.asarray(y, float)
        t0 = time.perf_counter()
        if not self.started:
            self.mpc.x0 = y
            self.mpc.set_initial_guess()
            self.started = True
        self.mpc.t0 = t
        u = np.asarray(self.mpc.make_step(np.asarray(y).reshape(-1, 1))).ravel()
        self.times.append(time.perf_counter() - t0)
        return self.ocp.vehicle.project_input(u), {}


def run_dompc(target, case):
    ctl, start = build_controller(target, case)
    _, _, _, dur, f_max = experiment_setup(target, case)
    x0 = np.array([*start, 0.0, 0.0, 0.0])
    dm = DoMpcController(ctl.ocp, ctl.reference, x0)
    plant = UsvPlant(saturate=True, f_max=f_max)
    res = run_zoh(plant.rhs, dm, x0, dur, ctl.ocp.dt, actuator=plant.actuator,
                  state_names=ctl.ocp.vehicle.state_names, label="do-mpc", progress=False)
    fig = closed_loop_figures(ctl.ocp, ctl.reference, res.t, res.x, res.u)
    return dm, fig


def fixed_problem(qp="osqp", repeats=300):
    """RTI step on setpoint case 1 at t = 0 with the first guess, repeated (no plant in between)."""
    from nhgen.mpc.reference import feedback_guess
    from nhgen.mpc.solvers import RtiSolver
    ctl, start = build_controller("setpoint", "1")
    ocp = ctl.ocp
    x0 = np.array([*start, 0.0, 0.0, 0.0])
    X, U = ctl.reference(0.0, x0)
    p = ocp.params(x0, X, U, np.zeros(ocp.nu))
    w0 = feedback_guess(ocp, ctl.reference, 0.0, x0)
    s = RtiSolver(ocp, qp)
    prep, total = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ocp.qp_data(w0, p)
        prep.append(time.perf_counter() - t0)
        total.append(s.iterate(w0, p).time)
    return {"qp": qp, "rti_step": stats(total), "qp_data_only": stats(prep)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=tuple(_EXP_NAMES), default=None)
    ap.add_argument("--qp-survey", action="store_true")
    ap.add_argument("--fixed", action="store_true")
    ap.add_argument("--no-dompc", action="store_true")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    exps = EXPERIMENTS if args.only is None else (_EXP_NAMES[args.only],)
    if args.fixed:
        for qp in ("osqp", "qpoases"):
            print(json.dumps({"bench": "rti_fixed_problem", **fixed_problem(qp)}), flush=True)
    if args.qp_survey:
        for qp in QP_SOLVERS:
            if qp == "hpipm":      # needs a stage-wise Hessian: the input-change penalty couples the blocks
                continue
            ctl, _, res, rep = run_mpc("setpoint", "1", qp=qp, saturate=True, progress=False)
            print(json.dumps({"bench": "qp_survey", "experiment": "setpoint case 1", "qp": qp,
                              "rti": stats(ctl.times), **summary(rep)}), flush=True)
    for target, case in exps:
        row = {"bench": "mpc_closed_loop", "experiment": experiment_label(target, case), "horizon": 20, "dt": 0.1}
        for solver in ("rti", "ipopt"):
            ctl, _, res, rep = run_mpc(target, case, solver=solver, saturate=True, progress=False)
            row[solver] = {"time": stats(ctl.times), **summary(rep)}
        if not args.no_dompc:
            dm, fig = run_dompc(target, case)
            row["dompc"] = {"time": stats(dm.times), **{k: fig[k] for k in summary(fig)}}
            row["dompc_over_rti_median"] = row["dompc"]["time"]["median_ms"] / row["rti"]["time"]["median_ms"]
            row["rti_cost_vs_dompc"] = row["rti"]["closed_loop_cost"] / row["dompc"]["closed_loop_cost"] - 1.0
        row["rti_cost_vs_ipopt"] = row["rti"]["closed_loop_cost"] / row["ipopt"]["closed_loop_cost"] - 1.0
        row["ipopt_over_rti_median"] = row["ipopt"]["time"]["median_ms"] / row["rti"]["time"]["median_ms"]
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
