"""Every generated function, every backend, against SymPy's own evaluation.

Reference: ``sympy.lambdify(..., modules="numpy")`` of the *spec's* expressions
(no CSE, none of nhgen's printers; ``guard``/``sat``/``spow`` evaluate through
their own ``_numpycode``), in float64.  The reference status is SINGULAR where
any guarded denominator of the spec has ``|d| < eps`` and NONFINITE where an
input or a reference output is not finite (outputs then the safe values).

Random points: every input symbol uniformly in ``FunctionSpec.ranges``; a
parameter without a range in ``nominal +- 5 %``; anything else in
``DEFAULT_RANGE``.  Points are rounded to float32 first so that float and
double backends see identical inputs.

Tolerances, per output component j with scale_j = max(1, max |ref_j|):

* double backends (numpy scalar, numpy batched, CasADi):
  ``|x - ref| <= 1e-9 |ref| + 1e-10 scale_j``;
* float backends (C on the host through a stdin/stdout harness and as a shared library
  loaded with ``ctypes``, C on ARMv4T, float32 mirror):
  ``|x - ref| <= 5e-5 |ref| + 1e-5 scale_j``, and the C results must be
  bit-identical to the float32 mirror.

On ARMv4T, additionally, every function runs under Unicorn (TI925T) at
``UNICORN_RANDOM_POINTS`` random points and the nominal point: the instructions per call are
reported and any unaligned access fails (:func:`unicorn_check`).

Status codes must be identical to the reference in the double backends; for
float backends, identical to the mirror everywhere and to the reference except
where a guard is on its boundary (``| |d| - eps | < 1e-3 eps``, counted).
"""
from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sympy as sp

from .. import project as _project
from ..runtime import load_casadi, load_mirror, load_numpy
from ..spec.ir import STATUS_NONFINITE, STATUS_SINGULAR, Bundle, FunctionSpec
from ..spec.functions import guards_in
from ..codegen.expr import fallback_values
from ..errors import ArgumentError
from ..toolchain import elf, gcc, need, need_module, qemu
from ..toolchain.unicorn import ArmFault, UnicornCaller

DEFAULT_RANGE = (-1.0, 1.0)
PARAM_SPREAD = 0.05
DOUBLE_RTOL, DOUBLE_FLOOR = 1e-9, 1e-10
FLOAT_RTOL, FLOAT_FLOOR = 5e-5, 1e-5
BORDER = 1e-3


def symbol_ranges(spec: FunctionSpec) -> list[tuple[float, float]]:
    out = []
    for a in spec.inputs:
        for i, s in enumerate(a.symbols):
            if s in spec.ranges:
                lo, hi = spec.ranges[s]
            elif a.is_parameters and a.nominal is not None:
                v = a.nominal[i]
                lo, hi = v - PARAM_SPREAD * abs(v), v + PARAM_SPREAD * abs(v)
            else:
                lo, hi = DEFAULT_RANGE
            out.append((float(lo), float(hi)))
    return out


