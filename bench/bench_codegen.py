"""Throughput of the generated code against a baseline measured in the same run.

Prints one JSON object per law (``--law model/bundle/function`` filters):
scalar numpy evals/s vs ``sympy.lambdify`` (numpy, no CSE) on the spec's
expressions; batched numpy states/s; CasADi evals/s (one call per state);
ARMv4T instructions per call (Unicorn, ARM925T) and code size of the bundle
object (arm-none-eabi-size).  Medians over repeats.  The machine is shared:
figures are noisy.

Host C: the generated function and a naive baseline are timed in the same C
loop harness (``gcc -O2 -ffp-contract=off``, ns per call, median of repeats).
The naive baseline is SymPy's ``ccode`` of the spec's expressions as written
(no CSE, no simplification, ``pow()`` for every power), one function per output
component, with ``guard``/``sat``/``spow`` as small inline helpers; it computes
no status.  Two variants: ``naive_double`` (plain ``ccode``: double, libm) and
``naive_float`` (``ccode`` with ``type_aliases={real: float32}``: ``sinf``/``powf``
and ``F`` literals, compiled with ``-fsingle-precision-constant``) -- the fair
comparison for the float-only NXT code.  On ARMv4T both baselines link newlib's
libm (soft-float); instructions per call and ``.text`` of the baseline object
(excluding libm) are reported next to the generated code's.
"""
from __future__ import annotations

import argparse
import subprocess
import json
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import sympy as sp

from nhgen import project

GENERATED_DIR = project.current().generated
from nhgen.runtime import load_casadi, load_numpy
from nhgen.laws import registry
from nhgen.verify import arm
from nhgen.verify.compare import build_c, c_arg_arrays, sample, split_args


def _median_rate(fn, calls, repeats=5):
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        rates.append(calls / (time.perf_counter() - t0))
    return statistics.median(rates)


NAIVE_HELPERS = """#include <math.h>
static inline {t} naive_guard({t} d, {t} e) {{ return {fabs}(d) >= e ? d : (d >= 0 ? e : -e); }}
static inline {t} naive_sat({t} z) {{ return z > 1 ? 1 : (z < -1 ? -1 : z); }}
static inline {t} naive_spow({t} z, {t} p) {{ return z > 0 ? {pow}(z, p) : (z < 0 ? -{pow}(-z, p) : z); }}
"""


def naive_c(spec, variant: str) -> str:
    """SymPy ``ccode`` of the spec's expressions, unsimplified and un-CSE'd (the baseline).

    Same pointer calling convention as the generated function (parameter structs are
    arrays of floats), so one harness times both; returns 0 (no status)."""
    from sympy.codegen.ast import float32, real
    from nhgen.codegen.expr import input_names

    kw = dict(user_functions={"guard": "naive_guard", "sat": "naive_sat", "spow": "naive_spow"})
    t = "double"
    if variant == "float":
        kw["type_aliases"] = {real: float32}
        t = "float"
    names = input_names(spec)
    lines = [NAIVE_HELPERS.format(t=t, fabs="fabsf" if t == "float" else "fabs",
                                  pow="powf" if t == "float" else "pow")]
    params = [f"const float *{a.name}" for a in spec.inputs] + [f"float *o_{o.name}" for o in spec.outputs]
    lines.append(f"int naive_{spec.name}({', '.join(params)})\n{{")
    for a in spec.inputs:
        for k, sym in enumerate(a.symbols):
            lines.append(f"    const {t} {names[sym]} = {a.name}[{k}];")
    ren = {sym: sp.Symbol(names[sym]) for sym in spec.input_symbols}
    for o in spec.outputs:
        for k, e in enumerate(o.exprs):
            lines.append(f"    o_{o.name}[{k}] = (float)({sp.ccode(e.xreplace(ren), **kw)});")
    lines.append("    return 0;\n}")
    return "\n".join(lines) + "\n"


