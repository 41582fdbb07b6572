"""Bench of the predictive sliding-mode cascade: outer-update time and closed-loop costs, measured in one run.

    .venv/bin/python bench/bench_cascade.py [--quick] [--no-mpc]

Prints one JSON line per measurement:

* ``update``: the outer update (``Cascade.update``, one batched rollout of every candidate) from the
  line scenario's start, 2 s horizon at 100 Hz, for 8, 16, 32, 64 candidates; median, p99, max over
  repeats; the peer in the same run is one inner step of the generated batched law (one row), the
  cost that the fixed-gain SMC pays per control period;
* ``run``: for each target (line, circle) and objective (itse, time, energy), the cascade (horizon
  2 s, outer period 0.5 s, 32 candidates, seed 0) and the fixed-gain SMC on the same plant over the
  scenario's 20 s: the three costs, their ratios, reach time, errors, compute per control step;
* ``offline``: the column "SMC with parameters optimised once offline": the same candidate search with
  each candidate held over the whole run (8 iterations of 32 candidates), plant unsaturated and with limits;
* ``nmpc`` (unless ``--no-mpc``): the RTI NMPC of nhgen.mpc (its defaults: N = 20, dt = 0.1 s,
  input limits as constraints, its own plant model of the same equations) on the same start and
  target for 20 s; its ITSE by the trapezoid rule on its 0.1 s samples, beside the cascade's ITSE
  by the same rule on the cascade's samples, and its solve time per step.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from nhgen.cascade.core import OBJECTIVES, TARGETS, Cascade, optimise_offline, setup, simulate


def _stats(v):
    v = np.asarray(v) * 1e3
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v)),
            "n": int(len(v))}


def bench_update(repeats):
    B, x0, I0, eps = setup("line")
    lp = np.asarray(B.P["law_params"], dtype=float)[None, :]
    inner = []
    for _ in range(200):
        t0 = time.perf_counter()
        B._law(x0[None, :], I0[None, :], B.target(0.0), lp)
        inner.append(time.perf_counter() - t0)
    peer = _stats(inner)
    for n, pstep in ((8, None), (16, None), (32, None), (64, None), (32, 0.05), (32, 0.1)):
        C = Cascade(B, "itse", eps, 2.0, 0.5, candidates=n, predict_period=pstep)
        times = [C.update(x0, I0, 0.0)["solve_time_s"] for _ in range(repeats)]
        s = _stats(times)
        print(json.dumps({"bench": "update", "horizon_s": 2.0, "control_rate_hz": 1 / B.dt, "candidates": n,
                          "prediction_step_s": C.p_dt, **s,
                          "peer_inner_law_step": peer, "ratio_update_to_inner_step": s["median_ms"] / peer["median_ms"],
                          "target_median_ms": 20.0, "target_met": s["median_ms"] <= 20.0}), flush=True)
    return peer


def _itse_trapz(t, e):
    return float(np.trapezoid(t * e * e, t))


CONFIGS = (("plant unsaturated, prediction at the control period", False, None),
           ("propeller limits on plant and law, prediction step 0.05 s", True, 0.05))


def bench_runs(duration, peer, mpc):
    for target in TARGETS:
        itse_cascade = {}
        for label, sat, pstep in CONFIGS:
            for obj in OBJECTIVES:
                rep, ser = simulate(target, obj, 2.0, 0.5, duration, 32, 0, saturate=sat, predict_period=pstep)
                per_step = rep["solve_time_ms"]["median"] / round(rep["outer_period_s"] / rep["control_period_s"]) \
                    + peer["median_ms"]
                c = ser["cascade"]
                if obj == "itse":
                    itse_cascade[label] = _itse_trapz(c["t"], c["e"])
                print(json.dumps({"bench": "run", "target": target, "objective": obj, "config": label,
                                  "cascade": rep["cascade"], "fixed_gain_smc": rep["fixed_gain_smc"],
                                  "cost_ratio": rep["cost_ratio"], "solve_time_ms": rep["solve_time_ms"],
                                  "compute_per_control_step_ms": per_step,
                                  "fixed_gain_compute_per_control_step_ms": peer["median_ms"],
                                  "final_parameters": {n: rep["parameter_evolution"][n][-1] for n in rep["tuned"]},
                                  "failed_updates": rep["failed_updates"]}), flush=True)
        for sat, obj in [(s, o) for s in (False, True) for o in OBJECTIVES]:   # optimised once offline
            t0 = time.perf_counter()
            params, fig = optimise_offline(target, obj, 8, 32, 0, duration, saturate=sat)
            print(json.dumps({"bench": "offline", "target": target, "objective": obj, "saturate": sat,
                              "parameters": params,
                              "run": fig, "iterations": 8, "candidates": 32,
                              "optimisation_time_s": time.perf_counter() - t0}), flush=True)
        if mpc:
            from ..mpc.scenarios import run_mpc
            ctl, plant, res, mrep = run_mpc(target, duration=duration or 20.0, progress=False)
            B = setup(target)[0]
            pos = np.array([B.P["path"].position(t) for t in res.t])
            e = np.hypot(res.x[:, 0] - pos[:, 0], res.x[:, 1] - pos[:, 1])
            itse_mpc = _itse_trapz(res.t, e)
            tm = ctl.timing_report()
            print(json.dumps({"bench": "nmpc", "target": target, "itse_trapezoid": itse_mpc,
                              "cascade_itse_trapezoid": itse_cascade,
                              "ratio_cascade_to_nmpc": {k: v / itse_mpc for k, v in itse_cascade.items()},
                              "nmpc_timing": tm, "control_period_s": float(ctl.Ts)}), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="bench/bench_cascade.py")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, 10 s runs")
    ap.add_argument("--no-mpc", action="store_true", help="leave out the NMPC runs")
    a = ap.parse_args(argv)
    peer = bench_update(5 if a.quick else 21)
    bench_runs(10.0 if a.quick else None, peer, not a.no_mpc)


if __name__ == "__main__":
    main()
