"""What every ``nhgen simulate`` scenario shares on the command line and in its outputs.

* ``--plot FILE``, ``--json FILE``, ``--quiet`` (:func:`add_output_arguments`),
  checked before anything runs (:func:`check_output_paths`: an empty path, the
  same file for both, an unsupported plot suffix or an unwritable place is a
  one-line error, exit code 2);
* JSON through :func:`nhgen.fileio.write_json` (atomic, sorted keys; numpy
  values converted, non-finite values become ``null``);
* figures on a headless Agg canvas (:func:`new_figure`), rendered in memory and
  written atomically (:func:`save_figure`);
* the exit code of a run (:func:`exit_code`): 0 converged, 1 ran but did not
  converge (bad input is 2, raised as :class:`~nhgen.errors.ArgumentError`).
"""
from __future__ import annotations

import argparse
import io
import math
from pathlib import Path
from typing import Mapping

import numpy as np

from .. import fileio
from ..errors import ArgumentError

__all__ = ["add_output_arguments", "check_output_paths", "write_json_result", "jsonable", "new_figure",
           "save_figure", "positive_float", "nonnegative_int", "nonnegative_float", "exit_code", "PLOT_FORMATS"]

PLOT_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}
EXIT_CONVERGED, EXIT_NOT_CONVERGED = 0, 1


def exit_code(converged: bool) -> int:
    """0 when the run converged, 1 when it ran to the end without converging."""
    return EXIT_CONVERGED if converged else EXIT_NOT_CONVERGED


def positive_float(text: str) -> float:
    """argparse ``type=`` for strictly positive finite floats."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text}")
    return v


def _integer(text, minimum: int):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < minimum:
        raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
    return v


def nonnegative_int(text):
    """argparse ``type=`` for integers >= 0 (seeds, counts)."""
    return _integer(text, 0)


def positive_int(text):
    """argparse ``type=`` for integers >= 1 (runs, workers, chunk sizes)."""
    return _integer(text, 1)


def nonnegative_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be finite and >= 0, got {text}")
    return v


def add_output_arguments(parser) -> None:
    """``--plot FILE``, ``--json FILE`` and ``--quiet`` (no progress on stderr)."""
    parser.add_argument("--plot", metavar="FILE", help="write the figures to FILE (.png, .pdf or .svg)")
    parser.add_argument("--json", metavar="FILE", help="write the reported figures to FILE as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress messages on stderr")


def jsonable(obj):
    """Convert numpy scalars/arrays (recursively) to JSON types; non-finite floats -> None."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def write_json_result(path, obj, argument: str = "--json") -> None:
    """Write ``obj`` (numpy allowed) as sorted JSON, atomically."""
    fileio.write_json(path, jsonable(obj), argument)


def _plot_format(path, argument="--plot") -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in PLOT_FORMATS:
        raise ArgumentError(argument, f"unsupported plot format {suffix or '(none)'!r} "
                                      f"(use {', '.join(sorted(PLOT_FORMATS))})")
    return PLOT_FORMATS[suffix]


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(10.0, 7.5), **kwargs):
    """A figure and its axes on an Agg canvas (headless, independent of pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kwargs)
    return fig, axes


def save_figure(fig, path, argument: str = "--plot", dpi: int = 120) -> None:
    """Render ``fig`` in memory, then write it atomically (:func:`nhgen.fileio.atomic_write_bytes`)."""
    fmt = _plot_format(path, argument)
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    fileio.atomic_write_bytes(path, buf.getvalue(), argument)


def check_output_paths(args) -> None:
    """Fail fast, before a long run: an empty ``--plot=``/``--json=``, the same file for both, an
    unwritable path (:func:`nhgen.fileio.check_output_paths`) or an unsupported plot suffix is a
    one-line error (nothing is run or written)."""
    plot, js = getattr(args, "plot", None), getattr(args, "json", None)
    fileio.check_output_paths({"--plot": plot, "--json": js})
    if plot is not None:
        _plot_format(plot)
