"""Chunks of a study as Dask tasks: a LocalCluster by default, or an existing scheduler.

* Each chunk (runs ``lo .. hi-1``) is one task, :func:`nhgen.study.plan.run_chunk`,
  with a key made of the study's hash and ``lo``: a chunk is computed and
  counted once, whichever worker ends up computing it.  A task lost with a
  killed worker is rescheduled by the scheduler; a task that raises is retried
  ``retries`` times.
* With ``out``, each finished chunk is written to ``out/chunks/`` (compressed
  numpy, atomic) as soon as it arrives; a study started again with the same
  definition loads those chunks instead of computing them (resume).
* ``scheduler``: ``"local"`` (a LocalCluster of ``workers`` processes, one
  thread each, dashboard on 127.0.0.1), ``"none"`` (in this process, no Dask),
  or an address ``tcp://host:port`` reached within ``timeout`` seconds.
"""
from __future__ import annotations

import io
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import ArgumentError
from ..fileio import atomic_write_bytes, write_json
from . import plan


def chunks_of(total: int, chunk: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + chunk, total)) for lo in range(0, total, chunk)]


class Progress:
    """Runs done, on stderr: a bar on a terminal, a line every few seconds otherwise."""

    def __init__(self, total: int, enabled: bool = True, every: float = 2.0):
        self.total, self.enabled, self.every = total, enabled, every
        self.t0 = self.last = time.monotonic()
        self.tty = sys.stderr.isatty()
        self.shown = -1

    def update(self, done: int, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not final and not self.tty and now - self.last < self.every:
            return
        if final and not self.tty and self.shown == done:
            return
        self.shown = done
        self.last = now
        frac = done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac)
        text = f"nhgen study: [{bar:<30}] {done}/{self.total} runs ({100 * frac:.0f}%), {now - self.t0:.1f} s"
        if self.tty:
            print("\r" + text, end="\n" if final else "", file=sys.stderr, flush=True)
        else:
            print(text, file=sys.stderr, flush=True)


def _save_chunk(out: Path, key: str, lo: int, res: dict) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **res)
    atomic_write_bytes(out / "chunks" / f"{key}_{lo:09d}.npz", buf.getvalue(), "--out")


def _load_chunks(out: Path, key: str, wanted: dict) -> dict[int, dict]:
    done = {}
    folder = out / "chunks"
    if not folder.is_dir():
        return done
    for lo, hi in wanted.items():
        f = folder / f"{key}_{lo:09d}.npz"
        if f.is_file():
            try:
                with np.load(f) as z:
                    res = {k: z[k] for k in z.files}
            except (OSError, ValueError):
                continue                      # a damaged chunk is computed again
            if len(res.get("index", ())) == hi - lo and res["index"][0] == lo:
                done[lo] = res
    return done


def prepare_out(out, spec: dict, key: str) -> None:
    out = Path(out)
    meta = out / "study.json"
    if meta.is_file():
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = {}
        if old.get("key") != key:
            raise ArgumentError("--out", f"{out} holds another study (key {old.get('key')}, this one {key}); "
                                         "choose another folder or remove it")
    write_json(meta, {"key": key, "spec": {k: v for k, v in spec.items() if k != "root"}}, "--out")


def connect(scheduler: str, workers: int, timeout: float):
    """(client, cluster or None) for ``local`` or an address; one-line errors."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ArgumentError("--scheduler", "Dask is not installed (pip install 'nhgen[study]'); "
                                           "or use --scheduler none") from None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
        return Client(cluster), cluster
    if "://" not in scheduler:
        raise ArgumentError("--scheduler", f"expected local, none or an address tcp://HOST:PORT, got {scheduler!r}")
    try:
        client = Client(scheduler, timeout=f"{timeout}s")
    except (OSError, TimeoutError) as exc:
        raise ArgumentError("--scheduler", f"cannot reach {scheduler} within {timeout:g} s "
                                           f"({type(exc).__name__})") from None
    return client, None


def execute(spec: dict, chunk: int, scheduler: str = "local", workers: int = 2, out=None, retries: int = 2,
            timeout: float = 10.0, progress: bool = True, on_chunk=None, info=print) -> dict:
    """Every run of the study; returns the merged per-run arrays (sorted by run index)."""
    key = plan.spec_key(spec)
    total = spec["runs_total"]
    todo = dict(chunks_of(total, chunk))
    done: dict[int, dict] = {}
    if out is not None:
        out = Path(out)
        prepare_out(out, spec, key)
        done = _load_chunks(out, key, todo)
        if done:
            info(f"nhgen study: resuming: {sum(len(r['index']) for r in done.values())} runs from {out / 'chunks'}")
    todo = {lo: hi for lo, hi in todo.items() if lo not in done}
    prog = Progress(total, progress)
    n_done = sum(len(r["index"]) for r in done.values())
    prog.update(n_done)

    def arrived(lo, res):
        nonlocal n_done
        if lo in done:              # never counted twice
            return
        if out is not None:
            _save_chunk(out, key, lo, res)
        done[lo] = res
        n_done += len(res["index"])
        prog.update(n_done)
        if on_chunk is not None:
            on_chunk(lo, res)

    if todo and scheduler == "none":
        for lo, hi in todo.items():
            arrived(lo, plan.run_chunk(spec, lo, hi))
    elif todo:
        from distributed import as_completed

        client, cluster = connect(scheduler, workers, timeout)
        try:
            services = (client.scheduler_info() or {}).get("services", {})
            link = client.dashboard_link if "dashboard" in services else "none (the scheduler runs without one)"
            info(f"nhgen study: Dask dashboard {link}")
            futures = {client.submit(plan.run_chunk, spec, lo, hi, key=f"nhgen-study-{key}-{lo}",
                                     retries=retries, pure=False): lo for lo, hi in todo.items()}
            for fut in as_completed(futures):
                arrived(futures[fut], fut.result())
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    prog.update(n_done, final=True)
    parts = [done[lo] for lo in sorted(done)]
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    idx = merged["index"]
    if len(idx) != total or not np.array_equal(idx, np.arange(total)):
        raise RuntimeError(f"study: runs missing or duplicated ({len(idx)} of {total})")
    return merged
