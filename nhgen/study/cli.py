"""``nhgen study montecarlo SCENARIO`` and ``nhgen study sweep SCENARIO``.

SCENARIO is a scenario file (:mod:`nhgen.sim.generic`).  Monte Carlo: each
run draws the varied plant parameters within their declared uncertainty
(``--vary``, ``--distribution``, ``--scale``, ``--bound``) and optionally
perturbs initial states (``--initial STATE=PLUSMINUS``); the controller keeps
its nominal values.  Sweep: one or two ``--param NAME=LO:HI:N`` axes (a
plant parameter, a gain of the law with ``gain.NAME`` or a name only the law
has, or ``initial.STATE``), ``--runs`` runs per grid point (with ``--vary``,
random plant parameters at every point).

Output: a summary on stdout, ``--json FILE`` (the summary), ``--plot FILE``
(PNG), ``--out DIR`` (``results.npz``, ``summary.json``, ``worst/run_*.toml``
replayable with ``nhgen simulate``, ``chunks/`` for resuming; Parquet
``results.parquet`` too when pyarrow is installed).  Exit code 0 when the
study ran (whatever its success rate), 2 on bad input.
"""
from __future__ import annotations

import io
import math
import os
import tomllib
from pathlib import Path

import numpy as np

from ..errors import ArgumentError
from ..fileio import atomic_write_bytes, atomic_write_text, check_output_paths, check_writable, write_json
from ..sim.output import nonnegative_int, positive_float, positive_int

DEFAULT_CHUNK_MAX = 2500


def _pairs(items, option) -> dict[str, float]:
    out = {}
    for it in items or []:
        for part in str(it).split(","):
            name, eq, val = part.partition("=")
            try:
                v = float(val)
            except ValueError:
                v = math.nan
            if not eq or not name.strip() or not math.isfinite(v):
                raise ArgumentError(option, f"expected NAME=NUMBER, got {part!r}")
            out[name.strip()] = v
    return out


