"""Callable laws and plants from generated bundles, without SymPy.

:func:`load_bundle` reads ``generated/<model>/<bundle>.manifest.json``, loads
one backend's generated module, checks that module and manifest belong together
(the module's ``MANIFEST_SHA256`` against the manifest's core, the module file
against the manifest's ``files`` hash) and returns a :class:`RuntimeBundle`.
Nothing here imports SymPy or the derivation: what the simulator, the NXT
deploy and the link use is exactly the generated code.

Backends: ``numpy`` (scalar, plain math), ``batch`` (numpy arrays), ``casadi``
(``casadi.Function``), ``mirror`` (float32 mirror of the C, bit-exact), ``cbatch`` (the
generated host C row loop, built once and cached: :func:`load_cbatch`, bit-exact with the
mirror).

Example::

    law = load_bundle("usv", "setpoint_smc").function("setpoint_law")
    out = law(state=x, setpoint=xs)          # params default to the manifest's nominal values
    f, T = out["input"]; status = out["status"]
"""
from __future__ import annotations

import importlib.util
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from ..errors import ArgumentError, ModelError
from ..spec import manifest as M

BACKENDS = {
    "numpy": ("numpy", ".py"),
    "batch": ("numpy", "_batch.py"),
    "casadi": ("casadi", ".py"),
    "mirror": ("c", "_f32.py"),
}


def _generated_root(root) -> Path:
    if root is not None:
        return Path(root)
    from .. import project
    return project.current().generated


def read_manifest(model: str, bundle: str, root: Path | str | None = None) -> tuple[Path, dict]:
    base = _generated_root(root)
    path = base / M.manifest_path(model, bundle)
    if not path.is_file():
        raise ArgumentError("model/bundle", f"no manifest {path}; run `nhgen derive {model}`")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        M.validate(data, str(path))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(path, None, f"not a valid manifest: {exc}") from None
    except ValueError as exc:
        raise ModelError(path, None, str(exc).removeprefix(f"{path}: ")) from None
    if data["model"] != model or data["bundle"] != bundle:
        raise ModelError(path, "bundle", f"describes {data['model']}/{data['bundle']}, not {model}/{bundle}")
    return path, data


def _import(path: Path, modname: str):
    spec = importlib.util.spec_from_file_location(modname, path)
    mod = importlib.util.module_from_spec(spec)
    dont = sys.dont_write_bytecode
    sys.dont_write_bytecode = True  # keep generated/ free of __pycache__
    try:
        spec.loader.exec_module(mod)
    except Exception as exc:  # a broken generated file: name it, one line
        raise ModelError(path, None, f"generated module does not load ({type(exc).__name__}: {exc}); "
                                     "run `nhgen derive`") from None
    finally:
        sys.dont_write_bytecode = dont
    return mod


def load_module(model: str, bundle: str, backend: str = "numpy", root: Path | str | None = None):
    """The generated module of one backend, checked against its manifest."""
    if backend not in BACKENDS:
        raise ArgumentError("backend", f"unknown backend {backend!r} (known: {', '.join(BACKENDS)})")
    base = _generated_root(root)
    mpath, manifest = read_manifest(model, bundle, base)
    folder, suffix = BACKENDS[backend]
    rel = f"{model}/{folder}/{bundle}{suffix}"
    path = base / rel
    if not path.is_file():
        raise ArgumentError("model/bundle", f"{path} does not exist; run `nhgen derive {model}`")
    want = manifest["files"].get(rel)
    if want is None:
        raise ModelError(mpath, "files", f"lists no {rel}")
    if M.sha256_bytes(path.read_bytes()) != want:
        raise ModelError(path, None, f"does not match its manifest {mpath.name} (edited by hand?); "
                                     f"run `nhgen derive {model}`")
    mod = _import(path, f"nhgen_generated.{model}.{folder}.{bundle}{suffix[:-3]}")
    if getattr(mod, "MANIFEST_SHA256", None) != M.core_sha256(manifest):
        raise ModelError(mpath, None, f"does not match the module {rel} (edited by hand?); "
                                      f"run `nhgen derive {model}`")
    return mod, manifest


