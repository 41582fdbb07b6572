"""``nhgen simulate usv-cascade``: the predictive sliding-mode cascade (thesis Chapter 5).

``--target line|circle --objective itse|time|energy [--constrained --horizon S --outer-period S
--predict-period S --blocks N --iterations N --first-iterations N --method gn|es --vm --saturate|--unlimited --candidates N --seed N
--duration S --bound NAME=LO,HI --plot FILE --json FILE --quiet]``.  Runs the cascade and
the fixed-gain SMC (the controller file's gains) on the same plant; prints the costs; exit code 0
when the cascade's tracking error stays within the scenario's tracking tolerance over the last
``hold`` seconds, 1 when not, 2 on bad input.
"""
from __future__ import annotations

import math
import sys

import numpy as np

from ..errors import ArgumentError
from ..sim.output import (
    add_output_arguments,
    check_output_paths,
    exit_code,
    new_figure,
    save_figure,
    write_json_result,
)
from .core import DEFAULT_TUNED, METHODS, TARGETS, check_objective, simulate


def _number(text, arg):
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ArgumentError(arg, f"expected a number of seconds, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ArgumentError(arg, f"must be a positive number of seconds, got {text}")
    return v


def _integer(text, arg, lo):
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise ArgumentError(arg, f"expected an integer, got {text!r}") from None
    if v < lo:
        raise ArgumentError(arg, f"must be >= {lo}, got {v}")
    return v


def parse_bounds(items) -> dict:
    out = {}
    for item in items or []:
        name, sep, rest = item.partition("=")
        parts = rest.split(",")
        try:
            lo, hi = (float(p) for p in parts)
        except ValueError:
            raise ArgumentError("--bound", f"expected NAME=LO,HI, got {item!r}") from None
        if not sep:
            raise ArgumentError("--bound", f"expected NAME=LO,HI, got {item!r}")
        out[name.strip()] = (lo, hi)
    return out


def plot(report, ser, path):
    c, f = ser["cascade"], ser["fixed"]
    fig, ax = new_figure(3, 2, figsize=(12.0, 12.0))
    a = ax[0][0]
    a.plot(c["x"][:, 0], c["x"][:, 1], label="cascade path")
    a.plot(f["x"][:, 0], f["x"][:, 1], "--", label="fixed-gain SMC path")
    a.plot(c["target"][:, 0], c["target"][:, 1], ":", color="k", label="target")
    a.set_xlabel("x (m)"); a.set_ylabel("y (m)"); a.set_aspect("equal", adjustable="datalim")
    a.set_title(f"{report['scenario']}: paths")
    a = ax[0][1]
    a.semilogy(c["t"], np.maximum(c["e"], 1e-9), label="cascade |e|")
    a.semilogy(f["t"], np.maximum(f["e"], 1e-9), "--", label="fixed-gain SMC |e|")
    a.axhline(ser["eps"], color="k", ls=":", label=f"tube {ser['eps']:g} m")
    a.set_xlabel("time (s)"); a.set_ylabel("distance to the target (m, floor 1e-9)")
    a.set_title("true tracking error")
    units = {"f": "N", "T": "N m"}
    for i, n in enumerate(ser["inputs"]):
        a = ax[1][i]
        a.step(c["t"], c["u"][:, i], where="post", label=f"cascade {n}")
        a.step(f["t"], f["u"][:, i], "--", where="post", label=f"fixed-gain SMC {n}")
        lim = ser.get("limits")
        if lim is not None:
            kind = "constraint" if report["constrained"] else "limit"
            a.hlines([-lim[i], lim[i]], c["t"][0], c["t"][-1], colors="r", linestyles=":",
                     label=f"{n} {kind} +-{lim[i]:g} {units.get(n, '')}")
        a.set_xlabel("time (s)"); a.set_ylabel(f"{n} ({units.get(n, '1')})"); a.set_title(f"input {n}")
    a = ax[2][0]
    ev = report["applied_parameters"]
    for n in ser["tuned"]:
        v = np.array(ev[n]) / report["nominal"][n]
        a.step(ev["t"] + [report["duration_s"]], list(v) + [v[-1]], where="post", label=f"{n} / {report['nominal'][n]:g}")
    a.set_yscale("log")
    a.set_xlabel("time (s)"); a.set_ylabel("parameter / nominal (1)"); a.set_title("parameter evolution")
    a = ax[2][1]
    o = report["objective"]
    rc, rf = ser["running_cost"]["cascade"][o], ser["running_cost"]["fixed"][o]
    with np.errstate(all="ignore"):
        ratio = np.where(rf > 0, rc / rf, np.nan)
    a.plot(c["t"], ratio, label=f"running {o} cost, cascade / fixed-gain SMC")
    pe = report["parameter_evolution"]
    pt = [(t, pc / pn) for t, pc, pn in zip(pe["t"], pe["predicted_cost"], pe["predicted_cost_nominal"])
          if pc is not None and pn]
    if pt:
        a.plot([p[0] for p in pt], [p[1] for p in pt], "o", ms=3,
               label="predicted horizon cost, chosen / nominal gains")
    a.axhline(1.0, color="k", ls=":", label="fixed-gain SMC (1)")
    a.set_xlabel("time (s)"); a.set_ylabel("normalised cost (1)"); a.set_title("normalised cost function values")
    for row in ax:
        for a in row:
            a.grid(True, alpha=0.3)
            a.legend(loc="best", fontsize="small")
    save_figure(fig, path)


def cmd_cascade(args) -> int:
    if args.unlimited and (args.saturate or args.constrained):
        raise ArgumentError("--unlimited", "leaves the propeller limits out; it cannot go with "
                            + ("--saturate" if args.saturate else "--constrained"))
    # the boat's propeller limits are on by default: clipped on the plant and in the law, or, with
    # --constrained, constraints of the outer problem; --unlimited is the unclipped Chapter 3 loop
    saturate = args.saturate or not (args.constrained or args.unlimited)
    check_objective(args.target, args.objective, args.constrained, args.saturate)
    if args.method not in METHODS:
        raise ArgumentError("--method", f"unknown method {args.method!r} (known: {', '.join(METHODS)})")
    horizon = _number(args.horizon, "--horizon")
    period = _number(args.outer_period, "--outer-period")
    duration = None if args.duration is None else _number(args.duration, "--duration")
    predict = None if args.predict_period is None else _number(args.predict_period, "--predict-period")
    candidates = _integer(args.candidates, "--candidates", 8)
    seed = _integer(args.seed, "--seed", 0)
    blocks = _integer(args.blocks, "--blocks", 1)
    iterations = _integer(args.iterations, "--iterations", 1)
    first = _integer(args.first_iterations, "--first-iterations", 1)
    bounds = parse_bounds(args.bound)
    check_output_paths(args)
    quiet = args.quiet or not sys.stderr.isatty()

    def progress(k, n):
        if not quiet:
            print(f"\rnhgen simulate usv-cascade: {100 * k // n}%", end="" if k < n else "\n", file=sys.stderr)

    report, ser = simulate(args.target, args.objective, horizon, period, duration, candidates, seed, bounds,
                           DEFAULT_TUNED, progress, saturate, predict, method=args.method, blocks=blocks,
                           iterations=iterations, constrained=args.constrained, compile=not args.vm,
                           first_iterations=first)
    if args.json:
        write_json_result(args.json, report)
    if args.plot:
        plot(report, ser, args.plot)
    c, f = report["cascade"], report["fixed_gain_smc"]
    o = args.objective

    def reach(v):
        return f"{v:.2f} s" if v is not None else "not reached"
    print(f"{report['scenario']}: {'converged' if report['converged'] else 'NOT converged'}; "
          f"{o} cost {c['cost'][o]:.4g} (fixed-gain SMC {f['cost'][o]:.4g}, ratio {report['cost_ratio'][o]:.3f}); "
          f"reach time {reach(c['reach_time_s'])} (fixed {reach(f['reach_time_s'])}); "
          f"outer update median {report['solve_time_ms']['median']:.1f} ms ({report['prediction_backend_note']})"
          + (f"; failed updates {report['failed_updates']} (last parameters kept)" if report["failed_updates"] else "")
          + ("" if "input_limits_hold_on_true_run" not in report or not args.constrained else
             f"; input limits {'hold' if report['input_limits_hold_on_true_run'] else 'EXCEEDED'} on the run "
             f"(peak / limit {', '.join(f'{v:.3f}' for v in report['peak_input_over_limit'])})"))
    return exit_code(report["converged"])


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("usv-cascade", help="predictive sliding-mode cascade (Chapter 5): SMC parameters "
                                                  "chosen on line over a horizon")
    p.add_argument("--target", default="line", help=f"target path ({', '.join(TARGETS)}); default line")
    p.add_argument("--objective", default="itse", help="outer objective: itse, time, energy (circle: itse, time, "
                                                       "energy; line: itse, itse --constrained, time); default itse")
    p.add_argument("--horizon", default="3.0", help="prediction horizon (s, a whole number of prediction steps); "
                                                    "default 3")
    p.add_argument("--outer-period", default="0.5", help="period of the outer update (s, a whole multiple of the "
                                                         "control period); default 0.5")
    p.add_argument("--constrained", action="store_true", help="the propeller limits f_max, T_max as path "
                   "constraints of the outer problem (plant and law unclipped; line target, itse)")
    p.add_argument("--method", default="gn", help="outer solver: gn (Gauss-Newton on the compiled CasADi closed "
                                                  "loop) or es (candidate search on the batched numpy rollout); "
                                                  "default gn")
    p.add_argument("--blocks", default="1", help="parameter blocks over the horizon (gn); default 1")
    p.add_argument("--iterations", default="2", help="Gauss-Newton iterations per outer update; default 2")
    p.add_argument("--first-iterations", default="10", help="Gauss-Newton iterations of the first update (the "
                                                              "boat at rest before the run); default 10")
    p.add_argument("--vm", action="store_true", help="evaluate the prediction on the CasADi virtual machine "
                                                     "instead of compiling it to C")
    p.add_argument("--saturate", action="store_true", help="propeller limits f_max, T_max on the plant and in the "
                                                            "law (the _saturated scenario files); the default "
                                                            "unless --constrained or --unlimited")
    p.add_argument("--unlimited", action="store_true", help="plant and law without the propeller limits (the "
                                                             "unclipped Chapter 3 loop; the forces can exceed the "
                                                             "limits by far)")
    p.add_argument("--predict-period", default=None, help="step of the prediction (s, a whole multiple of the "
                                                           "control period); default the control period")
    p.add_argument("--duration", default=None, help="run duration (s); default that of the scenario file")
    p.add_argument("--candidates", default="32", help="candidate parameter sets per update of --method es "
                                                      "(8-512); default 32")
    p.add_argument("--seed", default="0", help="seed of the candidate samples; default 0")
    p.add_argument("--bound", action="append", metavar="NAME=LO,HI",
                   help="search interval of a tuned parameter (default nominal/10 to 10 nominal, within the "
                        "declared interval, containing the nominal value)")
    add_output_arguments(p)
    p.set_defaults(func=cmd_cascade)
