"""Atomic, deterministic file output.

Nothing nhgen writes is ever half-written:

* One file is written to a temporary sibling and moved into place with
  ``os.replace`` (:func:`atomic_write_bytes`).
* A set of files (``nhgen derive``, ``deploy``, ``init``) is rendered completely
  in memory first, then written as one journalled transaction
  (:func:`atomic_write_tree`): the temporaries are staged, a journal in the tree's
  root records the plan, and only then are the temporaries renamed into place.
  A process killed at any point leaves either the old tree or, once the journal
  says "commit", a tree that :func:`recover_tree` completes on the next run.
  No temporary survives recovery.
* An output path is only ever written as a regular file.  An existing symbolic
  link, directory, FIFO, socket or device at that path is refused with a
  one-line :class:`~nhgen.errors.ArgumentError`, never replaced.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import stat
import tempfile
from pathlib import Path
from typing import Iterable, Mapping

from .errors import ArgumentError

try:                       # POSIX; without it, tree writes are journalled but not locked
    import fcntl
except ImportError:        # pragma: no cover - not on the supported platforms
    fcntl = None

#: The journal of an unfinished tree write, in the tree's root.
JOURNAL = ".nhgen-journal.json"
#: Names of the temporaries nhgen creates: ``.NAME.XXXXXXXX.tmp``.
_TEMP_RE = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")


def _file_mode() -> int:
    """The mode an ordinary ``open(path, "w")`` would give: 0o666 less the umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_MODE = _file_mode()


# --------------------------------------------------------------------------- checks
def _kind(mode: int) -> str:
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    return "not a regular file"


def refuse_non_regular(path: str | os.PathLike, argument: str) -> None:
    """Refuse ``path`` if something other than a regular file is there (a symlink included)."""
    path = Path(path)
    if str(path) == "" or path.name in ("", ".", ".."):
        raise ArgumentError(argument, f"{str(path)!r} is not a file name")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except NotADirectoryError:
        raise ArgumentError(argument, f"cannot write {path}: a parent is not a directory") from None
    except OSError as exc:
        raise ArgumentError(argument, f"cannot write {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ArgumentError(argument, f"{path} is {_kind(st.st_mode)}; only a regular file is "
                                      "written there, so it is left alone")


def _check_writable_dir(directory: Path, argument: str) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ArgumentError(argument, f"cannot create directory {directory}: {exc.strerror}") from None
    if not os.access(directory, os.W_OK):
        raise ArgumentError(argument, f"directory {directory} is not writable")


def check_writable(path: str | os.PathLike, argument: str) -> None:
    """Fail fast, before a long computation, if ``path`` cannot be written atomically."""
    path = Path(path)
    refuse_non_regular(path, argument)
    _check_writable_dir(path.parent, argument)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise ArgumentError(argument, f"cannot write in {path.parent}: {exc.strerror or exc}") from None
    finally:
        _discard(tmp)


def check_output_paths(plot=None, json=None) -> None:  # noqa: A002 - the option's name
    """Check output options before a run: ``check_output_paths(args.plot, args.json)``.

    Also accepts one mapping ``{"--plot": path, "--json": path, ...}``; ``None`` means
    the option was not given.  An empty name (``--json=``), two options naming the
    same file, or a path that cannot be written as a regular file is an
    :class:`ArgumentError` naming the option.
    """
    if isinstance(plot, Mapping):
        if json is not None:
            raise TypeError("give either a mapping or (plot, json)")
        paths = dict(plot)
    else:
        paths = {"--plot": plot, "--json": json}
    seen: dict[str, str] = {}
    for argument, path in paths.items():
        if path is None:
            continue
        if not str(path).strip():
            raise ArgumentError(argument, "empty file name (drop the option or give a file)")
        if str(path).endswith(os.sep):
            raise ArgumentError(argument, f"{path} names a directory, not a file")
        real = os.path.realpath(os.path.abspath(path))
        if real in seen:
            raise ArgumentError(argument, f"same file as {seen[real]} ({path}): one output would "
                                          "overwrite the other")
        seen[real] = argument
        check_writable(path, argument)


