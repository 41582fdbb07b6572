"""Build a bundle's manifest (format: :mod:`nhgen.spec.manifest`) from the IR."""
from __future__ import annotations

import sympy as sp

from ..spec.ir import Bundle
from ..spec.manifest import FORMAT, STATUS, canonical, core_sha256, manifest_path, sha256_bytes
from .expr import FlatFunction, spec_guards


def _num(v):
    return None if v is None else float(v)


def _vec(v):
    return None if v is None else [float(x) for x in v]


def build_core(bundle: Bundle, flats: list[FlatFunction]) -> dict:
    meta = dict(bundle.metadata or {})
    symbols: dict[str, dict] = {}
    for name, info in sorted((meta.get("symbols") or {}).items()):
        symbols[str(name)] = {k: info[k] for k in sorted(info) if info[k] is not None}
    params = bundle.parameters
    funcs = []
    for f in flats:
        spec = f.spec
        for s, rng in spec.ranges.items():
            symbols.setdefault(str(s), {}).setdefault("range", [float(rng[0]), float(rng[1])])
        funcs.append({
            "name": f.name,
            "doc": " ".join(spec.doc.split()),
            "inputs": [{"name": a.name, "symbols": [str(s) for s in a.symbols], "is_parameters": a.is_parameters,
                        "doc": a.doc} for a in spec.inputs],
            "outputs": [{"name": o.spec.name,
                         "names": list(o.spec.names) or [f"{o.spec.name}[{k}]" for k in range(len(o.exprs))],
                         "doc": o.spec.doc, "safe": [float(v) for v in o.fallback],
                         "lower": _vec(o.spec.lower), "upper": _vec(o.spec.upper)} for o in f.outputs],
            "guards": [{"denominator": sp.sstr(g.args[0], full_prec=False), "eps": sp.sstr(g.args[1], full_prec=False)}
                       for g in spec_guards(spec)],
            "ops": f.op_count(),
        })
    if params is not None:
        for s, v in zip(params.symbols, params.nominal or (None,) * len(params.symbols)):
            if v is not None:
                symbols.setdefault(str(s), {}).setdefault("nominal", float(v))
    return {
        "format": FORMAT,
        "model": bundle.model,
        "bundle": bundle.name,
        "doc": " ".join(bundle.doc.split()),
        "parameters": {"argument": params.name if params else None,
                       "names": [str(s) for s in params.symbols] if params else [],
                       "nominal": [float(v) for v in params.nominal] if params and params.nominal else []},
        "symbols": symbols,
        "functions": funcs,
        "status": dict(STATUS),
        "data": meta.get("data") or {},
        **({"supervisor": dict(bundle.supervisor)} if bundle.supervisor else {}),
    }


def manifest_file(core: dict, files: dict[str, str]) -> tuple[str, str]:
    """(relative path, text) of the manifest, with the SHA-256 of each generated file of the bundle."""
    full = dict(core)
    full["files"] = {rel: sha256_bytes(text.encode("utf-8")) for rel, text in sorted(files.items())}
    return manifest_path(core["model"], core["bundle"]), canonical(full)


__all__ = ["build_core", "manifest_file", "core_sha256", "canonical"]
