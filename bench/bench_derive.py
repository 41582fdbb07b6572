"""Time of ``nhgen derive --all``, cold and warm, and of its CSE against ``sympy.cse``.

Prints one JSON object per line (medians over ``--repeats``, each line with the load average
before it):

* ``derive_cold``: ``nhgen derive --all --no-cache --out TMP`` as a subprocess, once per
  ``--jobs`` value, the values interleaved in every repeat: wall seconds, CPU seconds of the
  process and its workers, and whether the tree is byte-identical to the project's generated
  folder (as committed).  ``schedule``: "last derive" (the pool starts the bundles that were
  slowest in the project's last derive first), "none" (a copy of the project without its local
  cache, as a fresh checkout: registry order);
* ``derive_warm``: ``nhgen derive --all --out TMP`` and ``nhgen derive --all --check --out TMP``
  on that tree (nothing changed: every bundle from the local cache);
* ``cse``: per bundle, the first CSE pass of ``nhgen.codegen.expr`` (``sympy.cse`` with the
  preprocessing of ``nhgen.codegen.dag``) against the peer ``sympy.cse(optimizations="basic",
  order="canonical")`` on the same prepared expressions, timed interleaved, SymPy's cache cleared
  before each, and whether the two results are identical;
* ``flatten``: per bundle, the whole ``_cse_factored`` (two CSE passes and the factoring)
  against the same code with SymPy's own ``"basic"`` preprocessing, identical or not;
* ``summary``: totals and ratios.

    .venv/bin/python bench/bench_derive.py [--repeats 3] [--jobs 1,2] [--no-peer] [--no-cli]

The machine may be shared: wall times are noisy; compare the ratios measured in one run.
"""
from __future__ import annotations

import argparse
import contextlib
import filecmp
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _load() -> float:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return -1.0


def _emit(obj: dict) -> None:
    print(json.dumps(obj, sort_keys=True), flush=True)


def _nhgen_cmd() -> list[str]:
    return [sys.executable, "-m", "nhgen.cli"]


def _run(args: list[str]) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall and CPU seconds (this child and its workers) of one ``nhgen`` run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(_nhgen_cmd() + args, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, p


def _same_tree(a: Path, b: Path) -> bool:
    """Whether two generated trees hold the same files, byte for byte (local cache and Python
    byte code aside)."""
    def files(root):
        return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                      if p.is_file() and not p.name.startswith(".") and "__pycache__" not in p.parts)
    fa, fb = files(a), files(b)
    return fa == fb and all(filecmp.cmp(a / r, b / r, shallow=False) for r in fa)


