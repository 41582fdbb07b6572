"""The bundle manifest: how generated code describes itself (no SymPy here).

``nhgen derive`` writes ``generated/<model>/<bundle>.manifest.json`` next to
the backend folders.  Its *core* (everything but ``files``) is embedded in
every generated module of the bundle (``MANIFEST_JSON`` and ``MANIFEST_SHA256``
in numpy and CasADi; ``MANIFEST_SHA256`` and ``<bundle>_params_default`` in
C), and ``files`` holds the SHA-256 of every generated file of the bundle.  A
manifest that does not match its module, or a module edited by hand, is
refused at load (:func:`check_module`).

Core keys::

    format      "nhgen-bundle/1"
    model, bundle, doc
    parameters  {"argument": "params", "names": [...], "nominal": [...]}
                the one parameter layout of the bundle (every function, every backend)
    symbols     {name: {"unit", "range", "nominal", "uncertainty", "source", "doc"}} (what is known)
    functions   [{"name", "doc", "inputs": [{"name", "symbols", "is_parameters"}],
                  "outputs": [{"name", "names", "safe", "lower", "upper", "doc"}],
                  "guards": [{"denominator", "eps"}], "ops"}]
    status      {"0": ..., "1": ..., "2": ...}
    data        numeric model/controller data (limits, tables, supervisor), JSON values
    supervisor  the mode switch of a hybrid law (``hybrid_step`` in the scalar modules), if any
"""
from __future__ import annotations

import hashlib
import json

FORMAT = "nhgen-bundle/1"
STATUS = {
    "0": "ok",
    "1": "singular: a guard fired (|d| < eps, the value used was +-eps)",
    "2": "non-finite input or output: every output is its safe value, clamped to its limits",
}
_CORE_KEYS = ("format", "model", "bundle", "doc", "parameters", "symbols", "functions", "status", "data",
              "supervisor")


def canonical(obj) -> str:
    """Deterministic JSON text: sorted keys, two-space indent, no NaN."""
    return json.dumps(obj, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=True) + "\n"


def core(manifest: dict) -> dict:
    return {k: manifest[k] for k in _CORE_KEYS if k in manifest}


def core_sha256(manifest: dict) -> str:
    return hashlib.sha256(canonical(core(manifest)).encode("ascii")).hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def manifest_path(model: str, bundle: str) -> str:
    """Path of the manifest relative to the generated folder."""
    return f"{model}/{bundle}.manifest.json"


def validate(manifest, where: str) -> dict:
    """Structural check of a parsed manifest; returns it or raises ``ValueError(message)``."""
    if not isinstance(manifest, dict):
        raise ValueError(f"{where}: a manifest must be a JSON object")
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{where}: format is {manifest.get('format')!r}, expected {FORMAT!r}")
    for key, typ in (("model", str), ("bundle", str), ("functions", list), ("parameters", dict),
                     ("symbols", dict), ("files", dict)):
        if not isinstance(manifest.get(key), typ):
            raise ValueError(f"{where}: key '{key}' missing or not a {typ.__name__}")
    p = manifest["parameters"]
    if not isinstance(p.get("names"), list) or not isinstance(p.get("nominal"), list) \
            or len(p["names"]) != len(p["nominal"]):
        raise ValueError(f"{where}: parameters.names and parameters.nominal must be lists of one length")
    for i, f in enumerate(manifest["functions"]):
        if not isinstance(f, dict) or not isinstance(f.get("name"), str) \
                or not isinstance(f.get("inputs"), list) or not isinstance(f.get("outputs"), list):
            raise ValueError(f"{where}: functions[{i}] needs name, inputs and outputs")
    return manifest
