"""Figures of the Chapter 2 scenarios (``robot-track``, ``robot-coordinate``, ``robot-avoid``).

Every axis carries its unit, every drawn element is in its panel's legend
(obstacles, limit cycles, markers included), each robot keeps one colour
for its reference, its path and its markers, and the figure title names the
scenario and its key figures.  Angles are in degrees.
"""
from __future__ import annotations

import math

import numpy as np

from ..loop import wrap_angle
from ..output import new_figure

__all__ = ["plot_track", "plot_coordinate", "plot_avoid", "circle"]


def circle(ax, c, r, label=None, **kw):
    th = np.linspace(0, 2 * np.pi, 200)
    return ax.plot(c[0] + r * np.cos(th), c[1] + r * np.sin(th), label=label, **kw)


def _obstacles(a, obstacles, margin=None, label="obstacle"):
    """Obstacle boundaries (and their limit cycles) as single labelled lines."""
    if not obstacles:
        return
    th = np.linspace(0, 2 * np.pi, 200)

    def joined(radius_of):
        xs, ys = [], []
        for o in obstacles:
            xs += list(o.centre[0] + radius_of(o) * np.cos(th)) + [math.nan]
            ys += list(o.centre[1] + radius_of(o) * np.sin(th)) + [math.nan]
        return xs, ys

    a.plot(*joined(lambda o: o.radius), color="gray", lw=1.2,
           label=f"{label}s (radius {', '.join(f'{o.radius:g}' for o in obstacles)} m)")
    if margin is not None:
        a.plot(*joined(lambda o: o.radius + margin), color="gray", ls=":", lw=1.0,
               label=f"limit cycles (radius + {margin:g} m)")


def _xy(a, title):
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x (m)"), a.set_ylabel("y (m)"), a.set_title(title)
    a.legend(fontsize=7)


def plot_track(out, runs, obstacles):
    fig, ax = new_figure(2, 3, figsize=(16, 9))
    a = ax[0][0]
    r = runs["closed_loop"]
    a.plot(r.reference[:, 0], r.reference[:, 1], "k-", label="reference")
    a.plot(runs["open_loop"].encoder[:, 0], runs["open_loop"].encoder[:, 1], "r--", label="open loop (encoder)")
    a.plot(r.encoder[:, 0], r.encoder[:, 1], "b-.", label="closed loop (encoder)")
    _obstacles(a, obstacles)
    _xy(a, "Figs. 2.3, 2.4: paths from encoder signals")
    for j, name in enumerate(("open_loop", "closed_loop")):
        e = runs[name].error("encoder") * 100
        b = ax[0][1 + j]
        b.plot(runs[name].t, e[:, 0], label="ex (longitudinal)")
        b.plot(runs[name].t, e[:, 1], label="ey (lateral)")
        b.set_title(f"Fig. 2.5: {name.replace('_', ' ')} error (encoder, (2.5)); "
                    f"max {100 * out[name]['max_error_encoder']:.2f} cm")
        b.set_xlabel("time (s)"), b.set_ylabel("tracking error (cm)"), b.legend(fontsize=7)
    for j, (name, title) in enumerate((("closed_loop", "Fig. 2.6: low slip"), ("high_slip", "Fig. 2.8: high slip"))):
        rr = runs[name]
        b = ax[1][j]
        b.plot(rr.reference[:, 0], rr.reference[:, 1], "k-", label="reference")
        b.plot(rr.encoder[:, 0], rr.encoder[:, 1], "b-.", label="encoder pose")
        b.plot(rr.camera[:, 0], rr.camera[:, 1], "g.", ms=1.5, label="camera pose (20 Hz)")
        b.plot(rr.true[:, 0], rr.true[:, 1], color="C1", lw=0.8, label="true pose")
        _xy(b, title)
    rr = runs["high_slip"]
    ec = rr.error("camera") * 100
    b = ax[1][2]
    b.plot(rr.t, ec[:, 0], label="ex (longitudinal)")
    b.plot(rr.t, ec[:, 1], label="ey (lateral)")
    b.set_title(f"Fig. 2.9: camera-based error with slip; max {100 * out['high_slip']['max_error_camera']:.1f} cm")
    b.set_xlabel("time (s)"), b.set_ylabel("tracking error (cm)"), b.legend(fontsize=7)
    ratio = out["error_ratio_encoder"]
    fig.suptitle(f"robot-track: max error open loop {100 * out['open_loop']['max_error_encoder']:.1f} cm, closed "
                 f"loop {100 * out['closed_loop']['max_error_encoder']:.2f} cm (encoder), ratio "
                 + ("n/a" if ratio is None else f"{ratio:.0f}x"))
    return fig