def sample(spec: FunctionSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, number of input symbols) float64 array of float32-representable points."""
    r = np.array(symbol_ranges(spec)).reshape(-1, 2)
    x = rng.uniform(r[:, 0], r[:, 1], size=(n, len(r)))
    return x.astype(np.float32).astype(np.float64)


def split_args(spec: FunctionSpec, X: np.ndarray) -> list[np.ndarray]:
    out, i = [], 0
    for a in spec.inputs:
        k = len(a.symbols)
        out.append(X[:, i:i + k])
        i += k
    return out


@dataclass
class Reference:
    outputs: list[np.ndarray]        # one (N, m) array per output
    status: np.ndarray               # (N,)
    border: np.ndarray               # (N,) bool: a guard on its boundary


def reference(spec: FunctionSpec, X: np.ndarray) -> Reference:
    syms = spec.input_symbols
    n = X.shape[0]
    cols = [X[:, i] for i in range(X.shape[1])]
    outs = []
    with np.errstate(all="ignore"):
        for o in spec.outputs:
            f = sp.lambdify(syms, list(o.exprs), modules="numpy")
            vals = f(*cols)
            outs.append(np.stack([np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in vals], axis=-1))
        status = np.zeros(n, dtype=np.int64)
        border = np.zeros(n, dtype=bool)
        gs = []
        for o in spec.outputs:
            for e in o.exprs:
                for g in guards_in(e):
                    if g not in gs:
                        gs.append(g)
        for g in gs:
            d = np.broadcast_to(np.asarray(sp.lambdify(syms, g.args[0], modules="numpy")(*cols), float), (n,))
            eps = np.broadcast_to(np.asarray(sp.lambdify(syms, g.args[1], modules="numpy")(*cols), float), (n,))
            status[~(np.abs(d) >= eps)] = STATUS_SINGULAR
            border |= np.abs(np.abs(d) - eps) < BORDER * np.abs(eps)
        ok = np.isfinite(X).all(axis=1)
        for v in outs:
            ok &= np.isfinite(v).all(axis=1)
        status[~ok] = STATUS_NONFINITE
        for j, o in enumerate(spec.outputs):
            v = np.array(outs[j])
            v[~ok] = fallback_values(o)
            outs[j] = v
    return Reference(outs, status, border)


@dataclass
class BackendResult:
    backend: str
    max_rel: float = 0.0      # max |x-ref| / (|ref| + floor/rtol) style figure, see worst()
    max_abs: float = 0.0
    failures: int = 0
    status_mismatch: int = 0
    bit_mismatch: int | None = None
    notes: list[str] = field(default_factory=list)
    #: ARMv4T instructions executed per call (Unicorn), one entry per point
    instructions: list[int] | None = None
    #: a fault that makes the backend fail regardless of the values (unaligned access, ...)
    fault: str | None = None

    @property
    def ok(self) -> bool:
        return (self.failures == 0 and self.status_mismatch == 0 and not self.bit_mismatch
                and self.fault is None)


def compare_values(name, outs, status, ref: Reference, double: bool, check_border=True) -> BackendResult:
    rtol, floor = (DOUBLE_RTOL, DOUBLE_FLOOR) if double else (FLOAT_RTOL, FLOAT_FLOOR)
    res = BackendResult(name)
    for got, want in zip(outs, ref.outputs):
        got = np.asarray(got, dtype=np.float64)
        scale = np.maximum(1.0, np.max(np.abs(want), axis=0))
        err = np.abs(got - want)
        tol = rtol * np.abs(want) + floor * scale
        bad = ~(err <= tol)
        res.failures += int(bad.any(axis=1).sum())
        with np.errstate(all="ignore"):
            rel = np.where(np.abs(want) > 0, err / np.abs(want), err)
        res.max_abs = max(res.max_abs, float(np.nanmax(err)) if err.size else 0.0)
        # relative error where the reference is not near zero (|ref| > 1e-3 scale_j)
        sig = np.abs(want) > 1e-3 * scale
        res.max_rel = max(res.max_rel, float(np.nanmax(np.where(sig, rel, 0.0))) if err.size else 0.0)
    st = np.asarray(status)
    mism = st != ref.status
    if not double and check_border:
        nb = int((mism & ref.border).sum())
        if nb:
            res.notes.append(f"{nb} status difference(s) on a guard boundary (float rounding)")
        mism &= ~ref.border
    res.status_mismatch = int(mism.sum())
    return res


def bits_equal(a_list, b_list) -> int:
    """Number of rows whose float32 bit patterns differ."""
    bad = None
    for a, b in zip(a_list, b_list):
        ua = np.asarray(a, dtype=np.float32).view(np.uint32)
        ub = np.asarray(b, dtype=np.float32).view(np.uint32)
        row = (ua != ub).any(axis=1)
        bad = row if bad is None else (bad | row)
    return int(bad.sum()) if bad is not None else 0


# ------------------------------------------------------------- backends ---
def eval_scalar(mod, spec, X):
    f = getattr(mod, spec.name)
    args = split_args(spec, X)
    n = X.shape[0]
    outs = [np.empty((n, len(o.exprs))) for o in spec.outputs]
    status = np.empty(n, dtype=np.int64)
    lists = [a.tolist() for a in args]
    for i in range(n):
        r = f(*[lst[i] for lst in lists])
        for j in range(len(outs)):
            outs[j][i] = r[j]
        status[i] = r[-1]
    return outs, status


def eval_batch(mod, spec, X):
    r = getattr(mod, spec.name)(*split_args(spec, X))
    return list(r[:-1]), np.asarray(r[-1])


def eval_casadi(mod, spec, X):
    F = getattr(mod, spec.name)
    n = X.shape[0]
    Fm = F.map(n)
    r = Fm(*[a.T for a in split_args(spec, X)])
    r = r if isinstance(r, (list, tuple)) else [r]
    outs = [np.asarray(v).reshape(len(o.exprs), n).T for v, o in zip(r[:-1], spec.outputs)]
    return outs, np.asarray(r[-1]).reshape(n).astype(np.int64)


def harness_lines(spec_index: int, spec: FunctionSpec, X: np.ndarray) -> list[str]:
    bits = X.astype(np.float32).view(np.uint32)
    return [f"{spec_index} " + " ".join(f"{b:08x}" for b in row) for row in bits]


def parse_harness(lines: list[str], spec: FunctionSpec):
    n = len(lines)
    widths = [len(o.exprs) for o in spec.outputs]
    status = np.empty(n, dtype=np.int64)
    words = np.empty((n, sum(widths)), dtype=np.uint32)
    for i, line in enumerate(lines):
        parts = line.split()
        status[i] = int(parts[0])
        words[i] = [int(p, 16) for p in parts[1:]]
    vals = words.view(np.float32)
    outs, c = [], 0
    for w in widths:
        outs.append(vals[:, c:c + w])
        c += w
    return outs, status


# ---------------------------------------------------------------- C build ---
def build_c(bundle: Bundle, root: Path, work: Path, target: str) -> Path:
    """Compile the bundle's generated C and the harness for ``target`` ('host' or 'arm')."""
    from ..codegen.backends.c.render import c_names, param_fields
    from ..codegen.render import jinja_env

    # the harness needs names and shapes only (no CSE: the generated C is already on disk)
    names = c_names(bundle)
    fields = param_fields(bundle)
    funcs = []
    for f in bundle.functions:
        inputs, call = [], []
        for a in f.inputs:
            if a.is_parameters:
                inputs.append(dict(params=True, name="a_" + a.name, fields=[fields[s] for s in a.symbols]))
                call.append("&a_" + a.name)
            else:
                inputs.append(dict(params=False, name="a_" + a.name, n=len(a.symbols)))
                call.append("a_" + a.name)
        outputs = [("o_" + o.name, len(o.exprs)) for o in f.outputs]
        call += [n for n, _ in outputs]
        funcs.append(dict(c=dict(cname=names["functions"][f.name]),
                          harness=dict(inputs=inputs, outputs=outputs, call=", ".join(call))))
    text = jinja_env().get_template("c/harness.c.jinja").render(bundle=bundle, functions=funcs, names=names)
    work.mkdir(parents=True, exist_ok=True)
    h = work / f"harness_{bundle.model}_{bundle.name}.c"
    h.write_text(text)
    cdir = root / bundle.model / "c"
    inc = [str(cdir), str(root / "c_common")]
    objs = gcc.compile_objects([cdir / f"{bundle.name}.c", h], inc, work, target)
    exe = work / f"harness_{bundle.model}_{bundle.name}.{target}"
    return gcc.link(objs, exe, target)


