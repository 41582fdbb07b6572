"""Atomic, deterministic file output.

Nothing nhgen writes is ever half-written: files are written to a temporary
file in the same directory and moved into place with ``os.replace``.  A set of
files is first rendered completely in memory, then written; if rendering fails
no file is touched.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Mapping

from .errors import ArgumentError


def _file_mode() -> int:
    """The mode an ordinary ``open(path, "w")`` would give: 0o666 less the umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_MODE = _file_mode()


def _check_writable_dir(directory: Path, argument: str) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ArgumentError(argument, f"cannot create directory {directory}: {exc.strerror}") from None
    if not os.access(directory, os.W_OK):
        raise ArgumentError(argument, f"directory {directory} is not writable")


def atomic_write_bytes(path: str | os.PathLike, data: bytes, argument: str = "output") -> None:
    """Write ``data`` to ``path`` atomically (temp file + rename)."""
    path = Path(path)
    _check_writable_dir(path.parent, argument)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, _MODE)   # mkstemp creates 0600
        os.replace(tmp, path)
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


def atomic_write_tree(files: Mapping[str | os.PathLike, str | bytes], argument: str = "output") -> None:
    """Write several files; all contents must be fully rendered before the call.

    Every file is first written to a temporary sibling; only when all temporaries
    exist are they renamed into place, so a failure while writing leaves every
    target untouched.
    """
    staged: list[tuple[str, Path]] = []
    path = None
    try:
        for path, content in sorted(files.items(), key=lambda kv: str(kv[0])):
            path = Path(path)
            _check_writable_dir(path.parent, argument)
            data = content.encode("utf-8") if isinstance(content, str) else content
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.chmod(tmp, _MODE)   # mkstemp creates 0600
            staged.append((tmp, path))
    except BaseException as exc:
        for tmp, _ in staged:
            _discard(tmp)
        if isinstance(exc, OSError):
            raise ArgumentError(argument, f"cannot write {path}: {exc.strerror or exc}") from None
        raise
    for tmp, path in staged:
        os.replace(tmp, path)


def check_writable(path: str | os.PathLike, argument: str) -> None:
    """Fail fast, before a long computation, if ``path`` cannot be written atomically."""
    path = Path(path)
    _check_writable_dir(path.parent, argument)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise ArgumentError(argument, f"cannot write in {path.parent}: {exc.strerror or exc}") from None
    finally:
        _discard(tmp)


def write_json(path: str | os.PathLike, obj, argument: str = "--json") -> None:
    """Write ``obj`` as sorted, indented JSON, atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n", argument)