# --------------------------------------------------------------------------- one file
def _write_temp(path: Path, data: bytes) -> str:
    """A new temporary sibling of ``path`` holding ``data``, flushed to disk."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _MODE)   # mkstemp creates 0600
    except BaseException:
        _discard(tmp)
        raise
    return tmp


def atomic_write_bytes(path: str | os.PathLike, data: bytes, argument: str = "output") -> None:
    """Write ``data`` to ``path`` atomically (temp file + rename); only over a regular file."""
    path = Path(path)
    refuse_non_regular(path, argument)
    _check_writable_dir(path.parent, argument)
    tmp = None
    try:
        tmp = _write_temp(path, data)
        refuse_non_regular(path, argument)     # again, just before the rename
        os.replace(tmp, path)
        tmp = None
    except BaseException as exc:
        _discard(tmp)
        if isinstance(exc, OSError):
            raise ArgumentError(argument, f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def _discard(tmp) -> None:
    if tmp is None:
        return
    try:
        os.unlink(tmp)
    except OSError:
        pass


def atomic_write_text(path: str | os.PathLike, text: str, argument: str = "output") -> None:
    atomic_write_bytes(path, text.encode("utf-8"), argument)


def write_json(path: str | os.PathLike, obj, argument: str = "--json") -> None:
    """Write ``obj`` as sorted, indented JSON, atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n", argument)


# --------------------------------------------------------------------------- a tree of files
@contextlib.contextmanager
def _tree_lock(root: Path):
    """An exclusive ``flock`` on the root directory: one tree write or recovery at a time."""
    if fcntl is None:
        yield
        return
    fd = os.open(root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)           # releases the lock


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_journal(root: Path, record: dict) -> None:
    path = root / JOURNAL
    tmp = _write_temp(path, (json.dumps(record, indent=1, sort_keys=True) + "\n").encode())
    os.replace(tmp, path)
    _fsync_dir(root)


def _read_journal(root: Path) -> dict | None:
    path = root / JOURNAL
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    try:
        record = json.loads(text)
        if record.get("version") != 1 or record.get("state") not in ("prepare", "commit"):
            raise ValueError("unknown journal")
        writes = [(str(t), str(d)) for t, d in record["writes"]]
        removes = [str(r) for r in record.get("removes", [])]
    except (ValueError, TypeError, KeyError, AttributeError):
        # Not a journal nhgen can read: nothing was committed by it, so only its
        # temporaries (found by name in recovery) are discarded.
        return {"state": "unreadable", "writes": [], "removes": []}
    for rel in [r for pair in writes for r in pair] + removes:
        if os.path.isabs(rel) or ".." in Path(rel).parts:
            return {"state": "unreadable", "writes": [], "removes": []}
    return {"state": record["state"], "writes": writes, "removes": removes}


def _apply(root: Path, writes, removes) -> list[str]:
    """Roll a committed journal forward: every staged temporary into place, removals done."""
    done = []
    dirs = set()
    for tmp_rel, target_rel in writes:
        tmp, target = root / tmp_rel, root / target_rel
        if tmp.exists():
            os.replace(tmp, target)
            done.append(target_rel)
        dirs.add(target.parent)
    for rel in removes:
        with contextlib.suppress(FileNotFoundError):
            (root / rel).unlink()
            done.append(rel)
        dirs.add((root / rel).parent)
    for d in sorted(dirs):
        _fsync_dir(d)
    return done


def _recover(root: Path) -> dict:
    report = {"completed": [], "rolled_back": [], "removed_temporaries": []}
    journal = _read_journal(root)
    if journal is None:
        return report
    if journal["state"] == "commit":
        report["completed"] = _apply(root, journal["writes"], journal["removes"])
    else:
        for tmp_rel, target_rel in journal["writes"]:
            with contextlib.suppress(FileNotFoundError):
                (root / tmp_rel).unlink()
            report["rolled_back"].append(target_rel)
    (root / JOURNAL).unlink()
    _fsync_dir(root)
    return report


