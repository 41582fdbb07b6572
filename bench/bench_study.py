"""Throughput of ``nhgen study``: the batched closed loops on Dask against one-run-at-a-time solve_ivp.

Scenario: ``models/scenarios/usv_track_line.toml`` (USV tracking, 20 s at the
100 Hz control rate), every Table 3.2 parameter varied.  Measured in the same
run:

* **baseline**: one run at a time, ``scipy.integrate.solve_ivp`` (RK45, rtol
  1e-8) on a ``sympy.lambdify``'d right-hand side of the model's equations
  (3.1)-(3.8), the generated scalar law called once per control step (zero-order
  hold), on a subset of the runs; median seconds per run;
* **batched, in process** (no Dask) on one core, for chunk sizes 40 to 1000;
* **LocalCluster** with 1 and 2 workers (medians of ``--repeats``; chunks as
  the CLI's default, runs / (4 x workers)), and the
  target: 10,000 runs with 2 workers, cluster start-up included;
* the prediction for a 64-core cluster from the measured per-chunk times.

Prints JSON.  ``--quick`` shrinks every size (a smoke run, not the figures).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "models" / "scenarios" / "usv_track_line.toml"


def make_spec(runs, seed=0):
    from nhgen import project
    from nhgen.sim import generic
    from nhgen.study import plan
    project.use(REPO)
    sc = generic.load_scenario(SCENARIO)
    P = generic.prepare(sc)
    bnd = plan.parameter_bounds(P, ["all"], {}, 1.0, SCENARIO)
    return {"kind": "montecarlo", "scenario": str(SCENARIO), "root": str(REPO), "seed": seed,
            "distribution": "uniform", "vary": [[k, v[0], v[1]] for k, v in bnd.items()], "initial": [],
            "axes": [], "per_point": 1, "runs_total": runs}, sc, P


def baseline(spec, P, runs):
    """One run at a time: solve_ivp on the lambdified model, the scalar generated law per step."""
    import sympy as sp
    from scipy.integrate import solve_ivp

    from nhgen import runtime
    from nhgen.model.load import load_model
    from nhgen.study import plan

    plant_b = P["plant_b"]
    model = load_model("usv").with_variant(plant_b.data["model"]["variant"])
    psyms = [model.parameters[n].symbol for n in plant_b.param_names]
    f = sp.lambdify((list(model.x), list(model.u), psyms), list(model.rhs), modules="numpy")
    law = runtime.load_bundle("usv", "tracking_smc", "numpy").function("tracking_law").impl
    rhs_gen = plant_b.function("rhs").impl
    x_t, u_t = (0.4, 0.5, 0.5, 0.1, 0.02, 0.1), (0.5, 0.01)
    agree = float(np.max(np.abs(np.array(f(x_t, u_t, P["pvec"]), dtype=float) - np.array(rhs_gen(x_t, u_t, P["pvec"])[0]))))
    pp, lp, x0 = plan.draw(spec, P, 0, runs)
    path, dt = P["path"], 1.0 / 100.0
    nsteps = int(round(20.0 * 100.0))
    times, finals = [], []
    for i in range(runs):
        t0 = time.perf_counter()
        p = tuple(pp[i])
        x = np.array(x0[i])
        # integrals on the surfaces at t = 0 (s affine in I: unit steps)
        tg = tuple(path(0.0))
        s0 = np.array(law(tuple(x), (0.0, 0.0), tg, tuple(lp[i]))[1])
        J = np.array([np.array(law(tuple(x), e, tg, tuple(lp[i]))[1]) - s0 for e in ((1.0, 0.0), (0.0, 1.0))]).T
        I = np.linalg.solve(J, -s0)
        for k in range(nsteps - 1):
            tg = tuple(path(k * dt))
            u, s, e, d, st = law(tuple(x), tuple(I), tg, tuple(lp[i]))
            sol = solve_ivp(lambda _t, y: f(y, u, p), (k * dt, (k + 1) * dt), x, rtol=1e-8, atol=1e-10)
            x = sol.y[:, -1]
            I = I + dt * np.asarray(e)
        times.append(time.perf_counter() - t0)
        finals.append(x)
    return statistics.median(times), times, np.array(finals), agree


def batched_serial(spec, chunk, repeats=3):
    from nhgen.study import plan
    plan.run_chunk(spec, 0, min(chunk, 8))           # warm-up: load the bundles once
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan.run_chunk(spec, 0, chunk)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def cluster(spec, runs, workers, chunk, repeats):
    from nhgen.study import execute
    ts = []
    res = None
    for r in range(repeats):
        s = dict(spec, runs_total=runs, seed=spec["seed"] + 1000 * r + workers)
        t0 = time.perf_counter()
        res = execute.execute(s, chunk, "local", workers, progress=False, info=lambda m: None)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts, res


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    q = args.quick
    n_base = 2 if q else 3
    n_scale = 200 if q else 2000
    n_target = 400 if q else 10_000
    reps = 1 if q else args.repeats
    spec, sc, P = make_spec(n_target)
    out = {"scenario": str(SCENARIO.relative_to(REPO)), "duration_s": sc["duration"], "rate_hz": sc["rate"],
           "varied": [v[0] for v in spec["vary"]], "cores": __import__("os").cpu_count()}
    b_med, b_all, b_final, agree = baseline(spec, P, n_base)
    out["baseline"] = {"method": "solve_ivp RK45 rtol 1e-8 per control step on sympy.lambdify rhs, scalar "
                                 "generated law per step", "runs": n_base, "median_s_per_run": b_med,
                       "all_s": b_all, "runs_per_s": 1.0 / b_med, "lambdify_vs_generated_rhs_max_abs": agree}
    from nhgen.study import plan
    ref = plan.run_chunk(spec, 0, n_base)
    out["baseline"]["final_state_max_abs_diff_vs_batched"] = float(np.max(np.abs(ref["final_state"] - b_final)))
    chunks = {}
    for c in ((40, 200) if q else (40, 157, 500, 1250)):
        t = batched_serial(spec, c, repeats=reps)
        chunks[str(c)] = {"median_s": t, "runs_per_s": c / t}
    out["batched_one_process"] = chunks
    from nhgen.study.cli import DEFAULT_CHUNK_MAX
    rule = lambda runs, w: min(DEFAULT_CHUNK_MAX, math.ceil(runs / (4 * w)))   # noqa: E731 - the CLI's default
    scale = {}
    for w in (1, 2):
        med, allt, _ = cluster(spec, n_scale, w, rule(n_scale, w), reps)
        scale[str(w)] = {"runs": n_scale, "median_s": med, "all_s": allt, "runs_per_s": n_scale / med}
    out["local_cluster_scaling"] = scale
    out["scaling_2_over_1"] = scale["2"]["runs_per_s"] / scale["1"]["runs_per_s"]
    med, allt, res = cluster(spec, n_target, 2, rule(n_target, 2), 1)
    out["target"] = {"runs": n_target, "workers": 2, "chunk": rule(n_target, 2), "wall_s_including_cluster_start": med,
                     "target_s": 60.0, "met": med <= 60.0, "runs_per_s": n_target / med,
                     "success_rate": float(np.mean(res["converged"] & ~res["failed"]))}
    out["speedup_vs_baseline"] = out["target"]["runs_per_s"] / out["baseline"]["runs_per_s"]
    out["speedup_target"] = 200.0
    out["speedup_met"] = out["speedup_vs_baseline"] >= 200.0
    # 64 cores: 10,000 runs in chunks of ceil(10000 / 64) = 157 (one wave) or 40 (four waves of 64)
    t157, t40 = chunks.get("157", chunks.get("200"))["median_s"], chunks["40"]["median_s"]
    out["prediction_64_cores"] = {
        "runs": 10_000,
        "chunk_157_one_wave_s": t157, "chunk_40_four_waves_s": 4 * t40,
        "note": "compute only, from the per-chunk times measured here on one core; add scheduler start-up and "
                "about 1 ms of scheduling per task",
    }
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
