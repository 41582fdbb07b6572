"""Bench of the predictive sliding-mode cascade: outer-update time, the design choices, and Tables 5.1-5.6.

    .venv/bin/python bench/bench_cascade.py [--quick] [--no-mpc] [--no-choices]

Prints one JSON line per measurement, every peer measured in the same run:

* ``inner``: one call of the generated C tracking law (``nh_usv_tracking_law``, float32, host build
  with the project's flags, timed in C over 200 000 calls, median of 7 repeats), beside one call
  of the generated batched numpy law (one row);
* ``prediction``: one evaluation of the compiled closed-loop prediction (2 s horizon at 0.01 s) and
  of its Jacobian, beside the CasADi virtual machine on the same functions, and their difference;
* ``choice``: ITSE runs (20 s, propeller limits on the plant) of the line and circle targets for each
  design choice (blocks, iterations, horizon, outer period, prediction step, search box, and the
  batched candidate search), with the update times (median, p99, max); the 2 s horizon rows at the
  0.01 s prediction step are the update-time target's measurement;
* ``table``: for every objective of every target (Chapter 5's catalogue, Tables 5.1-5.6), four columns:
  fixed-gain SMC, SMC optimised once offline, the on-line cascade, and the RTI NMPC of nhgen.mpc on
  the same start and target; each with its cost, reach time, energy and compute per control step
  and per second of run, in wall and in thread CPU time (inner law counted as the generated C);
* ``nmpc``: the NMPC runs themselves (solve-time figures).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from nhgen.cascade import core
from nhgen.cascade.core import CATALOGUE, Cascade, optimise_offline, setup, simulate
from nhgen.cascade.solve import Objective

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "tracking_smc.h"
int main(void) {
    float st[6] = {0.4F, 0.5F, 0.52F, 0.1F, 0.01F, 0.02F}, I[2] = {0.01F, -0.01F};
    float tg[8] = {0.5F, 0.173F, 0.0F, 0.0F, 0.6F, 0.1F, 0.0F, 0.0F};
    nh_usv_tracking_smc_params_t p = nh_usv_tracking_smc_params_default;
    float u[2], s[2], e[2], d[5];
    volatile float sink = 0.0F;
    const long n = 200000;
    for (int r = 0; r < 7; r++) {
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (long k = 0; k < n; k++) {
            st[0] = 0.4F + 1e-6F * (float)(k % 1000);
            (void)nh_usv_tracking_law(st, I, tg, &p, u, s, e, d);
            sink += u[0];
        }
        clock_gettime(CLOCK_MONOTONIC, &b);
        printf("%.3f\n", ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)n);
    }
    return sink == 12345.0F;
}
"""


def _stats(v):
    v = np.asarray(v) * 1e3
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v)),
            "n": int(len(v))}


def bench_inner():
    from nhgen import project
    from nhgen.toolchain import gcc

    gen = project.current().generated
    with tempfile.TemporaryDirectory(prefix="nhgen-bench-") as tmp:
        src = Path(tmp) / "bench.c"
        src.write_text(HARNESS)
        exe = Path(tmp) / "bench"
        gcc.run([gcc.host_cc(), *gcc.WARN_FLAGS, *gcc.HOST_FLAGS, f"-I{gen / 'usv' / 'c'}", f"-I{gen / 'c_common'}",
                 str(src), str(gen / "usv" / "c" / "tracking_smc.c"), "-o", str(exe), "-lm"])
        ns = [float(x) for x in subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()]
    B, x0, I0, eps = setup("line")
    lp = np.asarray(B.P["law_params"], dtype=float)[None, :]
    py = []
    for _ in range(200):
        t0 = time.perf_counter()
        B._law(x0[None, :], I0[None, :], B.target(0.0), lp)
        py.append(time.perf_counter() - t0)
    c_ms = float(np.median(ns)) * 1e-6
    out = {"bench": "inner", "generated_c_law_call_ms": c_ms, "generated_c_repeats_ns": ns,
           "batched_numpy_law_one_row": _stats(py)}
    print(json.dumps(out), flush=True)
    return c_ms