LOOP_C = r"""#include <stdio.h>
#include <stdlib.h>
#include <time.h>
{decl}
int main(int argc, char **argv)
{{
    int n = atoi(argv[2]), reps = atoi(argv[3]), inner = atoi(argv[4]);
    float *in = malloc(sizeof(float) * (size_t)n * {width});
    FILE *fh = fopen(argv[1], "rb");
    if (!fh || fread(in, sizeof(float), (size_t)n * {width}, fh) != (size_t)n * {width}) return 1;
    fclose(fh);
    {outs}
    volatile float sink = 0.0F;
    for (int r = 0; r < reps; r++) {{
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (int j = 0; j < inner; j++)
            for (int i = 0; i < n; i++) {{
                const float *p = in + (size_t)i * {width};
                int st = {call};
                sink += {sink} + (float)st;
            }}
        clock_gettime(CLOCK_MONOTONIC, &t1);
        printf("%.3f\n", ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / ((double)n * inner));
    }}
    return 0;
}}
"""


def _loop_source(spec, fname: str, decl: str, widths=None) -> str:
    offs, c = [], 0
    for w in widths or [len(a.symbols) for a in spec.inputs]:
        offs.append(c)
        c += w
    outs = " ".join(f"float o{j}[{len(o.exprs)}];" for j, o in enumerate(spec.outputs))
    args = [f"(const void *)(p + {o})" for o in offs] + [f"o{j}" for j in range(len(spec.outputs))]
    sink = " + ".join(f"o{j}[0]" for j in range(len(spec.outputs)))
    return LOOP_C.format(decl=decl, width=c, outs=outs, call=f"{fname}({', '.join(args)})", sink=sink)


def _median_ns(exe: Path, data: Path, n: int, reps=7, inner=20) -> float:
    out = subprocess.run([str(exe), str(data), str(n), str(reps), str(inner)], capture_output=True,
                         text=True, check=True, timeout=600).stdout.split()
    return statistics.median(float(v) for v in out)


def bench_host_c(bundle, spec, X, tmp: Path) -> dict:
    """ns/call of the generated C and of the naive ccode baselines, same loop harness."""
    from nhgen.codegen.backends.c.render import c_names

    cdir = GENERATED_DIR / bundle.model / "c"
    n = X.shape[0]
    res = {}
    gen = c_names(bundle)["functions"][spec.name]
    flags = ["-O2", "-ffp-contract=off", "-std=gnu99", f"-I{cdir}", f"-I{GENERATED_DIR / 'c_common'}"]
    # generated code: parameters as the bundle's struct (c_arg_arrays); naive: spec order
    blocks = c_arg_arrays(bundle, spec, X)
    gdata = tmp / f"{spec.name}.gen.bin"
    np.hstack(blocks).astype(np.float32).tofile(gdata)
    data = tmp / f"{spec.name}.in.bin"
    X.astype(np.float32).tofile(data)
    src = tmp / f"loop_gen_{spec.name}.c"
    src.write_text(_loop_source(spec, gen, f'#include "{bundle.name}.h"', [b.shape[1] for b in blocks]))
    exe = tmp / f"loop_gen_{spec.name}"
    subprocess.run(["gcc", *flags, str(src), str(cdir / f"{bundle.name}.c"), "-o", str(exe), "-lm"], check=True)
    res["host_c_ns_per_call"] = _median_ns(exe, gdata, n)
    for variant in ("float", "double"):
        nsrc = tmp / f"naive_{variant}_{spec.name}.c"
        nsrc.write_text(naive_c(spec, variant))
        proto = f"int naive_{spec.name}(" + ", ".join(["const float *"] * len(spec.inputs) + ["float *"] * len(spec.outputs)) + ");"
        lsrc = tmp / f"loop_naive_{variant}_{spec.name}.c"
        lsrc.write_text(_loop_source(spec, f"naive_{spec.name}", proto))
        exe = tmp / f"loop_naive_{variant}_{spec.name}"
        extra = ["-fsingle-precision-constant"] if variant == "float" else []
        subprocess.run(["gcc", *flags, *extra, str(lsrc), str(nsrc), "-o", str(exe), "-lm"], check=True)
        res[f"host_c_naive_{variant}_ns_per_call"] = _median_ns(exe, data, n, inner=2)
        res[f"host_c_speedup_vs_naive_{variant}"] = res[f"host_c_naive_{variant}_ns_per_call"] / res["host_c_ns_per_call"]
    return res


