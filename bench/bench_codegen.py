"""Throughput of the generated code against a baseline measured in the same run.

Prints one JSON object per law (``--law model/bundle/function`` filters):
scalar numpy evals/s vs ``sympy.lambdify`` (numpy, no CSE) on the spec's
expressions; batched numpy states/s; CasADi evals/s (one call per state);
ARMv4T instructions per call (Unicorn, ARM925T) and code size of the bundle
object (arm-none-eabi-size).  Medians over repeats.  The machine is shared:
figures are noisy.
"""
from __future__ import annotations

import argparse
import json
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import sympy as sp

from nhgen import GENERATED_DIR
from nhgen.codegen import load_casadi, load_numpy
from nhgen.laws import registry
from nhgen.verify import arm
from nhgen.verify.compare import build_c, sample, split_args


def _median_rate(fn, calls, repeats=5):
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        rates.append(calls / (time.perf_counter() - t0))
    return statistics.median(rates)


def bench_function(bundle, spec, n_scalar=2000, n_batch=100_000, exe=None):
    rng = np.random.default_rng(0)
    X = sample(spec, n_scalar, rng)
    args = split_args(spec, X)
    rows = [[a[i].tolist() for a in args] for i in range(n_scalar)]
    scal = getattr(load_numpy(bundle.model, bundle.name), spec.name)
    batch = getattr(load_numpy(bundle.model, bundle.name, batch=True), spec.name)
    cas = getattr(load_casadi(bundle.model, bundle.name), spec.name)
    exprs = [e for o in spec.outputs for e in o.exprs]
    lam = sp.lambdify(spec.input_symbols, exprs, modules="numpy")
    flat = [list(X[i]) for i in range(n_scalar)]

    def run_scalar():
        for r in rows:
            scal(*r)

    def run_lambdify():
        with np.errstate(all="ignore"):
            for r in flat:
                lam(*r)

    XB = sample(spec, n_batch, rng)
    argsb = split_args(spec, XB)
    res = {
        "law": f"{bundle.model}/{bundle.name}/{spec.name}",
        "numpy_scalar_evals_per_s": _median_rate(run_scalar, n_scalar),
        "lambdify_numpy_evals_per_s": _median_rate(run_lambdify, n_scalar // 4, repeats=3) if n_scalar else None,
        "numpy_batch_states_per_s": _median_rate(lambda: batch(*argsb), n_batch, repeats=3),
        "casadi_evals_per_s": _median_rate(lambda: [cas(*[a[i] for a in args]) for i in range(500)], 500, 3),
    }
    res["scalar_vs_lambdify"] = res["numpy_scalar_evals_per_s"] / res["lambdify_numpy_evals_per_s"]
    if exe is not None:
        uc = arm.UnicornCaller(exe)
        counts = []
        from nhgen.codegen.backends.c.render import c_names
        cname = c_names(bundle)["functions"][spec.name]
        for i in range(20):
            blobs = [struct.pack(f"<{a.shape[1]}f", *a[i]) for a in args]
            outs = [4 * len(o.exprs) for o in spec.outputs]
            _, _, n = uc.call(cname, blobs, outs)
            counts.append(n)
        res["armv4t_instructions_per_call_median"] = statistics.median(counts)
        res["armv4t_unaligned_accesses"] = len(uc.unaligned)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--law", help="model/bundle/function filter (prefix match)")
    ap.add_argument("--no-arm", action="store_true")
    a = ap.parse_args(argv)
    for model, bundles in registry().items():
        for bname, fn in bundles.items():
            if a.law and not f"{model}/{bname}".startswith(a.law.split("/")[0]) and not a.law.startswith(f"{model}/{bname}"):
                continue
            bundle = fn()
            exe = None
            size = None
            with tempfile.TemporaryDirectory() as tmp:
                if not a.no_arm:
                    exe = build_c(bundle, GENERATED_DIR, Path(tmp), "arm")
                    obj = Path(tmp) / f"{bname}.arm.o"
                    size = arm.code_size(obj)
                for spec in bundle.functions:
                    key = f"{model}/{bname}/{spec.name}"
                    if a.law and not key.startswith(a.law):
                        continue
                    r = bench_function(bundle, spec, exe=exe)
                    if size:
                        r["armv4t_bundle_object_size"] = size
                    print(json.dumps(r, sort_keys=True))
                    sys.stdout.flush()


if __name__ == "__main__":
    main()