def bench_prediction():
    from nhgen.cascade.predict import ClosedLoopPrediction

    B, x0, I0, eps = setup("line", saturate=True)
    C = Cascade(B, "itse", eps, 2.0, 0.5, compile=False)
    TG, POS, tk = C.horizon_data(1.0)
    x = x0 + np.array([0.0, 0.0, 0.0, 0.05, 0.01, 0.02])
    z = np.log(C.nominal)[:, None]
    res = {}
    for label, comp in (("compiled", True), ("vm", False)):
        t0 = time.perf_counter()
        P = ClosedLoopPrediction(B, C.idx, C.p_steps, C.p_dt, 1, compile=comp)
        build = time.perf_counter() - t0
        for jac in (False, True):
            ts = []
            for _ in range(30 if comp else 5):
                t0 = time.perf_counter()
                out = P.evaluate(z, np.r_[x, I0], TG, POS, C.base, B.P["pvec_arr"], jac=jac)
                ts.append(time.perf_counter() - t0)
            res[(label, jac)] = (out, _stats(ts))
        res[label] = (P.note, build)
    diff = float(np.max(np.abs(res[("compiled", True)][0]["jac"] - res[("vm", True)][0]["jac"])))
    print(json.dumps({"bench": "prediction", "horizon_s": 2.0, "steps": C.p_steps, "decision_variables": len(C.idx),
                      "compiled": {"note": res["compiled"][0], "build_or_load_s": res["compiled"][1],
                                   "evaluate": res[("compiled", False)][1], "jacobian": res[("compiled", True)][1]},
                      "vm": {"evaluate": res[("vm", False)][1], "jacobian": res[("vm", True)][1]},
                      "max_abs_jacobian_difference": diff}), flush=True)


def _compute(rep, c_ms):
    """Compute per second of run and per control step: every outer update's time plus the inner law
    (the generated C) at every control step."""
    upd = float(np.sum(rep["parameter_evolution"]["solve_time_ms"]))
    cpu = float(np.sum(rep["parameter_evolution"]["solve_cpu_time_ms"]))
    n = round(rep["duration_s"] / rep["control_period_s"])
    total, total_cpu = upd + n * c_ms, cpu + n * c_ms
    return {"per_second_ms": total / rep["duration_s"], "per_control_step_ms": total / n,
            "cpu_per_second_ms": total_cpu / rep["duration_s"], "cpu_per_control_step_ms": total_cpu / n,
            "updates_per_second_ms": upd / rep["duration_s"], "inner_per_second_ms": n * c_ms / rep["duration_s"],
            "control_period_s": rep["control_period_s"]}


#: design choices, each a full configuration (default: horizon 3 s, outer period 0.5 s, prediction step
#: 0.01 s, box nominal/10..10 nominal, one block, 2 iterations, 10 at the first update)
BASE = {"horizon": 3.0, "period": 0.5, "predict": None, "box": 10.0, "blocks": 1, "iterations": 2, "first": 10,
        "method": "gn"}
CHOICES = ([{"label": "default: horizon 3 s, box 10x"},
            {"label": "horizon 2 s, box 10x", "horizon": 2.0},
            {"label": "horizon 2 s, box 4x", "horizon": 2.0, "box": 4.0}]
           + [{"label": f"horizon 2 s, box 4x, blocks {b}, iterations {i}", "horizon": 2.0, "box": 4.0, "blocks": b,
               "iterations": i} for b in (1, 2, 4) for i in (1, 2) if (b, i) != (1, 2)]
           + [{"label": "horizon 1 s, box 4x", "horizon": 1.0, "box": 4.0},
              {"label": "horizon 3 s, box 4x", "box": 4.0},
              {"label": "horizon 3 s, box 10x, blocks 3", "blocks": 3},
              {"label": "horizon 3 s, box 10x, outer period 0.25 s", "period": 0.25},
              {"label": "horizon 3 s, box 10x, outer period 1 s", "period": 1.0},
              {"label": "horizon 3 s, box 10x, prediction step 0.05 s", "predict": 0.05},
              {"label": "horizon 2 s, box 4x, prediction step 0.05 s, outer period 0.25 s", "horizon": 2.0,
               "box": 4.0, "predict": 0.05, "period": 0.25},
              {"label": "horizon 2 s, box 4x, prediction step 0.05 s, outer period 1 s", "horizon": 2.0, "box": 4.0,
               "predict": 0.05, "period": 1.0},
              {"label": "default without cold-start iterations (first update 2)", "first": 2},
              {"label": "candidate search (es), 32 candidates, horizon 2 s, box 4x, prediction step 0.05 s",
               "method": "es", "horizon": 2.0, "box": 4.0, "predict": 0.05}])


