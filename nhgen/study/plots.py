"""Figures of a study: histograms and CDFs (Monte Carlo), success maps (sweeps).  Units on every axis,
every drawn element in a legend or on a labelled colour bar."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from .report import success


def _save(fig, path):
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue(), "--plot")


def _cdf(ax, v, label):
    v = np.sort(np.asarray(v, dtype=float)[np.isfinite(v)])
    if v.size:
        ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=label)


def plot_montecarlo(summary: dict, P: dict, res: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = success(res)
    fig, ax = plt.subplots(2, 2, figsize=(10, 8))
    lo, hi = summary["success_ci95_wilson"]
    fig.suptitle(f"{Path(summary['scenario']).name}: {summary['success']}/{summary['runs']} runs converged "
                 f"({100 * summary['success_rate']:.1f} %, 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)")
    rt = res["reach_time"][ok]
    a = ax[0, 0]
    if rt.size:
        a.hist(rt, bins=40, color="C0", label=f"converged runs ({rt.size})")
    a.set_xlabel("reach time (s)")
    a.set_ylabel("runs")
    a.set_title("reach time (inside every tolerance from then on)")
    a.legend(loc="best", fontsize="small")
    a = ax[0, 1]
    if P["path"] is not None or P.get("setpoint_tolerance") is not None:
        what = "target" if P["path"] is not None else "setpoint"
        _cdf(a, res["error_max_hold"], f"max distance to {what}, hold window")
        _cdf(a, res["error_rms_hold"], f"RMS distance to {what}, hold window")
        _cdf(a, res["error_final"], f"final distance to {what}")
        a.set_xlabel(f"distance to {what} (m)")
        tt = P["tracking_tolerance"] if P["path"] is not None else P["setpoint_tolerance"][0]
        if tt is not None:
            a.axvline(tt, color="k", ls=":", label=f"tolerance {tt:g} m")
    else:
        _cdf(a, res["hold_ratio"], "max |s|/tol over the hold window")
        a.axvline(1.0, color="k", ls=":", label="tolerance")
        a.set_xlabel("max |s| / tolerance (1)")
    a.set_xscale("log")
    a.set_ylabel("fraction of runs (1)")
    a.set_title("error CDF")
    a.legend(loc="best", fontsize="small")
    for j, nm in enumerate(P["inputs"][:2]):
        a = ax[1, j]
        unit = P["plant_b"].symbols.get(nm, {}).get("unit", "")
        v = res["peak_input"][:, j]
        a.hist(v[np.isfinite(v)], bins=40, color=f"C{j + 1}", label=f"peak |{nm}| per run")
        lim = (P["plant_b"].data.get("limits") or {}).get(f"{nm}_max")
        if lim is not None:
            a.axvline(lim, color="k", ls=":", label=f"{nm}_max = {lim:g} {unit}")
        g = int((res["guard_steps"] > 0).sum())
        a.set_title(f"peak input {nm}" + (f"; runs with guard hits: {g}" if j == 1 else ""))
        a.set_xlabel(f"peak |{nm}| ({unit})")
        a.set_ylabel("runs")
        a.legend(loc="best", fontsize="small")
    _save(fig, path)


def plot_sweep(summary: dict, P: dict, res: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .plan import unit_of

    axes = summary["axes"]
    vals = [np.asarray(v) for v in summary["grid"]["values"]]
    rate = np.asarray(summary["grid"]["success_rate"], dtype=float)
    per = summary["runs_per_point"]
    shape = tuple(len(v) for v in vals)
    reach = np.where(success(res), res["reach_time"], np.nan).reshape(shape + (per,))
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(reach, axis=-1)

    def label(a):
        u = unit_of(P, a["kind"], a["name"]) if a["kind"] != "initial" else \
            P["plant_b"].symbols.get(a["name"], {}).get("unit", "")
        nm = f"initial {a['name']}" if a["kind"] == "initial" else a["name"]
        return f"{nm} ({u or '1'})"

    if len(axes) == 1:
        fig, ax = plt.subplots(figsize=(8, 5))
        ax.plot(vals[0], 100 * rate, "o-", color="C0", label="success rate (%)")
        ax.set_xlabel(label(axes[0]))
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-5, 105)
        ax2 = ax.twinx()
        ax2.plot(vals[0], med, "s--", color="C1", label="median reach time (s)")
        ax2.set_ylabel("median reach time (s)")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, loc="best", fontsize="small")
        ax.set_title(f"{Path(summary['scenario']).name}: sweep of {axes[0]['name']} ({per} run(s) per point)")
    else:
        fig, ax = plt.subplots(1, 2, figsize=(12, 5))
        ext = [vals[1][0], vals[1][-1], vals[0][0], vals[0][-1]]
        for a, data, title, cl in ((ax[0], 100 * rate, "success rate", "success rate (%)"),
                                   (ax[1], med, "median reach time (converged runs)", "median reach time (s)")):
            im = a.imshow(data, origin="lower", aspect="auto", extent=ext, interpolation="nearest",
                          vmin=0 if "rate" in title else None, vmax=100 if "rate" in title else None)
            fig.colorbar(im, ax=a, label=cl)
            a.set_xlabel(label(axes[1]))
            a.set_ylabel(label(axes[0]))
            a.set_title(f"{title}; blank: none converged" if "reach" in title else title)
        fig.suptitle(f"{Path(summary['scenario']).name}: {per} run(s) per grid point")
    _save(fig, path)