def run_c(exe: Path, bundle: Bundle, samples: dict, target: str) -> dict:
    lines = []
    for i, f in enumerate(bundle.functions):
        lines += harness_lines(i, f, samples[f.name])
    stdin = "\n".join(lines) + "\n"
    out = gcc.run_host(exe, stdin) if target == "host" else qemu.run_lines(exe, stdin)
    res, c = {}, 0
    for f in bundle.functions:
        n = samples[f.name].shape[0]
        res[f.name] = parse_harness(out[c:c + n], f)
        c += n
    return res


def build_shared(bundle: Bundle, root: Path, work: Path) -> Path:
    """The bundle's generated C as a host shared library (for :func:`run_ctypes`)."""
    cdir = root / bundle.model / "c"
    work.mkdir(parents=True, exist_ok=True)
    return gcc.shared_library([cdir / f"{bundle.name}.c"], [cdir, root / "c_common"],
                              work / f"lib_{bundle.model}_{bundle.name}.so")


def c_arg_arrays(bundle: Bundle, spec: FunctionSpec, X: np.ndarray) -> list[np.ndarray]:
    """The C arguments of ``spec`` at the points X: one float32 (N, k) C-contiguous array each.

    A parameter argument is laid out as the bundle's params struct (one float per field of
    every function's parameters, in field order; fields this function does not use are 0)."""
    from ..codegen.backends.c.render import param_fields

    fields = list(param_fields(bundle))
    out = []
    for a, cols in zip(spec.inputs, split_args(spec, X)):
        if a.is_parameters:
            full = np.zeros((X.shape[0], len(fields)), dtype=np.float32)
            for k, s in enumerate(a.symbols):
                full[:, fields.index(s)] = cols[:, k]
            out.append(full)
        else:
            out.append(np.ascontiguousarray(cols, dtype=np.float32))
    return out


