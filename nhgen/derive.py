"""``nhgen derive``: render every registered bundle in memory, then write generated/ atomically."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from . import project as _project
from .errors import ArgumentError, NhgenError
from .fileio import atomic_write_tree, recover_tree, stray_temporaries
from .codegen.render import common_files, model_files, render_bundle

#: files in generated/ never considered stale
_IGNORED_DIRS = {"__pycache__"}
_IGNORED_SUFFIXES = (".pyc", ".tmp")


def resolve_models(models, all_models: bool) -> list[str]:
    from .laws import registry

    reg = registry()
    if all_models or not models:
        return list(reg)
    for m in models:
        if m not in reg:
            known = ", ".join(reg) or "none"
            raise ArgumentError("MODEL", f"unknown model '{m}' (registered: {known})")
    return list(dict.fromkeys(models))


#: what a derivation depends on in the package: the maths, the code generator and its templates
_DERIVATION_SOURCES = ("spec", "symbolic", "codegen", "model", "laws.py", "derive.py",
                       "templates/numpy", "templates/casadi", "templates/c")


def inputs_digest(project=None) -> str:
    """SHA-256 of everything a derivation reads: nhgen's and SymPy's versions, its derivation code and templates,
    the modules of the ``nhgen.laws`` plug-ins, and the project's model-side files (models,
    controllers, trajectories, estimators; not NXT apps or scenarios).  Recorded per bundle in the
    local cache :data:`CACHE` of the generated folder (not committed): a bundle whose inputs and
    files are unchanged since the last ``nhgen derive`` there is not derived again."""
    import hashlib
    import importlib.metadata
    import importlib.util

    from . import __version__

    proj = project or _project.current()
    pkg = Path(__file__).resolve().parent
    import sympy

    h = hashlib.sha256(f"nhgen {__version__}, sympy {sympy.__version__}\n".encode())

    def add(label: str, path: Path):
        h.update(label.encode() + b"\0" + path.read_bytes() + b"\0")

    for part in _DERIVATION_SOURCES:
        p = pkg / part
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file() and "__pycache__" not in q.parts)
        for q in files:
            add("nhgen/" + q.relative_to(pkg).as_posix(), q)
    for ep in sorted(importlib.metadata.entry_points(group="nhgen.laws"), key=lambda e: e.name):
        spec = importlib.util.find_spec(ep.value.split(":")[0])
        if spec and spec.origin and not Path(spec.origin).resolve().is_relative_to(pkg):
            add("plugin/" + ep.value, Path(spec.origin))
    skip = [proj.apps.resolve(), proj.scenarios.resolve()]
    if proj.models.is_dir():
        for q in sorted(proj.models.rglob("*.toml")):
            r = q.resolve()
            if any(r.is_relative_to(s) for s in skip):
                continue
            add("project/" + q.relative_to(proj.models).as_posix(), q)
    return h.hexdigest()


#: the local derive cache in the generated folder (a dotfile: never a generated file; not committed)
CACHE = ".nhgen-cache.json"


def _read_cache(root: Path | None) -> dict:
    import json
    if root is None:
        return {"bundles": {}}
    try:
        data = json.loads((root / CACHE).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return {"bundles": {}}
    return data if isinstance(data, dict) and isinstance(data.get("bundles"), dict) else {"bundles": {}}


def _write_cache(root: Path, entries: dict) -> None:
    """Record the inputs and file hashes of the bundles just written or confirmed.  The cache only
    saves time, so one that cannot be written is not an error."""
    import json

    from .fileio import atomic_write_text
    data = _read_cache(root)
    data["bundles"].update(entries)
    try:
        atomic_write_text(root / CACHE, json.dumps(data, indent=1, sort_keys=True) + "\n", argument="generated/")
    except NhgenError:
        pass


def _cached_bundle(root: Path, key: str, digest: str, cache: dict) -> dict[str, str] | None:
    """The bundle's files as on disk, if the cache records these inputs for it and every file still
    has the SHA-256 recorded then; None when it must be derived."""
    from .spec.manifest import sha256_bytes

    entry = cache["bundles"].get(key)
    if not isinstance(entry, dict) or entry.get("inputs") != digest or not isinstance(entry.get("files"), dict):
        return None
    out = {}
    try:
        for rel, sha in entry["files"].items():
            data = (root / rel).read_bytes()
            if sha256_bytes(data) != sha:
                return None
            out[rel] = data.decode("utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    return out


def render_models(models: list[str], progress=True, root: Path | None = None, cache: bool = True,
                  entries: dict | None = None) -> dict[str, str]:
    """All files (relative to generated/) for ``models``; raises before anything is written.

    With ``cache``, a bundle that the local cache of ``root`` records with the current
    :func:`inputs_digest`, and whose files are untouched, is taken from disk instead of derived.
    ``entries`` (a dict) receives the cache entries of this run."""
    from .laws import registry
    from .spec.manifest import sha256_bytes

    reg = registry()
    digest = inputs_digest()
    cached = _read_cache(root) if cache else {"bundles": {}}
    entries = {} if entries is None else entries
    files: dict[str, str] = {}
    for model in models:
        if reg[model]:
            files.update(model_files(model, list(reg[model])))
        for bname, fn in reg[model].items():
            t0 = time.perf_counter()
            key = f"{model}/{bname}"
            hit = _cached_bundle(root, key, digest, cached) if (cache and root is not None) else None
            if hit is not None:
                files.update(hit)
                entries[key] = cached["bundles"][key]
                if progress:
                    print(f"nhgen derive: {key}: unchanged inputs, not derived", file=sys.stderr)
                continue
            bundle = fn()
            rb = render_bundle(bundle)
            if bundle.model != model or bundle.name != bname:
                raise NhgenError(f"law {key} returned a bundle named {bundle.model}/{bundle.name}")
            files.update(rb.files)
            entries[key] = {"inputs": digest,
                            "files": {r: sha256_bytes(x.encode("utf-8")) for r, x in sorted(rb.files.items())}}
            if progress:
                print(f"nhgen derive: {key}: {len(rb.flats)} function(s), "
                      f"{sum(f.op_count() for f in rb.flats)} ops, {time.perf_counter() - t0:.1f} s",
                      file=sys.stderr)
    if files:
        files.update(common_files())
    return files


def existing_files(root: Path, model: str) -> list[str]:
    out = []
    base = root / model
    if not base.is_dir():
        return out
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if d not in _IGNORED_DIRS)
        for fn in sorted(filenames):
            if fn.endswith(_IGNORED_SUFFIXES) or fn.startswith("."):
                continue
            out.append(str((Path(dirpath) / fn).relative_to(root)))
    return out


def diff(files: dict[str, str], models: list[str], root: Path) -> dict[str, list[str]]:
    """stale (differs), missing (not on disk) and extra (no longer produced) files."""
    res = {"stale": [], "missing": [], "extra": []}
    for rel, text in sorted(files.items()):
        p = root / rel
        if not p.is_file():
            res["missing"].append(rel)
        elif p.read_bytes() != text.encode("utf-8"):
            res["stale"].append(rel)
    scopes = list(models) + (["c_common"] if files else [])
    for m in scopes:
        for rel in existing_files(root, m):
            if rel not in files:
                res["extra"].append(rel)
    return res


def derive(models=(), all_models=False, check=False, root: Path | None = None, progress=True,
           cache: bool = True) -> int:
    root = Path(root) if root else _project.current().generated
    if not check:
        rep = recover_tree(root, argument="generated/")
        for kind in ("completed", "rolled_back", "removed_temporaries"):
            for rel in rep[kind]:
                print(f"nhgen derive: interrupted earlier write: {kind.replace('_', ' ')}: {rel}", file=sys.stderr)
    names = resolve_models(list(models), all_models)
    entries: dict = {}
    files = render_models(names, progress=progress, root=root, cache=cache, entries=entries)
    d = diff(files, names, root)
    if check:
        bad = [(k, r) for k in ("stale", "missing", "extra") for r in d[k]]
        # an interrupted earlier write (journal or temporaries): the next `nhgen derive` completes or undoes it
        bad += [("unfinished write", str(p.relative_to(root))) for p in stray_temporaries(root)]
        for kind, rel in bad:
            print(f"nhgen derive --check: {kind}: generated/{rel}", file=sys.stderr)
        if bad:
            print(f"nhgen derive --check: {len(bad)} file(s) differ; run `nhgen derive "
                  f"{' '.join(names) if not all_models else '--all'}`", file=sys.stderr)
            return 1
        print(f"nhgen derive --check: up to date: {len(files)} file(s) of {', '.join(names) or 'no model'} "
              f"in {root}", file=sys.stderr)
        return 0
    changed = {root / rel: files[rel] for rel in d["stale"] + d["missing"]}
    # one journalled transaction: a kill leaves the old tree, or a journal the next run completes
    atomic_write_tree(changed, argument="generated/", root=root, remove=[root / rel for rel in d["extra"]])
    _write_cache(root, entries)
    for rel in d["stale"] + d["missing"]:
        print(f"nhgen derive: wrote generated/{rel}", file=sys.stderr)
    for rel in d["extra"]:
        print(f"nhgen derive: removed stale generated/{rel}", file=sys.stderr)
    if not (d["stale"] or d["missing"] or d["extra"]):
        print(f"nhgen derive: up to date: {len(files)} file(s) in {root}", file=sys.stderr)
    return 0


__all__ = ["derive", "render_models", "diff"]
