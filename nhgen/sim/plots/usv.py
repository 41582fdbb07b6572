"""Figures of the Chapter 3 scenarios (``usv-setpoint``, ``usv-track``).

Every axis carries its unit, every drawn element is in its panel's legend,
angles are in degrees (the unit the CLI takes), and the figure title names
the scenario and its key figures.  Nothing is clamped: the tracking error is
drawn on a log axis with its true values, and samples where it is exactly
zero are marked at the bottom of the axis (a log axis cannot draw 0).
"""
from __future__ import annotations

import math

import numpy as np

from ..loop import not_reached
from ..output import new_figure

__all__ = ["plot_setpoint", "plot_track", "plot_inputs", "log_with_zeros"]


def plot_inputs(a, t, u, title):
    """Surge force on the left axis (N), yaw moment on a twin right axis (N m); one legend."""
    l1 = a.step(t, u[:, 0], where="post", color="C0", label="surge force f (N, left)")
    a.set_xlabel("time (s)"), a.set_ylabel("surge force f (N)"), a.set_title(title)
    b = a.twinx()
    l2 = b.step(t, u[:, 1], where="post", color="C3", label="yaw moment T (N m, right)")
    b.set_ylabel("yaw moment T (N m)")
    lines = l1 + l2
    a.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="best")
    return b


def log_with_zeros(a, t, v, label, **kw):
    """``v >= 0`` on a log axis with its true values; exact zeros marked at the axis bottom."""
    from matplotlib.transforms import blended_transform_factory
    v = np.asarray(v, dtype=float)
    pos = np.where(v > 0, v, np.nan)
    a.set_yscale("log")
    a.plot(t, pos, label=label, **kw)
    zeros = np.flatnonzero(v == 0)
    if zeros.size:
        tr = blended_transform_factory(a.transData, a.transAxes)
        a.plot(np.asarray(t)[zeros], np.zeros(zeros.size), "v", ms=4, color="k", transform=tr, clip_on=False,
               label=f"{label}: exactly 0 ({zeros.size} samples)")
    return zeros.size


def plot_setpoint(res, report):
    fig, ax = new_figure(3, 2, figsize=(12, 11))
    x, y, psi = res.x[:, 0], res.x[:, 1], res.x[:, 2]
    xs, ys, psis = report["setpoint"]
    a = ax[0, 0]
    a.plot(x, y, label="USV path")
    a.plot(xs, ys, "r*", ms=12, label="setpoint")
    a.plot(*report["start"][:2], "ko", label="start")
    a.set_xlabel("x (m)"), a.set_ylabel("y (m)"), a.set_aspect("equal", adjustable="datalim")
    a.set_title("path (Figs. 3.3, 3.7)"), a.legend(fontsize=8)
    # psi unwrapped, in degrees; the setpoint heading drawn on the branch the vessel ends on
    psi_deg = np.degrees(np.unwrap(psi))
    psis_deg = math.degrees(psis) + 360.0 * round((psi_deg[-1] - math.degrees(psis)) / 360.0)
    for a, sig, ref, name, unit, title in (
            (ax[0, 1], x, xs, "x", "m", "x (Figs. 3.4, 3.8)"),
            (ax[1, 0], y, ys, "y", "m", "y (Figs. 3.4, 3.8)"),
            (ax[1, 1], psi_deg, psis_deg, "psi", "deg", "heading (Figs. 3.4, 3.8)")):
        a.plot(res.t, sig, label=name)
        a.axhline(ref, color="r", ls="--", lw=0.8, label=f"setpoint {name}s = {ref:.4g} {unit}")
        a.set_ylabel(f"{name} ({unit})"), a.set_xlabel("time (s)"), a.set_title(title), a.legend(fontsize=8)
    plot_inputs(ax[2, 0], res.t, res.u, "applied inputs (Figs. 3.5, 3.9)")
    a = ax[2, 1]
    for k, unit in (("s1", "rad/s"), ("s2", "m/s"), ("s3", "m/s"), ("s4", "m/s^2")):
        a.plot(res.t, res.info[k], label=f"{k} ({unit})")
    for k, ls in (("tau1", ":"), ("tau2", "-.")):
        v = report[k]
        if v is not None and math.isfinite(v):
            a.axvline(v, color="k", ls=ls, lw=0.8, label=f"{k} = {v:.2f} s (|s| < {report['reach_band']:g})")
    a.set_xlabel("time (s)"), a.set_ylabel("surface value (s1 rad/s; s2, s3 m/s; s4 m/s^2)")
    a.set_title("sliding surfaces (Figs. 3.6, 3.10)"), a.legend(fontsize=8)
    fig.suptitle(f"{report['scenario']} ({report['drag']} drag{', saturated' if report['saturate'] else ''}): "
                 f"tau1 = {not_reached(report['tau1'], '{:.2f} s')}, tau2 = {not_reached(report['tau2'], '{:.2f} s')}, "
                 f"final error {report['final_position_error']:.1e} m, {report['final_heading_error_deg']:.2f} deg")
    return fig


