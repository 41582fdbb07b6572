"""NMPC step time and closed-loop cost: our RTI and IPOPT against do-mpc, measured in the same run.

For each of the four experiments of Section 4.3 (setpoint cases 1 and 2, line and circle targets;
the propeller limits in the plant, nominal parameters) one closed-loop run per controller on the
same plant (:class:`nhgen.sim.plants.usv.UsvPlant`), the same horizon (N = 20, dt = 0.1 s), the same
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
from nhgen.sim.loop import run_zoh
from nhgen.sim.plants.usv import UsvPlant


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
        self.times, self.cpu_times = [], []
        self.started = False

    def __call__(self, t, y, k):
        self.state = np.asarray(y, float)
        t0, c0 = time.perf_counter(), time.thread_time()
        if not self.started:
            self.mpc.x0 = y
            self.mpc.set_initial_guess()
            self.started = True
        self.mpc.t0 = t
        u = np.asarray(self.mpc.make_step(np.asarray(y).reshape(-1, 1))).ravel()
        self.times.append(time.perf_counter() - t0)
        self.cpu_times.append(time.thread_time() - c0)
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
    prep, total, cpu = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ocp.qp_data(w0, p)
        prep.append(time.perf_counter() - t0)
        r = s.iterate(w0, p)
        total.append(r.time)
        cpu.append(r.cpu_time)
    return {"qp": qp, "rti_step": stats(total), "rti_step_cpu": stats(cpu), "qp_data_only": stats(prep)}


NXT_WRAPPER = r"""
#include <math.h>
#include "nh_math.h"
/* the generated CasADi C calls the double math functions; on the NXT they are nhgen's float ones */
#define sin(a) nh_sinf(a)
#define cos(a) nh_cosf(a)
#define pow(a, b) nh_powf(a, b)
#define fabs(a) nh_fabsf(a)
#define sqrt(a) nh_sqrtf(a)
#include "usv_mpc_sens.c"

static casadi_real nh_w[SZ_W + 1];
static casadi_int nh_iw[SZ_IW + 1];

int nh_mpc_sens(const float *x, const float *u, float *xn, float *A, float *B)
{
    const casadi_real *arg[2] = {x, u};
    casadi_real *res[3] = {xn, A, B};
    return usv_mpc_sens(arg, res, nh_iw, nh_w, 0);
}