def stray_temporaries(root: str | os.PathLike) -> list[Path]:
    """Temporaries (``.NAME.XXXXXXXX.tmp``) and an unfinished journal under ``root``, sorted."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for name in filenames:
            if _TEMP_RE.match(name) or (name == JOURNAL and Path(dirpath) == root):
                found.append(Path(dirpath) / name)
    return sorted(found)


def recover_tree(root: str | os.PathLike, argument: str = "output") -> dict:
    """Finish or undo an interrupted :func:`atomic_write_tree` under ``root``; call before reading it.

    A journal in state "commit" is completed (its staged files are renamed into
    place), one in state "prepare" is rolled back (the targets were never
    touched).  Then every remaining nhgen temporary under ``root`` is deleted.
    Returns ``{"completed": [...], "rolled_back": [...], "removed_temporaries": [...]}``
    with paths relative to ``root``.
    """
    root = Path(root)
    if not root.is_dir():
        return {"completed": [], "rolled_back": [], "removed_temporaries": []}
    try:
        with _tree_lock(root):
            report = _recover(root)
            for tmp in stray_temporaries(root):
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                    report["removed_temporaries"].append(str(tmp.relative_to(root)))
    except OSError as exc:
        raise ArgumentError(argument, f"cannot recover {root}: {exc.strerror or exc}") from None
    return report


def atomic_write_tree(files: Mapping[str | os.PathLike, str | bytes], argument: str = "output",
                      root: str | os.PathLike | None = None,
                      remove: Iterable[str | os.PathLike] = ()) -> None:
    """Write several files (and delete ``remove``) as one journalled transaction.

    All contents must be fully rendered before the call.  ``root`` (default: the
    deepest directory holding every path) gets the journal :data:`JOURNAL` while
    the write runs.  Steps: an interrupted earlier write under ``root`` is
    recovered; every target is checked (a regular file or absent); the plan is
    journalled ("prepare"); every file is written to a temporary sibling and
    flushed; the journal says "commit"; the temporaries are renamed into place and
    the removals done; the journal is deleted.  A failure before "commit" leaves
    every target untouched and no temporary; a kill after it is completed by
    :func:`recover_tree`.
    """
    items = sorted(((Path(p), c) for p, c in files.items()), key=lambda kv: str(kv[0]))
    removals = sorted(Path(p) for p in remove)
    targets = [p for p, _ in items] + removals
    if not targets:
        return
    if root is None:
        root = Path(os.path.commonpath([str(p.absolute().parent) for p in targets]))
    root = Path(root).absolute()
    rel = {}
    for p in targets:
        try:
            rel[p] = str(p.absolute().relative_to(root))
        except ValueError:
            raise ValueError(f"{p} is outside the tree root {root}") from None
    for p in targets:
        refuse_non_regular(p, argument)
    _check_writable_dir(root, argument)
    for p, _ in items:
        _check_writable_dir(p.parent, argument)

    with _tree_lock(root):
        _recover(root)
        token = secrets.token_hex(4)
        plan = [(p, p.parent / f".{p.name}.{token}.tmp", c) for p, c in items]
        record = {"version": 1, "writes": [[str(t.absolute().relative_to(root)), rel[p]] for p, t, _ in plan],
                  "removes": [rel[p] for p in removals]}
        path = None
        created: list[Path] = []
        try:
            _write_journal(root, {**record, "state": "prepare"})
            for path, tmp, content in plan:
                data = content.encode("utf-8") if isinstance(content, str) else content
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                created.append(tmp)
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.chmod(tmp, _MODE)
            for d in sorted({t.parent for _, t, _ in plan}):
                _fsync_dir(d)
            for p in targets:                  # again, just before committing
                refuse_non_regular(p, argument)
            _write_journal(root, {**record, "state": "commit"})
        except BaseException as exc:
            for tmp in created:
                _discard(tmp)
            _discard(root / JOURNAL)
            if isinstance(exc, OSError):
                raise ArgumentError(argument, f"cannot write {path or root}: {exc.strerror or exc}") from None
            raise
        try:
            _apply(root, record["writes"], record["removes"])
            (root / JOURNAL).unlink()
            _fsync_dir(root)
        except OSError as exc:
            raise ArgumentError(argument, f"write of {root} interrupted ({exc.strerror or exc}); "
                                          "the next run completes it") from None