def run_ctypes(lib_path: Path, bundle: Bundle, samples: dict) -> dict:
    """Call every function of the shared library through ``ctypes``, row by row.

    Each argument is a float32 (N, k) C-contiguous array (:func:`c_arg_arrays`); the pointer
    of row i is passed; outputs likewise."""
    import ctypes

    from ..codegen.backends.c.render import c_names

    lib = ctypes.CDLL(str(lib_path))
    names = c_names(bundle)["functions"]
    res = {}
    for f in bundle.functions:
        if f.name not in samples:
            continue
        X = samples[f.name]
        n = X.shape[0]
        fn = getattr(lib, names[f.name])
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * (len(f.inputs) + len(f.outputs))
        ins = c_arg_arrays(bundle, f, X)
        outs = [np.zeros((n, len(o.exprs)), dtype=np.float32) for o in f.outputs]
        status = np.empty(n, dtype=np.int64)
        bases = [(a.ctypes.data, a.shape[1] * 4) for a in ins + outs]
        for i in range(n):
            status[i] = fn(*[b + i * w for b, w in bases])
        res[f.name] = (outs, status)
    return res


# ------------------------------------------------------------- top level ---
def special_points(spec: FunctionSpec, X: np.ndarray) -> np.ndarray:
    """Extra rows: a NaN and an inf in each argument (first row as the base point)."""
    rows = []
    base = X[0]
    for j in range(min(X.shape[1], 64)):
        for v in (np.nan, np.inf, -np.inf):
            r = base.copy()
            r[j] = v
            rows.append(r)
    return np.array(rows)


def nominal_point(spec: FunctionSpec) -> np.ndarray:
    """(1, n_in) float32-representable point: parameters at their nominal values, every other
    input symbol at the centre of its range (``symbol_ranges``)."""
    x = []
    for a in spec.inputs:
        for i, s in enumerate(a.symbols):
            if a.is_parameters and a.nominal is not None:
                x.append(a.nominal[i])
            else:
                lo, hi = spec.ranges.get(s, DEFAULT_RANGE)
                x.append(0.5 * (float(lo) + float(hi)))
    return np.array([x], dtype=np.float32).astype(np.float64)


#: random points (the first rows of the verification sample) run under Unicorn, plus the nominal
UNICORN_RANDOM_POINTS = 3