int main(void) { return 0; }
"""


def _condensed_reference(A, B, q, r, e, N, nx, nu):
    """The condensed Newton step in float64 numpy (the oracle of condensed_qp.c)."""
    A = A.reshape(N, nx, nx)
    B = B.reshape(N, nx, nu)
    G = np.zeros((N + 1, nx, N * nu))
    for k in range(N):
        G[k + 1] = A[k] @ G[k]
        G[k + 1][:, k * nu:(k + 1) * nu] = B[k]
    H = np.diag(np.tile(r, N))
    g = np.zeros(N * nu)
    E = e.reshape(N + 1, nx)
    for k in range(1, N + 1):
        qk = q[nx:] if k == N else q[:nx]
        H += G[k].T @ (qk[:, None] * G[k])
        g += G[k].T @ (qk * E[k])
    return np.linalg.solve(H, -g)


def nxt_estimate(horizons=(5, 10, 20), period=0.05, clock_hz=48e6, qp_factorisations=(1, 5)) -> list[dict]:
    """Instructions and ARM7TDMI cycles of one RTI step's arithmetic on the emulated ARMv4T.

    * sensitivities: the per-interval function (x, u) -> (F, dF/dx, dF/du) (RK4 of the generated
      rhs (3.1)-(3.8)) generated as C by CasADi (float, nhgen's float math), called N times;
    * condensed QP: bench/nxt_mpc/condensed_qp.c at that N: the condensing (sensitivity recursion,
      condensed Hessian and gradient) once, the Cholesky factorisation and triangular solves once per
      active-set change (1 = none, 5 = a step with four changes); its Newton step is checked against
      a float64 numpy solve.
    Counted with nhgen.toolchain.unicorn (ARM925T model, ARM7TDMI cycle table, code in SRAM)."""
    import struct
    import subprocess
    import tempfile
    from pathlib import Path

    import casadi as ca

    from nhgen.toolchain import gcc
    from nhgen.toolchain.unicorn import UnicornCaller

    here = Path(__file__).resolve().parent
    ctl, start = build_controller("setpoint", "1")
    ocp = ctl.ocp
    xs, us = ca.SX.sym("x", ocp.nx), ca.SX.sym("u", ocp.nu)
    xn = ocp.F(xs, us)
    sens = ca.Function("usv_mpc_sens", [xs, us], [xn, ca.jacobian(xn, xs), ca.jacobian(xn, us)])
    common = here.parent / "generated" / "c_common"
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cg = ca.CodeGenerator("usv_mpc_sens.c", {"casadi_real": "float", "casadi_int": "int"})
        cg.add(sens)
        cg.generate(str(tmp) + "/")
        (tmp / "wrap.c").write_text(NXT_WRAPPER.replace("SZ_W", str(sens.sz_w())).replace("SZ_IW", str(sens.sz_iw())))
        flags = [*gcc.ARM_FLAGS, "-w", f"-I{common}", f"-I{tmp}", "--specs=rdimon.specs"]
        elf = tmp / "sens.elf"
        subprocess.run([gcc.arm_cc(), *flags, str(tmp / "wrap.c"), "-lm", "-o", str(elf)], check=True)
        caller = UnicornCaller(elf)
        x = np.array([1.0, 1.0, 0.7, 0.3, 0.05, 0.2])
        u = np.array([0.5, 0.01])
        f32 = lambda a: struct.pack(f"<{len(a)}f", *np.asarray(a, float).ravel())
        _, outs, n_sens = caller.call("nh_mpc_sens", [f32(x), f32(u)], [4 * ocp.nx, 4 * ocp.nx ** 2, 4 * ocp.nx * ocp.nu])
        cyc_sens = caller.cycles
        ref = np.asarray(ocp.F(x, u)).ravel()
        got = np.array(struct.unpack(f"<{ocp.nx}f", outs[0]))
        sens_err = float(np.max(np.abs(got - ref)))
        for N in horizons:
            elfq = tmp / f"qp{N}.elf"
            main_c = tmp / "qpmain.c"
            main_c.write_text("int main(void) { return 0; }\n")
            subprocess.run([gcc.arm_cc(), *gcc.ARM_FLAGS, "-w", f"-DNH_N={N}", "--specs=rdimon.specs",
                            str(here / "nxt_mpc" / "condensed_qp.c"), str(main_c), "-lm", "-o", str(elfq)], check=True)
            cq = UnicornCaller(elfq)
            jac = ca.Function("j", [xs, us], [ca.jacobian(xn, xs), ca.jacobian(xn, us)])
            A = np.concatenate([np.asarray(jac(x, u)[0]).ravel()] * N)
            B = np.concatenate([np.asarray(jac(x, u)[1]).ravel()] * N)
            q = np.concatenate([ocp.weights.q * ocp.dt, ocp.weights.q * ocp.weights.terminal])
            r = ocp.weights.r * ocp.dt
            e = np.full((N + 1) * ocp.nx, 0.1)
            _, _, n_cond = cq.call("nh_mpc_condense", [f32(A), f32(B), f32(q), f32(r), f32(e)], [])
            cyc_cond = cq.cycles
            rc, outs, n_fact = cq.call("nh_mpc_factor_solve", [], [4 * N * ocp.nu])
            cyc_fact = cq.cycles
            du = np.array(struct.unpack(f"<{N * ocp.nu}f", outs[0]))
            du_ref = _condensed_reference(A, B, q, r, e, N, ocp.nx, ocp.nu)
            row = {"bench": "nxt_rti_estimate", "horizon": N, "sens_instructions_per_interval": n_sens,
                   "sens_cycles_per_interval": cyc_sens, "sens_max_abs_error_vs_casadi": sens_err,
                   "condense_instructions": n_cond, "condense_cycles": cyc_cond,
                   "factor_solve_instructions": n_fact, "factor_solve_cycles": cyc_fact,
                   "qp_status": rc, "qp_step_rel_error_vs_numpy": float(np.max(np.abs(du - du_ref)) / np.max(np.abs(du_ref))),
                   "period_s": period, "clock_hz": clock_hz, "budget_cycles": int(period * clock_hz)}
            for nf in qp_factorisations:
                cyc = N * cyc_sens + cyc_cond + nf * cyc_fact
                row[f"step_cycles_{nf}_factorisations"] = cyc
                row[f"step_ms_{nf}_factorisations"] = 1e3 * cyc / clock_hz
                row[f"fits_{1 / period:g}hz_{nf}_factorisations"] = bool(cyc <= period * clock_hz)
            out.append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=tuple(_EXP_NAMES), default=None)
    ap.add_argument("--qp-survey", action="store_true")
    ap.add_argument("--fixed", action="store_true")
    ap.add_argument("--no-dompc", action="store_true")
    ap.add_argument("--nxt", action="store_true", help="only the ARMv4T estimate of one RTI step (NXT)")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    exps = EXPERIMENTS if args.only is None else (_EXP_NAMES[args.only],)
    if not args.no_dompc and not args.nxt:
        try:
            import do_mpc  # noqa: F401
        except ImportError:
            print("bench_mpc: error: do-mpc is not installed (.venv/bin/pip install 'do-mpc>=5.1,<6'), "
                  "or pass --no-dompc", file=sys.stderr)
            return 2
    if args.nxt:
        for row in nxt_estimate():
            print(json.dumps(row), flush=True)
        return 0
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
            row[solver] = {"time": stats(ctl.times), "cpu_time": stats(ctl.cpu_times), **summary(rep)}
        if not args.no_dompc:
            dm, fig = run_dompc(target, case)
            row["dompc"] = {"time": stats(dm.times), "cpu_time": stats(dm.cpu_times), **{k: fig[k] for k in summary(fig)}}
            row["dompc_over_rti_median"] = row["dompc"]["time"]["median_ms"] / row["rti"]["time"]["median_ms"]
            row["dompc_over_rti_median_cpu"] = row["dompc"]["cpu_time"]["median_ms"] / row["rti"]["cpu_time"]["median_ms"]
            row["rti_cost_vs_dompc"] = row["rti"]["closed_loop_cost"] / row["dompc"]["closed_loop_cost"] - 1.0
        row["rti_cost_vs_ipopt"] = row["rti"]["closed_loop_cost"] / row["ipopt"]["closed_loop_cost"] - 1.0
        row["ipopt_over_rti_median"] = row["ipopt"]["time"]["median_ms"] / row["rti"]["time"]["median_ms"]
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
