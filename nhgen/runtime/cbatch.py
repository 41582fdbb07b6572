"""Batched evaluation through the generated host C row loop (``<bundle>_batch.c``).

:func:`load_cbatch` reads the bundle's manifest, checks the generated C files against it,
builds ``generated/<model>/c/<bundle>_batch.c`` once for the host as a shared library
(cached per user, keyed by the manifest, the files' hashes, ``nh_math.h``, the compiler and
its flags) and returns a :class:`CBatch` whose functions follow the batched calling
convention: arguments ``(N, k)`` or ``(k,)`` (broadcast), outputs float32 ``(N, m)``,
status int64 ``(N,)``.  One call hands the whole arrays to C through ``ctypes`` (which
releases the GIL), split into contiguous row ranges over ``threads`` threads.  float32
arguments go to ``<fn>_batch`` as they are; any other numbers as float64 views with their
strides to ``<fn>_batch_f64``, which rounds each element to float as it reads it (no copy,
the same bits as numpy's ``astype(float32)``).

The default library runs nhgen's own float math, so its outputs are bit-identical to the
float32 mirror and to the scalar C, status included.  ``libm=True`` builds with
``-DNH_MATH_LIBM`` (``nh_math.h``: the system ``sinf``/``cosf``/``powf``/...): faster on a
host, not bit-exact.

Example::

    law = load_cbatch("usv", "tracking_smc")
    u, s, e, diag, status = law.tracking_law(states, integrals, targets, law.param_vector())
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import ArgumentError, ModelError
from ..spec import manifest as M
from ..toolchain import ToolMissing, gcc

#: bump when the build recipe changes (part of the cache key)
CACHE_FORMAT = 1
#: libraries kept per bundle and math choice in the cache (older builds are removed)
CACHE_KEEP = 4
#: below this many rows per thread the call stays on the calling thread
MIN_ROWS_PER_THREAD = 4096
COMMON = "c_common/nh_math.h"


def _c_ident(name: str) -> str:
    """The C backend's identifier rule (``nhgen.codegen.backends.c.render.c_ident``)."""
    return re.sub(r"[^0-9A-Za-z_]", "_", name)


def cache_dir() -> Path:
    """``$NHGEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/nhgen``, else ``~/.cache/nhgen``; plus ``cbatch``."""
    base = os.environ.get("NHGEN_CACHE_DIR")
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        base = str(Path(xdg) / "nhgen")
    return Path(base) / "cbatch"


def _checked_sources(base: Path, mpath: Path, manifest: dict, model: str, bundle: str) -> dict[str, bytes]:
    """The bundle's C files (and nh_math.h) as bytes, each checked against the manifest."""
    out = {}
    for rel in (f"{model}/c/{bundle}.h", f"{model}/c/{bundle}.c", f"{model}/c/{bundle}_batch.c"):
        path = base / rel
        want = manifest["files"].get(rel)
        if want is None:
            raise ModelError(mpath, "files", f"lists no {rel}; run `nhgen derive {model}`")
        if not path.is_file():
            raise ArgumentError("model/bundle", f"{path} does not exist; run `nhgen derive {model}`")
        data = path.read_bytes()
        if M.sha256_bytes(data) != want:
            raise ModelError(path, None, f"does not match its manifest {mpath.name} (edited by hand?); "
                                         f"run `nhgen derive {model}`")
        out[rel] = data
    common = base / COMMON
    if not common.is_file():
        raise ArgumentError("model/bundle", f"{common} does not exist; run `nhgen derive --all`")
    out[COMMON] = common.read_bytes()
    return out


def _build(base: Path, model: str, bundle: str, key: str, libm: bool) -> Path:
    """The cached shared library for ``key``; built (and written atomically) when missing."""
    prefix = f"{_c_ident(model)}.{_c_ident(bundle)}.{'libm' if libm else 'own'}."
    lib = cache_dir() / f"{prefix}{key[:24]}.so"
    if lib.is_file():
        return lib
    gcc.cached_build(lib, lambda tmp, out: gcc.host_batch_library(
        base / model / "c" / f"{bundle}_batch.c", [base / model / "c", base / "c_common"], out,
        defines=["NH_MATH_LIBM"] if libm else []))
    # bounded: the newest CACHE_KEEP libraries of this bundle (and math choice) stay
    mine = re.compile(re.escape(prefix) + r"[0-9a-f]{24}\.so")
    old = sorted((p for p in lib.parent.iterdir() if p != lib and mine.fullmatch(p.name)),
                 key=lambda p: p.stat().st_mtime_ns, reverse=True)
    for p in old[CACHE_KEEP - 1:]:
        p.unlink(missing_ok=True)
    return lib