def unicorn_check(bundle: Bundle, exe: Path, X_by_fn: dict, mirror=None) -> dict:
    """Call every function of ``bundle`` in the linked ARM ELF ``exe`` under Unicorn
    (``UC_CPU_ARM_TI925T``, ARMv4T) at the rows of ``X_by_fn[f.name]``.

    Returns {function: BackendResult "c_armv4t_unicorn"} with the instructions executed per
    call; an unaligned halfword/word access, a call that does not return within
    ``UnicornCaller.LIMIT`` instructions, or any other emulation fault sets ``fault`` (fails).
    The outputs must also be bit-identical to the float32 mirror (``mirror``, when given)."""
    from ..codegen.backends.c.render import c_names

    uc = UnicornCaller(exe)
    names = c_names(bundle)["functions"]
    out = {}
    for f in bundle.functions:
        X = X_by_fn[f.name]
        res = BackendResult("c_armv4t_unicorn", instructions=[], bit_mismatch=0)
        ins = c_arg_arrays(bundle, f, X)
        widths = [len(o.exprs) for o in f.outputs]
        got = [np.zeros((X.shape[0], w), dtype=np.float32) for w in widths]
        status = np.zeros(X.shape[0], dtype=np.int64)
        for i in range(X.shape[0]):
            try:
                st, bufs, n = uc.call(names[f.name], [a[i].tobytes() for a in ins], [4 * w for w in widths])
            except ArmFault as exc:
                res.fault = str(exc)
                break
            res.instructions.append(n)
            status[i] = st
            for j, b in enumerate(bufs):
                got[j][i] = np.frombuffer(b, dtype="<f4")
        if mirror is not None and res.fault is None:
            mo, ms = eval_batch(mirror, f, X)
            res.bit_mismatch = bits_equal(got, mo) + int((status != np.asarray(ms)).sum())
        if res.fault:
            res.notes.append(res.fault)
        out[f.name] = res
    return out


def verify_bundle(bundle: Bundle, root: Path | None = None, points: int = 1000, arm: bool = True,
                  seed: int = 0, work: Path | None = None, host_c: bool = True,
                  extra: dict | None = None) -> dict:
    """{function: {backend: BackendResult}} for one bundle whose code is under ``root``."""
    check_verify_args(points, seed)
    root = Path(root) if root else _project.current().generated
    rng = np.random.default_rng(seed)
    samples = {}
    for f in bundle.functions:
        X = sample(f, points, rng)
        parts = [X, special_points(f, X)]
        if extra and f.name in extra:
            parts.append(np.asarray(extra[f.name], dtype=np.float32).astype(np.float64))
        samples[f.name] = np.vstack(parts)
    scal = load_numpy(bundle.model, bundle.name, root=root)
    bat = load_numpy(bundle.model, bundle.name, batch=True, root=root)
    cas = load_casadi(bundle.model, bundle.name, root=root)
    mir = load_mirror(bundle.model, bundle.name, root=root)
    report = {}
    mirror_out = {}
    refs = {}
    for f in bundle.functions:
        X = samples[f.name]
        ref = refs[f.name] = reference(f, X)
        r = {}
        r["numpy"] = compare_values("numpy", *eval_scalar(scal, f, X), ref, True)
        r["numpy_batch"] = compare_values("numpy_batch", *eval_batch(bat, f, X), ref, True)
        r["casadi"] = compare_values("casadi", *eval_casadi(cas, f, X), ref, True)
        mo = eval_batch(mir, f, X)
        mirror_out[f.name] = mo
        r["float32_mirror"] = compare_values("float32_mirror", *mo, ref, False)
        report[f.name] = r
    targets = (["host"] if host_c else []) + (["arm"] if arm else [])
    with tempfile.TemporaryDirectory(prefix="nhgen-verify-") as tmp:
        w = Path(work) if work else Path(tmp)
        if host_c:
            got = run_ctypes(build_shared(bundle, root, w), bundle, samples)
            for f in bundle.functions:
                res = compare_values("c_host_ctypes", *got[f.name], refs[f.name], False)
                res.bit_mismatch = bits_equal(got[f.name][0], mirror_out[f.name][0])
                res.bit_mismatch += int((got[f.name][1] != mirror_out[f.name][1]).sum())
                report[f.name]["c_host_ctypes"] = res
        for t in targets:
            exe = build_c(bundle, root, w, t)
            got = run_c(exe, bundle, samples, t)
            name = "c_host" if t == "host" else "c_armv4t"
            for f in bundle.functions:
                res = compare_values(name, *got[f.name], refs[f.name], False)
                res.bit_mismatch = bits_equal(got[f.name][0], mirror_out[f.name][0])
                res.bit_mismatch += int((got[f.name][1] != mirror_out[f.name][1]).sum())
                if t == "arm":
                    res.notes.append(f"Tag_CPU_arch {elf.cpu_arch(exe)}")
                report[f.name][name] = res
            if t == "arm":
                pts = {f.name: np.vstack([samples[f.name][:UNICORN_RANDOM_POINTS], nominal_point(f)])
                       for f in bundle.functions}
                for fname, res in unicorn_check(bundle, exe, pts, mir).items():
                    report[fname]["c_armv4t_unicorn"] = res
    return report