def bench_choices(duration, c_ms):
    for target in ("line", "circle"):
        for ch in CHOICES:
            c = dict(BASE, **ch)
            core.BOX_FACTOR = c["box"]
            t0 = time.perf_counter()
            rep, ser = simulate(target, "itse", c["horizon"], c["period"], duration, saturate=True,
                                predict_period=c["predict"], method=c["method"], blocks=c["blocks"],
                                iterations=c["iterations"], first_iterations=c["first"])
            core.BOX_FACTOR = BASE["box"]
            print(json.dumps({"bench": "choice", "target": target, "choice": ch["label"], "config": c,
                              "itse": rep["cascade"]["cost"]["itse"],
                              "itse_fixed_gain": rep["fixed_gain_smc"]["cost"]["itse"],
                              "itse_trapezoid": _trapz_itse(ser["cascade"]["t"], ser["cascade"]["e"]),
                              "reach_time_s": rep["cascade"]["reach_time_s"], "converged": rep["converged"],
                              "update": rep["solve_time_ms"], "update_cpu": rep["solve_cpu_time_ms"],
                              "failed_updates": rep["failed_updates"],
                              "compute": _compute(rep, c_ms), "wall_s": time.perf_counter() - t0,
                              "backend": rep["prediction_backend_note"]}), flush=True)


def _trapz_itse(t, e):
    return float(np.trapezoid(t * e * e, t))


def _figures_of(t, e, u, eps, dt_u, hold=5.0):
    """Costs of a sampled run by the trapezoid rule (energy exact for a zero-order hold of period dt_u)."""
    phi = Objective("time", eps, 0.0).phi(e)
    outside = np.nonzero(e > eps)[0]
    reach = None if len(outside) and outside[-1] == len(e) - 1 else (float(t[outside[-1] + 1]) if len(outside)
                                                                     else float(t[0]))
    return {"itse": _trapz_itse(t, e), "time": float(np.trapezoid(phi, t)),
            "energy": float(dt_u * np.sum(u * u)), "reach_time_s": reach,
            "max_abs_input": [float(v) for v in np.max(np.abs(u), axis=0)]}


def run_nmpc(target, duration):
    from nhgen.mpc.scenarios import run_mpc

    ctl, plant, res, mrep = run_mpc(target, duration=duration, progress=False)
    B, _, _, eps = setup(target)
    pos = np.array([B.P["path"].position(t) for t in res.t])
    e = np.hypot(res.x[:, 0] - pos[:, 0], res.x[:, 1] - pos[:, 1])
    u = np.asarray(res.u)[:len(res.t)]
    fig = _figures_of(np.asarray(res.t), e, u[:len(e)], eps, float(ctl.Ts))
    times, cpu = np.asarray(ctl.times), np.asarray(ctl.cpu_times)
    fig["compute"] = {"per_second_ms": 1e3 * float(np.sum(times)) / duration,
                      "per_control_step_ms": 1e3 * float(np.mean(times)),
                      "cpu_per_second_ms": 1e3 * float(np.sum(cpu)) / duration,
                      "cpu_per_control_step_ms": 1e3 * float(np.mean(cpu)), "control_period_s": float(ctl.Ts)}
    tm = ctl.timing_report()
    tm.pop("failure_log", None)
    print(json.dumps({"bench": "nmpc", "target": target, "figures": fig, "timing": tm}), flush=True)
    return fig


