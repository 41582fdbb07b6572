"""The receding-horizon controller: warm start, solve, fallback, bookkeeping.

:class:`MpcController` is a :func:`nhgen.sim.loop.run_zoh` controller
``(t, y, k) -> (u, info)``.  Every ``ratio = dt / Ts`` control samples (the
shooting interval is a whole number of control periods) it

1. builds the reference over the horizon and the parameter vector;
2. warm-starts from the previous solution shifted by one interval
   (:meth:`nhgen.mpc.ocp.Ocp.shift`) and solves (one RTI step, or IPOPT to
   convergence);  the first solve (and the one after a failure) instead starts
   from a feasible guess: :func:`nhgen.mpc.reference.feedback_guess` (a
   line-of-sight rollout, the default) or, with ``first_guess="rest"``,
   :func:`nhgen.mpc.reference.rest_guess` (zero input rolled out); the first
   solve is the solver's ordinary step, so it stays within the budget;
3. applies the first input, held for ``ratio`` control periods.

**Fallback.**  A solver failure (QP/NLP status not successful, a non-finite
or infeasible input) is counted and recorded with its time, state and solver
status.  The input applied is then the previous solution's input for this
interval (the shifted previous plan), if there is one and it is inside the
input set; otherwise the declared safe input (propellers off).  After a failure
the next solve starts again from the feasible guess.  The controller never
returns NaN.

Applied inputs are projected onto the input set (the box, and the propeller
constraints if any): the QP solution satisfies the bounds to the QP solver's
tolerance, the applied input exactly.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ArgumentError
from ..sim.loop import format_state
from .ocp import Ocp
from .reference import feedback_guess, rest_guess


FIRST_GUESSES = ("los", "rest")
#: a solver's first input is accepted within this distance of the input set, then projected onto it
ACCEPT_TOL = 1e-4


class MpcController:
    def __init__(self, ocp: Ocp, solver, reference, control_period: float, budget: float | None = None,
                 first_guess: str = "los"):
        if first_guess not in FIRST_GUESSES:
            raise ArgumentError("--first-guess", f"unknown guess {first_guess!r} ({', '.join(FIRST_GUESSES)})")
        self.first_guess = first_guess
        self.ocp, self.solver, self.reference = ocp, solver, reference
        ratio = ocp.dt / control_period
        self.ratio = int(round(ratio))
        self.Ts = control_period
        self.budget = ocp.dt if budget is None else budget
        self.w = None                      # current plan (decision variables)
        self.u_hold = None
        self.u_prev = ocp.vehicle.safe_input.copy()
        self.times: list[float] = []       # wall time per solve, s
        self.cpu_times: list[float] = []   # CPU time of the solving thread per solve, s
        self.solve_t: list[float] = []
        self.iterations: list[int] = []
        self.failures: list[dict] = []
        self.limit_hits = 0
        self.over_budget = 0
        self.first = None                  # report of the first solve
        self.fail_next = set()             # solve indices at which to inject a failure (tests)
        self.plans = []                    # (t, X predicted, U intervals) when record_plans
        self.record_plans = False
        self._n_solves = 0
        self._restart = True

    # ------------------------------------------------------------------
    def _solve(self, t, y):
        ocp, v = self.ocp, self.ocp.vehicle
        xref, uref = self.reference(t, y)
        p = ocp.params(y, xref, uref, self.u_prev)
        fresh = self._restart or self.w is None
        guess_used = None
        if fresh:
            # a feasible guess (a rollout through the model with inputs inside the set), then the
            # solver's ordinary step: one RTI step, or IPOPT (docs/mpc.md)
            if self.first_guess == "rest":
                w0, guess_used = rest_guess(ocp, y), "zero-input rollout"
            else:
                w0, guess_used = feedback_guess(ocp, self.reference, t, y), "line-of-sight rollout"
            res = self.solver.solve(w0, p)
        else:
            w0 = ocp.shift(self.w)
            res = self.solver.solve(w0, p)
        idx = self._n_solves
        self._n_solves += 1
        ok = res.success
        status = res.status
        if idx in self.fail_next:
            ok, status = False, "injected failure"
        u = ocp.block_inputs(res.w)[0] if ok else None
        # the QP meets its constraints to its tolerance: accept 1e-4 (N, N m) and project below
        if ok and not (np.all(np.isfinite(res.w)) and v.input_feasible(u, tol=ACCEPT_TOL)):
            ok, status = False, f"{status}; first input {np.asarray(u).tolist()} not finite or outside the input set"
        self.times.append(res.time)
        self.cpu_times.append(res.cpu_time)
        self.solve_t.append(t)
        self.iterations.append(res.iterations)
        self.limit_hits += int(res.limit_hit)
        self.over_budget += int(res.time > self.budget)
        if idx == 0:
            self.first = {"time": res.time, "guess_cost": float(ocp.cost_fn(w0, p)),
                          "guess_violation": ocp.violation(w0, p), "cost": float(ocp.cost_fn(res.w, p)),
                          "status": status, "success": bool(ok), "iterations": res.iterations,
                          "guess": guess_used,
                          }
        if ok:
            self.w = res.w
            self._restart = False
            u = v.project_input(u)
            source = 0.0
        else:
            # fallback 1: the previous plan's input for this interval (shifted previous solution)
            cand = ocp.block_inputs(ocp.shift(self.w))[0] if self.w is not None else None
            if cand is not None and v.input_feasible(cand, tol=ACCEPT_TOL):
                u, source, used = v.project_input(cand), 1.0, "shifted previous solution"
                self.w = ocp.shift(self.w)
            else:
                u, source, used = v.safe_input.copy(), 2.0, "safe input"
                self.w = None
            self._restart = True
            self.failures.append({"t": float(t), "state": format_state(y, v.state_names), "status": status,
                                  "fallback": used, "solve_time": res.time})
        if self.record_plans and self.w is not None:
            self.plans.append((t, ocp.states(self.w).copy(), ocp.interval_inputs(self.w).copy()))
        return u, source, res

    def __call__(self, t, y, k):
        y = np.asarray(y, dtype=float)
        if k % self.ratio == 0 or self.u_hold is None:
            u, source, res = self._solve(t, y)
            self.u_hold, self.u_prev = u, u
            info = {"solve_time": res.time, "fallback": source, "iterations": res.iterations, "solved": 1.0}
        else:
            info = {"solve_time": math.nan, "fallback": math.nan, "iterations": math.nan, "solved": 0.0}
        u = self.u_hold
        if not np.all(np.isfinite(u)):                   # never send NaN
            u = self.u_hold = self.ocp.vehicle.safe_input.copy()
        return u.copy(), info

    # ------------------------------------------------------------------
    def timing_report(self) -> dict:
        ts = np.asarray(self.times)
        rest = ts[1:] if ts.size > 1 else ts
        return {"solves": int(ts.size),
                "solve_time_median_ms": 1e3 * float(np.median(ts)),
                "solve_time_p99_ms": 1e3 * float(np.percentile(ts, 99)),
                "solve_time_max_ms": 1e3 * float(np.max(ts)),
                "solve_time_median_after_first_ms": 1e3 * float(np.median(rest)),
                "first_solve_ms": 1e3 * float(ts[0]),
                "solve_cpu_time_median_ms": 1e3 * float(np.median(self.cpu_times)),
                "solve_cpu_time_p99_ms": 1e3 * float(np.percentile(self.cpu_times, 99)),
                "first_solve": self.first,
                "budget_ms": 1e3 * self.budget,
                "over_budget": int(self.over_budget),
                "limit_hits": int(self.limit_hits),
                "iterations_median": float(np.median(self.iterations)),
                "failures": len(self.failures),
                "failure_log": self.failures[:20]}


__all__ = ["MpcController"]