def format_report(bundle: Bundle, report: dict, n: int) -> list[str]:
    lines = []
    for fname, per in report.items():
        for b, r in per.items():
            flag = "ok  " if r.ok else "FAIL"
            bits = "" if r.bit_mismatch is None else f", {r.bit_mismatch} bit diffs vs mirror"
            notes = ("; " + "; ".join(r.notes)) if r.notes else ""
            if r.instructions is not None:
                ins = sorted(r.instructions)
                counts = (f"instructions/call min {ins[0]}, median {ins[len(ins) // 2]}, max {ins[-1]}"
                          if ins else "no call completed")
                lines.append(f"{flag} {bundle.model}/{bundle.name}/{fname} {b:15s} {counts} "
                             f"({len(ins)} calls, {'no unaligned access' if r.fault is None else 'FAULT'}){bits}{notes}")
                continue
            lines.append(f"{flag} {bundle.model}/{bundle.name}/{fname} {b:15s} max rel {r.max_rel:.2e}, "
                         f"max abs {r.max_abs:.2e}, {r.failures} out of tolerance, "
                         f"{r.status_mismatch} status diffs{bits} ({n} points){notes}")
    return lines


#: bounds of the verification arguments: a seed numpy's generator accepts, and a sample size
#: whose work stays bounded (every backend evaluates every point)
MAX_SEED = 2**63 - 1
MAX_POINTS = 1_000_000


