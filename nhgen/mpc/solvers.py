"""Solvers of the NMPC problem (:class:`nhgen.mpc.ocp.Ocp`).

* :class:`RtiSolver` -- the real-time iteration (SQP-RTI, Diehl et al. 2002): one
  Gauss-Newton SQP step per sample, ``w <- w + dw`` with ``dw`` the solution of the
  QP built at the shifted previous solution.  The QP is solved by a CasADi
  ``conic`` plugin shipped in the CasADi wheel (``osqp``, ``qpoases``, ``daqp``,
  ``hpipm``, ``proxqp``, ``qrqp``); the default is the one measured fastest at an
  accurate solution (``bench/bench_mpc.py --qp-survey``, docs/mpc.md).
* :class:`IpoptSolver` -- the same NLP solved to convergence by IPOPT (exact
  Hessian of ``|r|^2 + lambda' g``, MUMPS), the reference.

Both return a :class:`SolveResult` with the new primal ``w``, a success flag,
the solver's status string, iterations and the wall time of the call; neither
raises on a solver failure (the controller counts it and falls back).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError
from .ocp import Ocp

SOLVERS = ("rti", "ipopt")
QP_SOLVERS = ("qpoases", "osqp", "daqp", "hpipm", "proxqp", "qrqp")
DEFAULT_QP = "osqp"


@dataclass
class SolveResult:
    w: np.ndarray
    success: bool
    status: str
    iterations: int
    time: float                  # wall time of the solve call, s
    limit_hit: bool = False      # iteration or time limit reached
    cpu_time: float = math.nan   # CPU time of the calling thread during the call, s (no preemption)


def _qp_options(qp: str, max_iter: int) -> dict:
    base = {"error_on_fail": False}
    if qp == "osqp":
        # ADMM to 1e-5, then polishing on the detected active set: the solution of the QP to the accuracy
        # of an active-set solver (closed-loop costs equal to qpOASES' to 1e-9 relative, docs/mpc.md);
        # 1e-7 without a better result hits the iteration limit near steady state; 4000 iterations: with the
        # propeller constraints (3.29) (rows f/2 +- T/B) 1000 ended 'solved inaccurate' on setpoint case 2
        base["osqp"] = {"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": max_iter,
                        "polish": True}
        base["warm_start_primal"] = True
        base["warm_start_dual"] = True
    elif qp == "qpoases":
        base.update({"printLevel": "none", "nWSR": max_iter, "sparse": True, "schur": False})
    elif qp == "daqp":
        base["daqp"] = {"iter_limit": max_iter}
    elif qp == "proxqp":
        base["proxqp"] = {"max_iter": max_iter, "eps_abs": 1e-8}
    elif qp == "qrqp":
        base.update({"print_iter": False, "print_header": False, "max_iter": max_iter})
    elif qp == "hpipm":
        base["hpipm"] = {"iter_max": max_iter}
    return base


class RtiSolver:
    """One Gauss-Newton SQP iteration per call (real-time iteration)."""

    name = "rti"

    def __init__(self, ocp: Ocp, qp: str = DEFAULT_QP, max_qp_iter: int = 4000):
        import casadi as ca
        if qp not in QP_SOLVERS:
            raise ArgumentError("--qp", f"unknown QP solver {qp!r} ({', '.join(QP_SOLVERS)})")
        if not ca.has_conic(qp):
            raise ArgumentError("--qp", f"the CasADi build here has no {qp!r} conic plugin")
        self.ocp, self.qp = ocp, qp
        self.max_qp_iter = max_qp_iter
        try:
            self.solver = ca.conic("rti_qp", qp, {"h": ocp.H_sparsity, "a": ocp.A_sparsity},
                                   _qp_options(qp, max_qp_iter))
        except RuntimeError as exc:
            # e.g. hpipm: its interface needs a stage-wise Hessian, which the input-change penalty
            # across blocks does not have
            msg = str(exc).strip().splitlines()[-1][:200]
            raise ArgumentError("--qp", f"{qp} cannot take this QP's structure: {msg}") from None
        self.lam_x = np.zeros(ocp.nw)
        self.lam_a = np.zeros(ocp.ng)

    def iterate(self, w, p) -> SolveResult:
        """One SQP step from ``w``: QP data at ``w`` (preparation), then the QP (feedback)."""
        ocp = self.ocp
        t0, c0 = time.perf_counter(), time.thread_time()
        H, grad, A, gval = ocp.qp_data(w, p)
        gv = np.asarray(gval).ravel()
        lbw, ubw = ocp.bounds(p)
        sol = self.solver(h=H, g=grad, a=A, lba=ocp.lbg - gv, uba=ocp.ubg - gv,
                          lbx=lbw - w, ubx=ubw - w, lam_x0=self.lam_x, lam_a0=self.lam_a)
        dt, cpu = time.perf_counter() - t0, time.thread_time() - c0
        st = self.solver.stats()
        dw = np.asarray(sol["x"]).ravel()
        ok = bool(st.get("success", False)) and np.all(np.isfinite(dw))
        status = str(st.get("return_status", st.get("unified_return_status", "")))
        iters = int(st.get("iter_count", st.get("iter", 0)) or 0)
        if ok:
            self.lam_x = np.asarray(sol["lam_x"]).ravel()
            self.lam_a = np.asarray(sol["lam_a"]).ravel()
        else:
            self.lam_x[:] = 0.0
            self.lam_a[:] = 0.0
        limit = "max" in status.lower() and "iter" in status.lower() or iters >= self.max_qp_iter
        return SolveResult(w + dw if ok else w, ok, status or ("ok" if ok else "failed"), 1, dt, bool(limit), cpu)

    def solve(self, w, p) -> SolveResult:
        return self.iterate(w, p)

    def converge(self, w, p, max_iter: int = 200, tol: float = 1e-9,
                 time_limit: float = math.inf) -> tuple[np.ndarray, int]:
        """Full SQP at a fixed ``p``: Gauss-Newton steps with a backtracking line search on the l1 merit
        ``J + mu |constraint violation|_1`` (the bare RTI step can cycle far from the solution), until the
        accepted step is below ``tol``, ``max_iter`` iterations or ``time_limit`` seconds.  Returns the
        solution and the iterations used."""
        t_end = time.perf_counter() + time_limit
        ocp = self.ocp
        lbw, ubw = ocp.bounds(p)

        def merit(x, mu):
            g = np.asarray(ocp.g_fn(x, p)).ravel()
            viol = np.sum(np.maximum(ocp.lbg - g, 0) + np.maximum(g - ocp.ubg, 0))
            viol += np.sum(np.maximum(lbw - x, 0) + np.maximum(x - ubw, 0))
            return float(ocp.cost_fn(x, p)) + mu * viol

        mu = 1.0
        for it in range(1, max_iter + 1):
            res = self.iterate(w, p)
            if not res.success:
                raise RuntimeError(f"QP failed at SQP iteration {it}: {res.status}")
            dw = res.w - w
            if float(np.max(np.abs(dw))) < tol:
                return res.w, it
            mu = max(mu, 2.0 * float(np.max(np.abs(self.lam_a), initial=0.0)), 2.0 * float(np.max(np.abs(self.lam_x))))
            m0, a = merit(w, mu), 1.0
            while a > 1e-6 and merit(w + a * dw, mu) > m0 - 1e-8 * a * float(dw @ dw):
                a *= 0.5
            w = w + a * dw
            if a * float(np.max(np.abs(dw))) < tol or time.perf_counter() > t_end:
                return w, it
        return w, max_iter

class IpoptSolver:
    """The NLP solved to convergence by IPOPT (reference)."""

    name = "ipopt"

    def __init__(self, ocp: Ocp, max_iter: int = 300, max_cpu_time: float = 5.0, tol: float = 1e-8):
        import casadi as ca
        self.ocp = ocp
        nlp = {"x": ocp.w_sym, "p": ocp.p_sym, "f": ca.sumsqr(ocp.r_sym), "g": ocp.g_sym}
        opts = {"ipopt": {"print_level": 0, "sb": "yes", "max_iter": max_iter, "max_cpu_time": max_cpu_time,
                          "tol": tol},
                "print_time": False, "error_on_fail": False}
        self.max_iter = max_iter
        self.solver = ca.nlpsol("mpc_ipopt", "ipopt", nlp, opts)

    def solve(self, w, p) -> SolveResult:
        ocp = self.ocp
        t0, c0 = time.perf_counter(), time.thread_time()
        lbw, ubw = ocp.bounds(p)
        sol = self.solver(x0=w, p=p, lbx=lbw, ubx=ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        dt, cpu = time.perf_counter() - t0, time.thread_time() - c0
        st = self.solver.stats()
        wn = np.asarray(sol["x"]).ravel()
        status = str(st.get("return_status", ""))
        ok = bool(st.get("success", False)) and np.all(np.isfinite(wn))
        limit = status in ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded")
        return SolveResult(wn if ok else w, ok, status, int(st.get("iter_count", 0)), dt, limit, cpu)


def make_solver(name: str, ocp: Ocp, qp: str = DEFAULT_QP):
    if name == "rti":
        return RtiSolver(ocp, qp)
    if name == "ipopt":
        return IpoptSolver(ocp)
    raise ArgumentError("--solver", f"unknown solver {name!r} ({', '.join(SOLVERS)})")


__all__ = ["RtiSolver", "IpoptSolver", "SolveResult", "make_solver", "SOLVERS", "QP_SOLVERS", "DEFAULT_QP"]