@dataclass(frozen=True)
class Function:
    """One generated function with keyword arguments and named outputs."""

    bundle: "RuntimeBundle"
    name: str
    spec: dict
    impl: object

    @property
    def inputs(self) -> list[dict]:
        return self.spec["inputs"]

    @property
    def outputs(self) -> list[dict]:
        return self.spec["outputs"]

    def arguments(self, *args, **kwargs) -> list:
        """Positional argument values in the generated order; a missing parameter argument is
        the bundle's nominal vector, a parameter argument given as a mapping is merged into it."""
        names = [a["name"] for a in self.inputs]
        if len(args) > len(names):
            raise ArgumentError(self.name, f"takes {len(names)} arguments, got {len(args)}")
        vals = dict(zip(names, args))
        for k, v in kwargs.items():
            if k not in names:
                raise ArgumentError(self.name, f"unknown argument {k!r} (arguments: {', '.join(names)})")
            vals[k] = v
        out = []
        for a in self.inputs:
            v = vals.get(a["name"])
            if a["is_parameters"]:
                if v is None:
                    v = self.bundle.param_vector()
                elif isinstance(v, Mapping):
                    v = self.bundle.param_vector(v)
            elif v is None:
                raise ArgumentError(self.name, f"missing argument {a['name']!r} ({', '.join(a['symbols'])})")
            out.append(v)
        return out

    def __call__(self, *args, **kwargs) -> dict:
        res = self.impl(*self.arguments(*args, **kwargs))
        if self.bundle.backend == "casadi":
            res = [r.full().ravel() for r in res] if isinstance(res, (list, tuple)) else [res.full().ravel()]
            vals = {o["name"]: tuple(float(x) for x in r) for o, r in zip(self.outputs, res)}
            vals["status"] = int(res[-1][0])
            return vals
        vals = {o["name"]: r for o, r in zip(self.outputs, res)}
        vals["status"] = res[-1]
        return vals

    def raw(self, *args):
        """The generated function itself (positional, generated calling convention)."""
        return self.impl(*args)


class RuntimeBundle:
    def __init__(self, model: str, bundle: str, backend: str, module, manifest: dict):
        self.model, self.name, self.backend = model, bundle, backend
        self.module, self.manifest = module, manifest
        p = manifest["parameters"]
        self.param_names: tuple[str, ...] = tuple(p["names"])
        self.param_nominal: tuple[float, ...] = tuple(float(v) for v in p["nominal"])
        self._functions = {f["name"]: f for f in manifest["functions"]}

    @property
    def functions(self) -> tuple[str, ...]:
        return tuple(self._functions)

    @property
    def data(self) -> dict:
        return self.manifest.get("data") or {}

    @property
    def symbols(self) -> dict:
        return self.manifest["symbols"]

    def params(self, overrides: Mapping[str, float] | None = None) -> dict[str, float]:
        vals = dict(zip(self.param_names, self.param_nominal))
        for k, v in (overrides or {}).items():
            if k not in vals:
                raise ArgumentError("params", f"{self.model}/{self.name} has no parameter {k!r} "
                                              f"(parameters: {', '.join(self.param_names)})")
            vals[k] = float(v)
        return vals

    def param_vector(self, overrides: Mapping[str, float] | None = None) -> tuple[float, ...]:
        """The bundle's one parameter layout, nominal values with ``overrides`` by name."""
        vals = self.params(overrides)
        return tuple(vals[n] for n in self.param_names)

    def function(self, name: str) -> Function:
        if name not in self._functions:
            raise ArgumentError("function", f"{self.model}/{self.name} has no function {name!r} "
                                            f"(functions: {', '.join(self._functions)})")
        impl = getattr(self.module, name, None)
        if impl is None:
            raise ModelError(self.module.__file__, name, "listed in the manifest but not in the module")
        return Function(self, name, self._functions[name], impl)


def load_bundle(model: str, bundle: str, backend: str = "numpy", root: Path | str | None = None) -> RuntimeBundle:
    if backend == "cbatch":
        mod = load_cbatch(model, bundle, root)
        return RuntimeBundle(model, bundle, backend, mod, mod.manifest)
    mod, manifest = load_module(model, bundle, backend, root)
    return RuntimeBundle(model, bundle, backend, mod, manifest)


def load_numpy(model: str, bundle: str, batch: bool = False, root: Path | str | None = None):
    """The generated numpy module (scalar, or batched), checked against its manifest."""
    return load_module(model, bundle, "batch" if batch else "numpy", root)[0]


def load_casadi(model: str, bundle: str, root: Path | str | None = None):
    """The generated CasADi module, checked against its manifest."""
    return load_module(model, bundle, "casadi", root)[0]


def load_mirror(model: str, bundle: str, root: Path | str | None = None):
    """The float32 numpy mirror of the generated C, checked against its manifest."""
    return load_module(model, bundle, "mirror", root)[0]


def load_cbatch(model: str, bundle: str, root: Path | str | None = None, libm: bool = False,
                threads: int | None = None):
    """The bundle's generated host C row loop as a shared library (:mod:`nhgen.runtime.cbatch`):
    batched calling convention, float32 outputs bit-identical to the mirror; ``libm=True``
    uses the system libm (faster, not bit-exact)."""
    from .cbatch import load_cbatch as _load

    return _load(model, bundle, root, libm=libm, threads=threads)


def list_bundles(root: Path | str | None = None) -> list[tuple[str, str]]:
    """(model, bundle) of every manifest in the generated folder."""
    base = _generated_root(root)
    return sorted((p.parent.name, p.name[:-len(".manifest.json")]) for p in base.glob("*/*.manifest.json"))


__all__ = ["load_bundle", "load_module", "load_numpy", "load_casadi", "load_mirror", "load_cbatch", "read_manifest", "list_bundles", "RuntimeBundle", "Function", "BACKENDS"]