def check_verify_args(points, seed) -> None:
    """``--points`` a whole number in 1..MAX_POINTS, ``--seed`` in 0..MAX_SEED (one-line errors)."""
    if isinstance(points, bool) or not isinstance(points, int) or not 1 <= points <= MAX_POINTS:
        raise ArgumentError("--points", f"{points!r}: must be a whole number from 1 to {MAX_POINTS}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ArgumentError("--seed", f"{seed!r}: must be a whole number from 0 to {MAX_SEED}")


def verify_cli(models, all_models=False, points=1000, arm=True, seed=0) -> int:
    from ..derive import resolve_models
    from ..laws import registry

    check_verify_args(points, seed)

    names = resolve_models(list(models), all_models)
    reg = registry()
    if arm:
        for tool in (gcc.ARM_CC, qemu.QEMU):
            need(tool)
        need_module("unicorn")
        need_module("elftools")
    failed = 0
    for m in names:
        for bname, fn in reg[m].items():
            bundle = fn()
            rep = verify_bundle(bundle, points=points, arm=arm, seed=seed)
            for line in format_report(bundle, rep, points):
                print(line)
                failed += line.startswith("FAIL")
    sys.stdout.flush()
    return 1 if failed else 0


# ------------------------------------------------------------ singular set ---
def singular_set_points(spec: FunctionSpec, n: int, rng: np.random.Generator, tries: int = 200) -> list:
    """Points on the zero set of each guarded denominator: ``[(guard, X, kind)]``, X (k, n_in).

    ``kind`` is ``"crossing"`` where ``d`` changes sign through its zero set (a hypersurface:
    the law is continuous in the guard's value there), ``"zero"`` otherwise (``d`` vanishing on
    a region, or an isolated zero of a norm, where other terms of a law are often singular too).

    For each guard ``guard(d, eps)``: from a random point, along a random direction scaled to
    the input ranges, the first sign change of ``d`` on a grid is refined with ``brentq``
    (float64) and the point rounded to float32 (so ``|d|`` is at the rounding level, far
    inside the band).  Where ``d`` vanishes on a whole region (e.g. ``max(m, 0)``), sampled
    points with ``d == 0`` are taken as they are; where ``d >= 0`` has isolated zeros (a norm),
    ``d = 0`` is solved by least squares in the inputs it depends on; where ``d > 0`` over the
    whole ranges, the point with every input of ``d`` at 0 is taken if ``d`` is exactly 0 there.
    Only those inputs move."""
    from scipy.optimize import brentq

    syms = list(spec.input_symbols)
    r = np.array(symbol_ranges(spec)).reshape(-1, 2)
    width = r[:, 1] - r[:, 0]
    found = []
    gs = []
    for o in spec.outputs:
        for e in o.exprs:
            for g in guards_in(e):
                if g not in gs:
                    gs.append(g)
    for g in gs:
        d = sp.lambdify(syms, g.args[0], modules="numpy")
        eps = sp.lambdify(syms, g.args[1], modules="numpy")
        moving = np.array([s in g.args[0].free_symbols for s in syms])
        pts = []
        kind = "zero"
        with np.errstate(all="ignore"):
            X = sample(spec, tries, rng)
            dv = np.asarray(d(*X.T), dtype=float)
            for row in X[dv == 0.0][:n]:
                pts.append(row)
            for x0 in X[:40]:
                if len(pts) >= n:
                    break
                v = rng.normal(size=len(syms)) * width * moving
                ts = np.linspace(-0.5, 0.5, 65)
                vals = np.array([d(*(x0 + t * v)) for t in ts], dtype=float)
                sc = np.nonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0)[0]
                if not len(sc):
                    continue
                t = brentq(lambda t: d(*(x0 + t * v)), ts[sc[0]], ts[sc[0] + 1], xtol=1e-15)
                x = (x0 + t * v).astype(np.float32).astype(np.float64)
                if abs(d(*x)) < eps(*x):  # may leave FunctionSpec.ranges: laws sampled away from d = 0
                    pts.append(x)
                    kind = "crossing"
            if not pts:
                # d >= 0 with an isolated zero (e.g. a norm): no sign change on any line;
                # solve d = 0 in the moving inputs by least squares from random starts
                from scipy.optimize import least_squares

                idx = np.nonzero(moving)[0]
                for x0 in X[:3 * n]:
                    if len(pts) >= n:
                        break

                    def resid(z, x0=x0):
                        x = x0.copy()
                        x[idx] = z
                        return [d(*x)]

                    sol = least_squares(resid, x0[idx], bounds=(r[idx, 0], r[idx, 1]), xtol=1e-15,
                                        ftol=1e-15, gtol=1e-15, max_nfev=2000)
                    x = x0.copy()
                    x[idx] = sol.x
                    x = x.astype(np.float32).astype(np.float64)
                    if abs(d(*x)) < eps(*x):
                        pts.append(x)
            if not pts:
                # d > 0 all over the ranges (e.g. the determinant of a covariance plus a positive
                # noise, divided by guard(det, 1e-30)): its zero set lies outside them.  Where d is
                # exactly 0 with every input it depends on at 0 (a product form), that point is on it.
                for x0 in X[:n]:
                    x = x0.copy()
                    x[moving] = 0.0
                    if d(*x) == 0.0:
                        pts.append(x)
        if pts:
            found.append((g, np.array(pts[:n]), kind))
    return found


def reference_with_guard(spec: FunctionSpec, X: np.ndarray, g, value_sign: float) -> list[np.ndarray]:
    """Spec outputs in float64 with ``g`` replaced by ``value_sign * eps`` (the guard's value
    on its singular set; which sign a backend takes depends on how it rounds ``d`` near 0)."""
    syms = spec.input_symbols
    cols = [X[:, i] for i in range(X.shape[1])]
    outs = []
    with np.errstate(all="ignore"):
        for o in spec.outputs:
            f = sp.lambdify(syms, [e.xreplace({g: value_sign * g.args[1]}) for e in o.exprs], modules="numpy")
            outs.append(np.stack([np.broadcast_to(np.asarray(v, dtype=float), (X.shape[0],)) for v in f(*cols)],
                                 axis=-1))
    return outs