def _unicorn_counts(exe: Path, fname: str, spec, args, n=20) -> int:
    """Median instructions per call over n points; UnicornCaller.call raises (and the bench
    stops) on any unaligned access or a call that does not return."""
    uc = arm.UnicornCaller(exe)
    counts = []
    for i in range(n):
        blobs = [struct.pack(f"<{a.shape[1]}f", *a[i]) for a in args]
        outs = [4 * len(o.exprs) for o in spec.outputs]
        _, _, c = uc.call(fname, blobs, outs)
        counts.append(c)
    return statistics.median(counts), len(uc.unaligned)


def bench_arm_naive(spec, args, tmp: Path) -> dict:
    """ARMv4T instructions per call and .text of the naive ccode baselines (newlib libm)."""
    res = {}
    for variant in ("float", "double"):
        src = tmp / f"naive_{variant}_{spec.name}.c"
        src.write_text(naive_c(spec, variant))
        main = tmp / "naive_main.c"
        main.write_text("int main(void) { return 0; }\n")
        obj = tmp / f"naive_{variant}_{spec.name}.arm.o"
        extra = ["-fsingle-precision-constant"] if variant == "float" else []
        subprocess.run([arm.ARM_CC, *arm.ARM_FLAGS, "-ffp-contract=off", *extra, "-c", str(src), "-o", str(obj)],
                       check=True)
        elf = tmp / f"naive_{variant}_{spec.name}.elf"
        subprocess.run([arm.ARM_CC, *arm.ARM_FLAGS, "--specs=rdimon.specs", str(main), str(obj), "-lm",
                        "-o", str(elf)], check=True)
        med, _ = _unicorn_counts(elf, f"naive_{spec.name}", spec, args)
        res[f"armv4t_naive_{variant}_instructions_per_call_median"] = med
        res[f"armv4t_naive_{variant}_object_text"] = arm.code_size(obj)["text"]
    return res


def bench_function(bundle, spec, n_scalar=2000, n_batch=100_000, exe=None, host_c=True):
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
    if host_c:
        with tempfile.TemporaryDirectory() as tmp:
            res.update(bench_host_c(bundle, spec, X[:1000], Path(tmp)))
    if exe is not None:
        from nhgen.codegen.backends.c.render import c_names
        cname = c_names(bundle)["functions"][spec.name]
        med, unal = _unicorn_counts(exe, cname, spec, c_arg_arrays(bundle, spec, X))
        res["armv4t_instructions_per_call_median"] = med
        res["armv4t_unaligned_accesses"] = unal
        with tempfile.TemporaryDirectory() as tmp:
            res.update(bench_arm_naive(spec, args, Path(tmp)))
        for v in ("float", "double"):
            res[f"armv4t_instruction_ratio_naive_{v}_over_generated"] = (
                res[f"armv4t_naive_{v}_instructions_per_call_median"] / med)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--law", help="model/bundle/function filter (prefix match)")
    ap.add_argument("--no-arm", action="store_true")
    ap.add_argument("--no-host-c", action="store_true")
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
                    r = bench_function(bundle, spec, exe=exe, host_c=not a.no_host_c)
                    if size:
                        r["armv4t_bundle_object_size"] = size
                        r["armv4t_bundle_object_text"] = size["text"]
                    print(json.dumps(r, sort_keys=True))
                    sys.stdout.flush()


if __name__ == "__main__":
    main()