def bench_tables(duration, c_ms, mpc):
    for target in ("circle", "line"):
        nmpc = run_nmpc(target, duration or 20.0) if mpc else None
        for objective, constrained in CATALOGUE[target]:
            sat = not constrained
            rep, ser = simulate(target, objective, BASE["horizon"], BASE["period"], duration, saturate=sat,
                                constrained=constrained)
            t0 = time.perf_counter()
            params, off = optimise_offline(target, objective, 4, 32, 0, duration, saturate=sat, method="gn",
                                           constrained=constrained)
            t_off = time.perf_counter() - t0
            c, f = rep["cascade"], rep["fixed_gain_smc"]
            comp = _compute(rep, c_ms)
            fixed_comp = {"per_second_ms": c_ms / rep["control_period_s"], "per_control_step_ms": c_ms}
            eps = rep["tracking_tolerance_m"]
            trap = {k: _figures_of(s["t"], s["e"], s["u"], eps, rep["control_period_s"])
                    for k, s in (("cascade", ser["cascade"]), ("fixed", ser["fixed"]))}
            row = {"bench": "table", "target": target, "objective": objective, "constrained": constrained,
                   "plant": "unclipped, limits as path constraints" if constrained else "propeller limits",
                   "fixed_gain_smc": {"cost": f["cost"], "reach_time_s": f["reach_time_s"],
                                      "max_abs_input": f["max_abs_input"], "compute": fixed_comp,
                                      "trapezoid": trap["fixed"]},
                   "offline_once": {"cost": off["cost"], "reach_time_s": off["reach_time_s"],
                                    "max_abs_input": off["max_abs_input"], "parameters": params,
                                    "optimisation_time_s": t_off, "compute": fixed_comp},
                   "cascade": {"cost": c["cost"], "reach_time_s": c["reach_time_s"],
                               "max_abs_input": c["max_abs_input"], "compute": comp, "update": rep["solve_time_ms"],
                               "update_cpu": rep["solve_cpu_time_ms"],
                               "failed_updates": rep["failed_updates"], "converged": rep["converged"],
                               "final_parameters": {n: rep["parameter_evolution"][n][-1] for n in rep["tuned"]},
                               "trapezoid": trap["cascade"],
                               "input_limits_hold_on_true_run": rep.get("input_limits_hold_on_true_run"),
                               "peak_input_over_limit": rep.get("peak_input_over_limit")},
                   "nmpc": nmpc,
                   "ratio_cascade_to_fixed": rep["cost_ratio"][objective]}
            if nmpc is not None:
                row["ratio_cascade_to_nmpc_trapezoid"] = trap["cascade"][objective] / nmpc[objective]
                nc = nmpc["compute"]
                row["ratio_compute_cascade_to_nmpc"] = {
                    "per_second": comp["per_second_ms"] / nc["per_second_ms"],
                    "per_control_step": comp["per_control_step_ms"] / nc["per_control_step_ms"],
                    "cpu_per_second": comp["cpu_per_second_ms"] / nc["cpu_per_second_ms"],
                    "cpu_per_control_step": comp["cpu_per_control_step_ms"] / nc["cpu_per_control_step_ms"]}
            print(json.dumps(row), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="bench/bench_cascade.py")
    ap.add_argument("--quick", action="store_true", help="10 s runs")
    ap.add_argument("--no-mpc", action="store_true", help="leave out the NMPC runs")
    ap.add_argument("--no-choices", action="store_true", help="leave out the design-choice runs")
    a = ap.parse_args(argv)
    import os
    print(json.dumps({"bench": "load", "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}), flush=True)
    c_ms = bench_inner()
    bench_prediction()
    duration = 10.0 if a.quick else None
    bench_tables(duration, c_ms, not a.no_mpc)
    if not a.no_choices:
        bench_choices(duration, c_ms)
    print(json.dumps({"bench": "load", "loadavg": list(os.getloadavg())}), flush=True)


if __name__ == "__main__":
    main()