def plot_coordinate(out, runs, cyc, phases, slots):
    fig, ax = new_figure(1, 2, figsize=(14, 6))
    a = ax[0][0]
    th = np.linspace(0, 2 * np.pi, 300)
    c, s = math.cos(cyc.phi), math.sin(cyc.phi)
    ex, ey = cyc.a * np.cos(th), cyc.b * np.sin(th)
    a.plot(cyc.centre[0] + c * ex - s * ey, cyc.centre[1] + s * ex + c * ey, "k:", lw=0.8,
           label=f"ellipse (2.18), a = {cyc.a:g} m, b = {cyc.b:g} m" + (" at t = 0" if any(cyc.centre_velocity)
                                                                          or cyc.phi_rate else ""))
    for i, r in enumerate(runs):
        col = f"C{i % 10}"
        a.plot(r.reference[:, 0], r.reference[:, 1], "-", color=col, lw=0.9, label=f"robot {i + 1} reference")
        a.plot(r.encoder[:, 0], r.encoder[:, 1], "--", color=col, lw=0.9, label=f"robot {i + 1} encoder pose")
        dt = float(r.t[1] - r.t[0])
        marks = [int(round(tm / dt)) for tm in (0, 2, 4, 6) if round(tm / dt) < len(r.t)]
        a.plot(r.encoder[marks, 0], r.encoder[marks, 1], "o", color=col, ms=5,
               label=f"robot {i + 1} at t = 0, 2, 4, 6 s")
    _xy(a, "Fig. 2.10: coordinated robots")
    b = ax[0][1]
    t = runs[0].t
    for i in range(1, len(runs)):
        col = f"C{i % 10}"
        b.plot(t, np.degrees(wrap_angle(phases[i] - phases[0])), color=col, label=f"phase {i + 1} - phase 1")
        b.axhline(math.degrees(wrap_angle(slots[i] - slots[0])), color=col, ls=":", lw=0.8,
                  label=f"slot {i + 1} - slot 1 = {math.degrees(wrap_angle(slots[i] - slots[0])):.0f} deg")
    b.set_xlabel("time (s)"), b.set_ylabel("phase difference on the ellipse (deg)")
    b.set_title("phase spacing"), b.legend(fontsize=7)
    dev = out["max_deviation_measured_encoder"]
    fig.suptitle(f"robot-coordinate: {len(runs)} robots, "
                 + (f"max deviation {100 * dev:.2f} cm (encoder) after convergence at "
                    f"{out['convergence_time']:.1f} s" if dev is not None else "not converged")
                 + ("" if out["min_inter_robot_distance"] is None
                    else f", min inter-robot distance {out['min_inter_robot_distance']:.2f} m"))
    return fig


def plot_avoid(out, run, obstacles, target, sup):
    fig, ax = new_figure(1, 2, figsize=(15, 5.5), width_ratios=(1.6, 1))
    a = ax[0][0]
    a.plot(run.reference[:, 0], run.reference[:, 1], "k-", label="reference")
    a.plot(run.encoder[:, 0], run.encoder[:, 1], "b-.", label="encoder pose")
    a.plot(run.camera[:, 0], run.camera[:, 1], "g.", ms=1.5, label="camera pose (20 Hz)")
    _obstacles(a, obstacles, sup.margin, label="obstacle at t = 0" if any(any(o.velocity) for o in obstacles)
               else "obstacle")
    for i, o in enumerate(obstacles):
        a.annotate(f"{i + 1}", o.centre, ha="center", va="center")
    moving = [o for o in obstacles if any(o.velocity)]
    if moving:
        end_t = float(run.t[-1])
        xs, ys = [], []
        for o in moving:
            end = o.at(end_t)
            xs += [o.centre[0], end[0], math.nan]
            ys += [o.centre[1], end[1], math.nan]
        a.plot(xs, ys, color="gray", lw=0.8, ls="--", label="obstacle centre tracks")
    dt = float(run.t[1] - run.t[0])
    pts = [(sw, int(round(sw["t"] / dt))) for sw in sup.switches]
    pts = [(sw, kk) for sw, kk in pts if kk < len(run.t)]
    if pts:
        a.plot([run.reference[kk, 0] for _, kk in pts], [run.reference[kk, 1] for _, kk in pts], "rs", ms=5,
               label="mode switches (reference)")
        for j, (sw, kk) in enumerate(pts):
            a.annotate(f"{j + 1}: {sw['to']}", run.reference[kk, :2], fontsize=7)
    a.plot(*target.position, "r*", ms=12, label="target")
    _xy(a, "Fig. 2.12: obstacle avoidance")
    b = ax[0][1]
    for i, o in enumerate(obstacles):
        c = np.asarray(o.centre)[None, :] + np.asarray(o.velocity)[None, :] * run.t[:, None]
        clear = np.hypot(run.true[:, 0] - c[:, 0], run.true[:, 1] - c[:, 1]) - o.radius
        b.plot(run.t, 100 * clear, color=f"C{i % 10}", label=f"obstacle {i + 1} (true pose)")
    b.axhline(0.0, color="r", lw=0.8, label="contact (clearance 0)")
    b.set_xlabel("time (s)"), b.set_ylabel("clearance to obstacle boundary (cm)")
    b.set_title("clearance over time"), b.legend(fontsize=7)
    ttt = out["time_to_target"]
    fig.suptitle(f"robot-avoid: min clearance {100 * min(out['min_clearance_true']):.1f} cm (true pose), target "
                 + ("not reached" if ttt is None else f"reached at {ttt:.1f} s"))
    return fig