class CBatch:
    """The functions of one bundle's host batch library, by name (as attributes)."""

    def __init__(self, model: str, bundle: str, manifest: dict, lib_path: Path, libm: bool, threads: int):
        self.model, self.name, self.manifest = model, bundle, manifest
        self.libm, self.threads, self.path = libm, max(1, int(threads)), lib_path
        self.__file__ = str(lib_path)
        self._lib = ctypes.CDLL(str(lib_path))
        sha_sym = f"nh_{_c_ident(model)}_{_c_ident(bundle)}_batch_manifest_sha256"
        # the library's own copy of the manifest hash (a char array: read its bytes)
        got = ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(self._lib, sha_sym)))
        if got.decode("ascii", "replace") != M.core_sha256(manifest):
            raise ModelError(lib_path, None, f"was built for another manifest than {model}/{bundle}; "
                                             "delete it or the cache folder")
        self.param_names = tuple(manifest["parameters"]["names"])
        self.param_nominal = tuple(float(v) for v in manifest["parameters"]["nominal"])
        self._specs = {f["name"]: f for f in manifest["functions"]}
        self._fns, self._fns64 = {}, {}
        self._pool = None
        self._lock = threading.Lock()
        for f in manifest["functions"]:
            cfn = getattr(self._lib, f"nh_{_c_ident(model)}_{_c_ident(f['name'])}_batch")
            cfn.restype = ctypes.c_ssize_t
            cfn.argtypes = ([ctypes.c_ssize_t] * 2 + [ctypes.c_void_p, ctypes.c_ssize_t] * len(f["inputs"])
                            + [ctypes.c_void_p] * (len(f["outputs"]) + 1))
            self._fns[f["name"]] = cfn
            cfn64 = getattr(self._lib, f"nh_{_c_ident(model)}_{_c_ident(f['name'])}_batch_f64")
            cfn64.restype = ctypes.c_ssize_t
            cfn64.argtypes = ([ctypes.c_ssize_t] * 2 + [ctypes.c_void_p, ctypes.c_ssize_t, ctypes.c_ssize_t]
                              * len(f["inputs"]) + [ctypes.c_void_p] * (len(f["outputs"]) + 1))
            self._fns64[f["name"]] = cfn64

    @property
    def functions(self) -> tuple[str, ...]:
        return tuple(self._specs)

    def param_vector(self, overrides: Mapping[str, float] | None = None) -> np.ndarray:
        """The bundle's parameter layout (the C struct's fields), nominal values with overrides."""
        vals = dict(zip(self.param_names, self.param_nominal))
        for k, v in (overrides or {}).items():
            if k not in vals:
                raise ArgumentError("params", f"{self.model}/{self.name} has no parameter {k!r}")
            vals[k] = float(v)
        return np.array([vals[n] for n in self.param_names])

    def __getattr__(self, name):
        specs = self.__dict__.get("_specs", {})
        if name in specs:
            return lambda *args: self.call(name, *args)
        raise AttributeError(name)

    def _executor(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=self.threads - 1, thread_name_prefix="nhgen-cbatch")
            return self._pool

    def call(self, name: str, *args):
        """Evaluate ``name`` on every row: ``(out_1, ..., out_m, status)``."""
        if name not in self._specs:
            raise ArgumentError("function", f"{self.model}/{self.name} has no function {name!r} "
                                            f"(functions: {', '.join(self._specs)})")
        spec = self._specs[name]
        if len(args) != len(spec["inputs"]):
            raise ArgumentError(name, f"takes {len(spec['inputs'])} arguments, got {len(args)}")
        arrays, rows = [], {}
        for a, v in zip(spec["inputs"], args):
            k = len(self.param_names) if a["is_parameters"] else len(a["symbols"])
            arr = np.asarray(v)
            if arr.dtype.kind not in "fiub":
                try:
                    arr = np.asarray(v, dtype=np.float64)
                except (TypeError, ValueError) as exc:
                    raise ArgumentError(a["name"], f"not an array of numbers ({exc})") from None
            if arr.ndim not in (1, 2) or arr.shape[-1] != k:
                raise ArgumentError(a["name"], f"shape {arr.shape}, expected ({k},) or (N, {k})")
            if arr.ndim == 2 and arr.shape[0] != 1:
                rows[a["name"]] = arr.shape[0]
            arrays.append(arr)
        if len(set(rows.values())) > 1:
            raise ArgumentError(name, "arguments with different row counts: "
                                      + ", ".join(f"{k} {v}" for k, v in rows.items()))
        n = next(iter(rows.values()), 1)
        lead = any(arr.ndim == 2 for arr in arrays)
        moving = [arr.ndim == 2 and arr.shape[0] > 1 for arr in arrays]
        widths = [len(o["names"]) for o in spec["outputs"]]
        outs = [np.empty((n, w), dtype=np.float32) for w in widths]
        status = np.empty(n, dtype=np.intc)
        ptrs = []
        if all(arr.dtype == np.float32 for arr in arrays):
            # float rows as the C takes them: row steps in floats (in structs for a parameter
            # argument), 0 for a broadcast row; a copy only where rows are not contiguous
            cfn = self._fns[name]
            arrays = [np.ascontiguousarray(arr) if mv else np.ascontiguousarray(arr.reshape(-1)[:arr.shape[-1]])
                      for arr, mv in zip(arrays, moving)]
            for a, arr, mv in zip(spec["inputs"], arrays, moving):
                ptrs += [arr.ctypes.data, (1 if a["is_parameters"] else arr.shape[-1]) if mv else 0]
        else:
            # anything else as double with its own strides (numpy views are not copied): the
            # C rounds each element to float as it reads it, as numpy's astype(float32) would
            cfn = self._fns64[name]
            arrays = [np.asarray(arr, dtype=np.float64) for arr in arrays]
            arrays = [arr if all(st % 8 == 0 for st in arr.strides) else np.ascontiguousarray(arr) for arr in arrays]
            for arr, mv in zip(arrays, moving):
                ptrs += [arr.ctypes.data, arr.strides[0] // 8 if mv else 0, arr.strides[-1] // 8]
        ptrs += [o.ctypes.data for o in outs] + [status.ctypes.data]

        def run(lo: int, hi: int) -> None:
            cfn(lo, hi, *ptrs)

        parts = min(self.threads, max(1, n // MIN_ROWS_PER_THREAD))
        if parts == 1:
            run(0, n)
        else:
            bounds = [n * j // parts for j in range(parts + 1)]
            pool = self._executor()
            futs = [pool.submit(run, bounds[j], bounds[j + 1]) for j in range(1, parts)]
            run(bounds[0], bounds[1])
            for f in futs:
                f.result()
        res = [o if lead else o[0] for o in outs]
        st = status.astype(np.int64)
        return (*res, st if lead else st[0])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def load_cbatch(model: str, bundle: str, root: Path | str | None = None, libm: bool = False,
                threads: int | None = None) -> CBatch:
    """The bundle's host batch library (built once per manifest and compiler, then cached).

    ``threads`` defaults to the number of CPUs; a call uses at most one thread per
    ``MIN_ROWS_PER_THREAD`` rows.  Raises :class:`ToolMissing` (one line) when no host C
    compiler is installed."""
    from . import _generated_root, read_manifest

    base = _generated_root(root)
    mpath, manifest = read_manifest(model, bundle, base)
    srcs = _checked_sources(base, mpath, manifest, model, bundle)
    try:
        cc = gcc.host_compiler_id()
    except ToolMissing:
        raise ToolMissing(f"no host C compiler (cc or gcc) on PATH: the batch C backend builds "
                          f"{model}/c/{bundle}_batch.c; install gcc, or use the numpy 'batch' backend") from None
    key = hashlib.sha256(json.dumps({
        "format": CACHE_FORMAT, "manifest": M.core_sha256(manifest), "compiler": cc,
        "flags": gcc.WARN_FLAGS + gcc.HOST_BATCH_FLAGS, "libm": bool(libm),
        "files": {rel: M.sha256_bytes(data) for rel, data in sorted(srcs.items())},
    }, sort_keys=True).encode()).hexdigest()
    lib = _build(base, model, bundle, key, libm)
    return CBatch(model, bundle, manifest, lib, libm, threads or (os.cpu_count() or 1))


__all__ = ["CBatch", "load_cbatch", "cache_dir"]