def _common(p):
    p.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file (nhgen simulate FILE.toml format)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument("--vary", default=None, metavar="NAMES",
                   help="plant parameters drawn within their declared uncertainty: m11,m22,... or all")
    p.add_argument("--distribution", choices=("uniform", "normal"), default="uniform",
                   help="uniform on nominal +- bound, or normal with the bound at 3 sigma, truncated there")
    p.add_argument("--scale", type=positive_float, default=1.0, help="fraction of the declared bounds, in (0, 1] (default 1)")
    p.add_argument("--bound", action="append", metavar="NAME=PLUSMINUS",
                   help="half-width of a varied parameter instead of the model's uncertainty")
    p.add_argument("--initial", action="append", metavar="STATE=PLUSMINUS",
                   help="initial state drawn uniformly within +- this of the scenario's (units of the state)")
    p.add_argument("--scheduler", default="local",
                   help="local (a LocalCluster, default), none (this process, no Dask) or tcp://HOST:PORT")
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                   help="LocalCluster worker processes (default: this machine's cores)")
    p.add_argument("--chunk", type=positive_int, default=None, help="runs per Dask task (default: runs / "
                   f"(4 x workers), at most {DEFAULT_CHUNK_MAX})")
    p.add_argument("--retries", type=nonnegative_int, default=2, help="retries of a failed task (default 2)")
    p.add_argument("--timeout", type=positive_float, default=10.0, help="seconds to reach --scheduler (default 10)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="results folder: results.npz, summary.json, worst runs as scenario files, chunks to resume")
    p.add_argument("--worst", type=nonnegative_int, default=5, help="worst runs reported and written (default 5)")
    p.add_argument("--json", metavar="FILE", default=None, help="write the summary as JSON")
    p.add_argument("--plot", metavar="FILE", default=None, help="write a PNG figure")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def register(subparsers) -> None:
    p = subparsers.add_parser("study", help="robustness studies: Monte Carlo and parameter sweeps on Dask")
    sub = p.add_subparsers(dest="study", metavar="KIND", parser_class=type(p))
    sub.required = True
    mc = sub.add_parser("montecarlo", help="runs with the plant's parameters drawn within their bounds")
    _common(mc)
    mc.add_argument("--runs", type=positive_int, default=1000, help="number of runs (default 1000)")
    mc.set_defaults(func=cmd_study, kind="montecarlo")
    sw = sub.add_parser("sweep", help="a grid over one or two parameters, gains or initial states")
    _common(sw)
    sw.add_argument("--param", action="append", metavar="NAME=LO:HI:N", required=True,
                    help="a sweep axis (give one or two)")
    sw.add_argument("--runs", type=positive_int, default=1, help="runs per grid point (default 1)")
    sw.set_defaults(func=cmd_study, kind="sweep")


def build_spec(args, sc, P) -> dict:
    from . import plan

    vary = [] if args.vary is None else [v.strip() for v in args.vary.split(",") if v.strip()]
    if args.vary is not None and not vary:
        raise ArgumentError("--vary", "empty list")
    if args.scale > 1:
        raise ArgumentError("--scale", f"{args.scale:g} would draw outside the declared bounds; use --bound "
                                       "NAME=PLUSMINUS for a wider study")
    bounds = _pairs(args.bound, "--bound")
    bnd = plan.parameter_bounds(P, vary, bounds, args.scale, sc["file"]) if vary else {}
    if bounds and not vary:
        raise ArgumentError("--bound", "needs --vary")
    init = _pairs(args.initial, "--initial")
    for s, pm in init.items():
        if s not in P["states"]:
            raise ArgumentError("--initial", f"{s!r} is not a state of {P['plant_b'].model} ({', '.join(P['states'])})")
        if pm <= 0:
            raise ArgumentError("--initial", f"{s}: the half-width must be positive, got {pm:g}")
    axes, per = [], 1
    runs = args.runs
    if args.kind == "sweep":
        if len(args.param) > 2:
            raise ArgumentError("--param", f"one or two axes, got {len(args.param)}")
        for text in args.param:
            name, lo, hi, n = plan.parse_axis(text)
            kind, base, _ = plan.resolve_axis(P, name)
            if kind == "plant" and lo <= 0 < P["plant_b"].params()[base]:
                raise ArgumentError("--param", f"{base} from {lo:g}: a non-positive "
                                               f"{P['plant_b'].symbols.get(base, {}).get('doc', base)}")
            if any(a[1] == base and a[0] == kind for a in axes):
                raise ArgumentError("--param", f"{name} given twice")
            axes.append([kind, base, lo, hi, n])
        points = int(np.prod([a[4] for a in axes]))
        if points > plan.MAX_GRID:
            raise ArgumentError("--param", f"{points} grid points; the limit is {plan.MAX_GRID}")
        per = runs
        runs = points * per
    if runs > plan.MAX_RUNS:
        raise ArgumentError("--runs", f"{runs} runs; the limit is {plan.MAX_RUNS}")
    import hashlib

    from .. import project
    # what the runs depend on besides the options: the scenario file's text and the generated code (the
    # modules' manifest hashes), so that a resumed study never mixes chunks of an edited file or law
    content = {"scenario_sha256": hashlib.sha256(Path(sc["file"]).read_bytes()).hexdigest(),
               "plant_sha256": P["plant_b"].module.MANIFEST_SHA256, "law_sha256": P["law_b"].module.MANIFEST_SHA256}
    return {"kind": args.kind, "scenario": str(Path(sc["file"]).resolve()), "root": str(project.current().root),
            **content,
            "seed": args.seed, "distribution": args.distribution,
            "vary": [[k, v[0], v[1]] for k, v in bnd.items()], "initial": [[s, pm] for s, pm in init.items()],
            "axes": axes, "per_point": per, "runs_total": runs}


def cmd_study(args) -> int:
    from ..sim import generic
    from . import execute, report

    check_output_paths({"--plot": args.plot, "--json": args.json})
    if args.out is not None:
        if not str(args.out).strip():
            raise ArgumentError("--out", "empty folder name")
        check_writable(Path(args.out) / "summary.json", "--out")
    sc = generic.load_scenario(args.scenario)
    P = generic.prepare(sc)
    spec = build_spec(args, sc, P)
    if args.scheduler not in ("local", "none") and "://" not in args.scheduler:
        raise ArgumentError("--scheduler", f"expected local, none or tcp://HOST:PORT, got {args.scheduler!r}")
    total = spec["runs_total"]
    chunk = args.chunk or max(1, min(DEFAULT_CHUNK_MAX, math.ceil(total / (4 * args.workers))))
    res = execute.execute(spec, chunk, args.scheduler, args.workers, args.out, args.retries, args.timeout,
                          progress=not args.quiet, info=(lambda m: None) if args.quiet else print)
    summary = report.summarize(spec, P, res, worst=args.worst)
    summary["chunk"] = chunk
    summary["scheduler"] = args.scheduler
    if args.out is not None:
        out = Path(args.out)
        buf = io.BytesIO()
        np.savez_compressed(buf, **res)
        atomic_write_bytes(out / "results.npz", buf.getvalue(), "--out")
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            pass
        else:
            cols = {k: v for k, v in res.items() if v.ndim == 1}
            for k, v in res.items():
                if v.ndim == 2:
                    for j in range(v.shape[1]):
                        cols[f"{k}_{j}"] = v[:, j]
            sink = pa.BufferOutputStream()
            pq.write_table(pa.table(cols), sink, compression="zstd")
            atomic_write_bytes(out / "results.parquet", sink.getvalue().to_pybytes(), "--out")
        raw = tomllib.loads(Path(sc["file"]).read_text(encoding="utf-8"))
        pos = {int(r): i for i, r in enumerate(res["index"])}
        for w in summary["worst"]:
            f = out / "worst" / f"run_{w['run']}.toml"
            atomic_write_text(f, report.replay_toml(raw, P, res, pos[w["run"]], w["run"],
                                                    f"{args.kind} {Path(sc['file']).name} seed {args.seed}"), "--out")
            w["replay"] = str(f)
        write_json(out / "summary.json", summary, "--out")
    if args.json:
        write_json(args.json, summary)
    if args.plot:
        from . import plots
        (plots.plot_sweep if args.kind == "sweep" else plots.plot_montecarlo)(summary, P, res, args.plot)
    lo, hi = summary["success_ci95_wilson"]
    rt = summary["distributions"]["reach_time"]
    print(f"{sc['name']}: {args.kind}: {summary['success']}/{summary['runs']} converged "
          f"({100 * summary['success_rate']:.1f} %, 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %), "
          f"{summary['failed']} failed" + (f" ({', '.join(f'{k}: {v}' for k, v in summary['failures'].items())})"
                                           if summary["failures"] else "")
          + (f"; reach time median {rt['median']:.2f} s, max {rt['max']:.2f} s" if rt["count"] else ""))
    for w in summary["worst"][:3]:
        print(f"  worst run {w['run']}: " + ("failed: " + w["reason"] if w["failed"] else
              ("converged, reach " + f"{w['reach_time_s']:.2f} s" if w["success"] else
               f"not converged, max |s|/tol {w['hold_ratio']:.3g}"))
              + ("; " + ", ".join(f"{k}={v:.5g}" for k, v in w["varied"].items()) if w["varied"] else ""))
    return 0
