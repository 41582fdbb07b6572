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


#: at most this many worker processes, whatever ``jobs`` asks for
MAX_JOBS = 8


def default_jobs() -> int:
    """Worker processes for ``nhgen derive``: the CPUs this process may use, at most 4."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(n, 4))


def _derive_bundle(model: str, bname: str) -> dict:
    """Derive and render one registered bundle: its files, function and op counts, CPU seconds."""
    from .laws import registry

    t0 = time.perf_counter()
    bundle = registry()[model][bname]()
    if bundle.model != model or bundle.name != bname:
        raise NhgenError(f"law {model}/{bname} returned a bundle named {bundle.model}/{bundle.name}")
    rb = render_bundle(bundle)
    return {"files": rb.files, "functions": len(rb.flats), "ops": sum(f.op_count() for f in rb.flats),
            "seconds": time.perf_counter() - t0}


def _worker_init(project_root) -> None:
    """A worker derives in the parent's project (already so after fork; needed after spawn)."""
    _project.use(project_root)


def _worker(model: str, bname: str) -> dict:
    """:func:`_derive_bundle` in a worker process.  A user error comes back as its class, message
    and attributes (``ModelError`` does not pickle through its own constructor) and is raised
    again in the parent, unchanged."""
    try:
        return _derive_bundle(model, bname)
    except NhgenError as exc:
        return {"error": (type(exc), str(exc), dict(vars(exc)))}


def _raise_worker_error(err) -> None:
    cls, message, attrs = err
    exc = cls.__new__(cls)
    Exception.__init__(exc, message)
    exc.__dict__.update(attrs)
    raise exc


def _pool(jobs: int):
    import concurrent.futures
    import multiprocessing

    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    return concurrent.futures.ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_worker_init,
        initargs=(str(_project.current().root),))


def _derived(todo: list[tuple[str, str]], jobs: int, hints: dict):
    """Yield ``(key, result)`` of :func:`_derive_bundle` for every ``(model, bundle)`` of ``todo``,
    in ``todo``'s order.  With ``jobs`` > 1 and more than one bundle, the bundles are derived in
    that many worker processes, the slowest of the last run (``hints``: key -> seconds) first;
    the first error in ``todo``'s order is raised and the remaining work cancelled."""
    jobs = max(1, min(jobs, MAX_JOBS, len(todo)))
    if jobs == 1:
        for model, bname in todo:
            yield f"{model}/{bname}", _derive_bundle(model, bname)
        return
    from concurrent.futures.process import BrokenProcessPool

    order = sorted(range(len(todo)), key=lambda i: -float(hints.get("/".join(todo[i]), 0.0)))
    pool = _pool(jobs)
    try:
        futures = {}
        for i in order:
            futures[i] = pool.submit(_worker, *todo[i])
        for i, (model, bname) in enumerate(todo):
            try:
                res = futures[i].result()
            except BrokenProcessPool:
                raise NhgenError(f"a derive worker process ended abruptly (out of memory?) before {model}/{bname} "
                                 f"was derived; nothing was written; try --jobs 1") from None
            if "error" in res:
                _raise_worker_error(res["error"])
            yield f"{model}/{bname}", res
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _hint(entry) -> float:
    try:
        return float(entry.get("seconds", 0.0))
    except (AttributeError, TypeError, ValueError):
        return 0.0


def render_models(models: list[str], progress=True, root: Path | None = None, cache: bool = True,
                  entries: dict | None = None, jobs: int | None = None) -> dict[str, str]:
    """All files (relative to generated/) for ``models``; raises before anything is written.

    With ``cache``, a bundle that the local cache of ``root`` records with the current
    :func:`inputs_digest`, and whose files are untouched, is taken from disk instead of
    derived.  The others are derived in ``jobs`` worker processes (default
    :func:`default_jobs`; 1 derives in this process); the files are the same either way.
    ``entries`` (a dict) receives the cache entries of this run."""
    from .laws import registry

    if jobs is not None and (not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1):
        raise ArgumentError("--jobs", f"must be a whole number of at least 1, got {jobs!r}")
    reg = registry()
    digest = inputs_digest()
    previous = _read_cache(root)
    cached = previous if cache else {"bundles": {}}
    entries = {} if entries is None else entries
    files: dict[str, str] = {}
    todo: list[tuple[str, str]] = []
    hits: dict[str, dict[str, str]] = {}
    for model in models:
        for bname in reg[model]:
            key = f"{model}/{bname}"
            hit = _cached_bundle(root, key, digest, cached) if (cache and root is not None) else None
            if hit is None:
                todo.append((model, bname))
            else:
                hits[key] = hit
    if not previous["bundles"] and root is not None:
        # a new --out folder: the schedule may still follow the project's last derive
        try:
            previous = _read_cache(_project.current().generated)
        except NhgenError:
            pass
    hints = {k: _hint(v) for k, v in previous["bundles"].items()}
    results = _derived(todo, default_jobs() if jobs is None else jobs, hints)
    try:
        _collect(models, reg, files, hits, cached, entries, results, digest, progress)
    finally:
        results.close()         # stops the workers if anything above raised
    if files:
        files.update(common_files())
    return files


def _collect(models, reg, files, hits, cached, entries, results, digest, progress) -> None:
    """Files and cache entries of every bundle, in registry order (cached or derived)."""
    from .spec.manifest import sha256_bytes

    derived: dict[str, dict] = {}
    for model in models:
        if reg[model]:
            files.update(model_files(model, list(reg[model])))
        for bname in reg[model]:
            key = f"{model}/{bname}"
            if key in hits:
                files.update(hits[key])
                entries[key] = cached["bundles"][key]
                if progress:
                    print(f"nhgen derive: {key}: unchanged inputs, not derived", file=sys.stderr)
                continue
            while key not in derived:
                k, res = next(results)
                derived[k] = res
            res = derived.pop(key)
            files.update(res["files"])
            entries[key] = {"inputs": digest, "seconds": round(res["seconds"], 2),
                            "files": {r: sha256_bytes(x.encode("utf-8")) for r, x in sorted(res["files"].items())}}
            if progress:
                print(f"nhgen derive: {key}: {res['functions']} function(s), {res['ops']} ops, "
                      f"{res['seconds']:.1f} s", file=sys.stderr)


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
           cache: bool = True, jobs: int | None = None) -> int:
    root = Path(root) if root else _project.current().generated
    if not check:
        rep = recover_tree(root, argument="generated/")
        for kind in ("completed", "rolled_back", "removed_temporaries"):
            for rel in rep[kind]:
                print(f"nhgen derive: interrupted earlier write: {kind.replace('_', ' ')}: {rel}", file=sys.stderr)
    names = resolve_models(list(models), all_models)
    entries: dict = {}
    files = render_models(names, progress=progress, root=root, cache=cache, entries=entries, jobs=jobs)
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