def plot_track(res, report):
    fig, ax = new_figure(2, 2, figsize=(12, 9))
    a = ax[0, 0]
    a.plot(res.x[:, 0], res.x[:, 1], color="C0", lw=2.5, label="USV path")
    a.plot(res.info["xt"], res.info["yt"], color="C3", ls="--", lw=1.2, zorder=3, label="target path")
    a.plot(res.x[0, 0], res.x[0, 1], "o", color="C0", label="USV start")
    a.plot(res.info["xt"][0], res.info["yt"][0], "s", color="C3", zorder=4, label="target start")
    a.set_aspect("equal", adjustable="datalim"), a.set_xlabel("x (m)"), a.set_ylabel("y (m)")
    a.set_title("paths (Figs. 3.11, 3.12)"), a.legend(fontsize=8)
    plot_inputs(ax[0, 1], res.t, res.u, "applied inputs")
    a = ax[1, 0]
    err = np.hypot(res.x[:, 0] - res.info["xt"], res.x[:, 1] - res.info["yt"])
    log_with_zeros(a, res.t, err, "position error |p - p_t|")
    tc = report["convergence_time"]
    if tc is not None and math.isfinite(tc):
        a.axvline(tc, color="k", ls=":", lw=0.8, label=f"converged, t = {tc:.2f} s")
    a.set_xlabel("time (s)"), a.set_ylabel("position error (m, log scale)"), a.set_title("tracking error")
    a.legend(fontsize=8)
    a = ax[1, 1]
    l1 = a.plot(res.t, res.info["s1"], label="s1 (3.35) (m/s, left)")
    l2 = a.plot(res.t, res.info["s2"], label="s2 (3.44) (m/s^2, left)")
    a.set_xlabel("time (s)"), a.set_ylabel("surface value (s1 m/s; s2 m/s^2)")
    b = a.twinx()
    l3 = b.plot(res.t, res.info["b"], color="C2", label="b = m22 vrx - m11 vx (3.50) (kg m/s, right)")
    eps = report["eps_b"]
    t0, t1 = float(res.t[0]), float(res.t[-1])
    l4 = b.plot([t0, t1, math.nan, t0, t1], [eps, eps, math.nan, -eps, -eps], color="C2", ls=":", lw=0.8,
                label=f"guard |b| = eps_b = {eps:g} (right)")
    b.set_ylabel("b (kg m/s)")
    lines = l1 + l2 + l3 + l4
    a.legend(lines, [ln.get_label() for ln in lines], fontsize=8)
    a.set_title("surfaces and the singular-set distance b")
    fig.suptitle(f"{report['scenario']} ({report['drag']} drag{', saturated' if report['saturate'] else ''}): RMS "
                 f"error {1000 * report['rms_position_error']:.2f} mm after convergence at "
                 f"{not_reached(report['convergence_time'], '{:.2f} s')}, min |b| = {report['min_abs_b']:.3f}")
    return fig