def bench_cli(repeats: int, jobs_list: list[int]) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="nhgen-bench-derive-"))
    out: dict = {}
    try:
        from nhgen import project
        from nhgen.derive import CACHE

        committed = project.current().generated
        # a copy of the project without the local derive cache: a fresh checkout, whose pool
        # has no times of a last derive to schedule by
        fresh = tmp / "fresh-project"
        shutil.copytree(project.current().root, fresh, symlinks=True, ignore=shutil.ignore_patterns(
            ".git", ".venv", "__pycache__", CACHE, "tests", "docs", "bench", "nhgen"))
        variants = [(j, "last derive") for j in jobs_list] + [(j, "none") for j in jobs_list if j > 1]
        ref = None
        cold = {v: [] for v in variants}
        same = {v: True for v in variants}
        for r in range(repeats):
            for v in variants:
                j, schedule = v
                d = tmp / f"cold-{j}-{r}"
                where = [] if schedule != "none" else ["--project", str(fresh)]
                wall, cpu, p = _run(where + ["derive", "--all", "--no-cache", "--out", str(d), "--jobs", str(j)])
                if p.returncode != 0:
                    sys.exit(f"bench_derive: nhgen derive failed (exit {p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
                cold[v].append((wall, cpu))
                same[v] = same[v] and _same_tree(committed, d)
                if ref is None:
                    ref = d
                else:
                    shutil.rmtree(d)
        for v in variants:
            walls = [w for w, _ in cold[v]]
            cpus = [c for _, c in cold[v]]
            rec = {"bench": "derive_cold", "jobs": v[0], "schedule": v[1], "load": _load(), "runs": len(walls),
                   "wall_s_median": round(statistics.median(walls), 2),
                   "wall_s": [round(w, 2) for w in walls],
                   "cpu_s_median": round(statistics.median(cpus), 2),
                   "identical_to_committed": same[v]}
            _emit(rec)
            out[f"cold_jobs_{v[0]}" + ("_no_schedule" if v[1] == "none" else "")] = rec
        for label, extra in (("derive", []), ("derive_check", ["--check"])):
            walls, cpus, derived = [], [], 0
            for _ in range(repeats):
                wall, cpu, p = _run(["derive", "--all", "--out", str(ref)] + extra)
                if p.returncode != 0:
                    sys.exit(f"bench_derive: nhgen derive {' '.join(extra)} failed (exit {p.returncode})")
                derived += p.stderr.count(" ops, ")
                walls.append(wall)
                cpus.append(cpu)
            rec = {"bench": "derive_warm", "command": label, "load": _load(), "runs": repeats,
                   "wall_s_median": round(statistics.median(walls), 2),
                   "cpu_s_median": round(statistics.median(cpus), 2),
                   "bundles_derived": derived}
            _emit(rec)
            out[f"warm_{label}"] = rec
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _functions():
    """(bundle key, [prepared output expressions per function]) of every registered bundle."""
    from nhgen.codegen.expr import _prepare
    from nhgen.laws import registry

    for model, bundles in registry().items():
        for bname, fn in bundles.items():
            b = fn()
            yield f"{model}/{bname}", [[_prepare(e) for o in f.outputs for e in o.exprs] for f in b.functions]


def bench_peer(repeats: int) -> dict:
    import sympy as sp
    from sympy.core.cache import clear_cache

    import nhgen.codegen.expr as X
    from nhgen.codegen.dag import memoised

    def first_pass_nhgen(exprs):
        with memoised() as opts:
            return sp.cse(exprs, symbols=sp.numbered_symbols("_tmpc"), optimizations=opts, order="canonical")

    def first_pass_sympy(exprs):
        return sp.cse(exprs, symbols=sp.numbered_symbols("_tmpc"), optimizations="basic", order="canonical")

    def flatten_nhgen(exprs):
        return X._cse_factored(exprs, sp.numbered_symbols("_tmpc"))

    def flatten_sympy(exprs):
        saved = X.memoised
        X.memoised = lambda: contextlib.nullcontext("basic")
        try:
            return X._cse_factored(exprs, sp.numbered_symbols("_tmpc"))
        finally:
            X.memoised = saved

    def timed(fn, fexprs):
        clear_cache()
        t0 = time.perf_counter()
        res = [fn(e) for e in fexprs]
        return time.perf_counter() - t0, res

    tot = {"cse_nhgen": 0.0, "cse_sympy": 0.0, "flatten_nhgen": 0.0, "flatten_sympy": 0.0}
    all_same = True
    for key, fexprs in _functions():
        for kind, ours, peer in (("cse", first_pass_nhgen, first_pass_sympy),
                                 ("flatten", flatten_nhgen, flatten_sympy)):
            ts_ours, ts_peer, same = [], [], True
            for _ in range(repeats):
                t, r_ours = timed(ours, fexprs)
                ts_ours.append(t)
                t, r_peer = timed(peer, fexprs)
                ts_peer.append(t)
                same = same and sp.srepr(r_ours) == sp.srepr(r_peer)
            mo, mp = statistics.median(ts_ours), statistics.median(ts_peer)
            all_same = all_same and same
            tot[f"{kind}_nhgen"] += mo
            tot[f"{kind}_sympy"] += mp
            _emit({"bench": kind, "bundle": key, "functions": len(fexprs), "load": _load(), "runs": repeats,
                   "nhgen_s_median": round(mo, 3),
                   ("sympy_cse_s_median" if kind == "cse" else "sympy_basic_s_median"): round(mp, 3),
                   "speedup": round(mp / mo, 1) if mo > 0 else None, "identical": same})
    return {"cse_nhgen_s": round(tot["cse_nhgen"], 2), "cse_sympy_s": round(tot["cse_sympy"], 2),
            "flatten_nhgen_s": round(tot["flatten_nhgen"], 2), "flatten_sympy_basic_s": round(tot["flatten_sympy"], 2),
            "cse_speedup": round(tot["cse_sympy"] / tot["cse_nhgen"], 1),
            "flatten_speedup": round(tot["flatten_sympy"] / tot["flatten_nhgen"], 1),
            "identical": all_same}


def _jobs_arg(text: str) -> list[int]:
    try:
        jobs = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}")
    if not jobs or any(j < 1 for j in jobs):
        raise argparse.ArgumentTypeError("every value must be at least 1")
    return jobs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per measurement (median; default 3)")
    ap.add_argument("--jobs", type=_jobs_arg, default=[1, 2], help="worker counts for the cold runs (default 1,2)")
    ap.add_argument("--no-peer", action="store_true", help="skip the in-process CSE comparison with sympy.cse")
    ap.add_argument("--no-cli", action="store_true", help="skip the nhgen derive runs")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    summary: dict = {"bench": "summary", "load_start": _load(), "cpus": os.cpu_count()}
    if not args.no_cli:
        cli = bench_cli(args.repeats, args.jobs)
        summary.update({k: v["wall_s_median"] for k, v in cli.items()})
    if not args.no_peer:
        summary.update(bench_peer(args.repeats))
    summary["load_end"] = _load()
    _emit(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
