"""The scenario figures, checked through matplotlib's artist tree: units on every axis, every drawn
line in a legend, titles that name the scenario and its key figure, angles in degrees, and no value
clamped to a false floor."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest

from nhgen.model.settings import load_kanayama, load_trajectory

_UNIT = re.compile(r"\(([^)]*)\)")


def _is_twin(a):
    return a.yaxis.get_label_position() == "right"


def _siblings(fig, a):
    return [b for b in fig.axes if b is a or (b.bbox.bounds == a.bbox.bounds)]


def check_figure(fig, scenario):
    """The properties every scenario figure must have; returns {axes title: axes}."""
    title = fig._suptitle.get_text() if fig._suptitle is not None else ""
    assert title.startswith(scenario), title
    assert re.search(r"\d", title), f"no key figure in the title {title!r}"
    panels = {}
    for a in fig.axes:
        ylab = a.get_ylabel()
        assert _UNIT.search(ylab), f"y axis without a unit: {ylab!r} ({a.get_title()!r})"
        if not _is_twin(a):
            assert _UNIT.search(a.get_xlabel()), f"x axis without a unit: {a.get_xlabel()!r} ({a.get_title()!r})"
            assert a.get_title(), "panel without a title"
            panels[a.get_title()] = a
        legend_texts = set()
        for b in _siblings(fig, a):
            if b.get_legend() is not None:
                legend_texts |= {t.get_text() for t in b.get_legend().get_texts()}
        for line in a.lines:
            label = line.get_label()
            assert not label.startswith("_"), f"unlabelled line in {a.get_title()!r}"
            assert label in legend_texts, f"line {label!r} of {a.get_title()!r} is not in the legend"
            y = np.asarray(line.get_ydata(), dtype=float)
            y = y[np.isfinite(y)]
            if y.size > 5 and np.ptp(y) > 0:
                # no clamp: a line does not sit at its own floor for most of its samples
                assert np.mean(y == y.min()) < 0.5, f"line {label!r} sits at {y.min():g} (a clamp?)"
    return panels


@pytest.fixture(scope="module")
def setpoint_run():
    from nhgen.sim.scenarios.usv import run_setpoint
    return run_setpoint(1, duration=7.0, progress=False)


def test_setpoint_figure(setpoint_run):
    from nhgen.sim.plots.usv import plot_setpoint
    _, _, _, res, rep = setpoint_run
    fig = plot_setpoint(res, rep)
    panels = check_figure(fig, "usv-setpoint case 1")
    assert "tau1 = 2.44 s" in fig._suptitle.get_text()
    # the heading in degrees (the unit of --start/--setpoint), on the branch of the data
    a = next(a for t, a in panels.items() if t.startswith("heading"))
    assert "deg" in a.get_ylabel()
    psi = next(ln for ln in a.lines if ln.get_label() == "psi")
    assert np.allclose(psi.get_ydata(), np.degrees(np.unwrap(res.x[:, 2])))
    ref = next(ln for ln in a.lines if ln.get_label().startswith("setpoint"))
    assert ref.get_ydata()[0] == pytest.approx(90.0)
    s = next(a for t, a in panels.items() if t.startswith("sliding surfaces"))
    assert {ln.get_label() for ln in s.lines} >= {"s1 (rad/s)", "s2 (m/s)", "s3 (m/s)", "s4 (m/s^2)"}


def test_track_figure_draws_the_true_error_on_a_log_axis():
    from nhgen.sim.plots.usv import plot_track
    from nhgen.sim.scenarios.usv import run_track
    _, _, res, rep = run_track("line", duration=22.0, progress=False)
    fig = plot_track(res, rep)
    panels = check_figure(fig, "usv-track line")
    a = panels["tracking error"]
    assert a.get_yscale() == "log"
    line = next(ln for ln in a.lines if ln.get_label().startswith("position error"))
    err = np.hypot(res.x[:, 0] - res.info["xt"], res.x[:, 1] - res.info["yt"])
    assert np.array_equal(line.get_ydata(), err)           # the data themselves: no floor, no clamp
    assert err.min() < 1e-6                                # below the earlier 1 um floor
    paths = panels["paths (Figs. 3.11, 3.12)"]
    target = next(ln for ln in paths.lines if ln.get_label() == "target path")
    usv = next(ln for ln in paths.lines if ln.get_label() == "USV path")
    assert target.get_zorder() > usv.get_zorder()          # the target is drawn over the path


def test_exact_zeros_are_marked_not_clamped():
    from nhgen.sim.output import new_figure
    from nhgen.sim.plots.usv import log_with_zeros
    fig, ax = new_figure()
    t = np.arange(6.0)
    v = np.array([1e-3, 1e-9, 0.0, 0.0, 2e-12, 0.0])
    assert log_with_zeros(ax[0, 0], t, v, "e") == 3
    data, zeros = ax[0, 0].lines
    y = np.asarray(data.get_ydata(), dtype=float)
    assert np.array_equal(y[v > 0], v[v > 0]) and np.all(np.isnan(y[v == 0]))
    assert list(zeros.get_xdata()) == [2.0, 3.0, 5.0] and "exactly 0" in zeros.get_label()


@pytest.fixture(scope="module")
def gains():
    return load_kanayama()


def test_robot_track_figure(gains):
    from nhgen.sim.plots.robot import plot_track
    from nhgen.sim.scenarios.robot import run_track
    out, runs, obstacles = run_track(load_trajectory("tracking_demo"), gains, duration=3.0, progress=False)
    panels = check_figure(plot_track(out, runs, obstacles), "robot-track")
    labels = {ln.get_label() for ln in panels["Figs. 2.3, 2.4: paths from encoder signals"].lines}
    assert any(lab.startswith("obstacles") for lab in labels)


def test_robot_coordinate_figure_colours_per_robot(gains):
    from nhgen.sim.plots.robot import plot_coordinate
    from nhgen.sim.scenarios.robot import run_coordinate
    res = run_coordinate(load_trajectory("coordination"), gains, duration=3.0, progress=False)
    fig = plot_coordinate(*res)
    panels = check_figure(fig, "robot-coordinate")
    lines = panels["Fig. 2.10: coordinated robots"].lines
    n = len(res[1])
    for i in range(1, n + 1):
        mine = [ln for ln in lines if ln.get_label().startswith(f"robot {i} ")]
        assert len(mine) == 3                                   # reference, encoder pose, markers
        assert len({ln.get_color() for ln in mine}) == 1        # one colour per robot
        assert any(ln.get_marker() == "o" for ln in mine)       # the markers are in the legend
    assert len({ln.get_color() for ln in lines if ln.get_label().startswith("robot")}) == n


def test_robot_avoid_figure_has_a_clearance_panel(gains):
    from nhgen.sim.plots.robot import plot_avoid
    from nhgen.sim.scenarios.robot import run_avoid
    out, run, obstacles, target, sup = run_avoid(load_trajectory("avoidance"), gains, duration=3.0, progress=False)
    panels = check_figure(plot_avoid(out, run, obstacles, target, sup), "robot-avoid")
    a = panels["clearance over time"]
    curves = [ln for ln in a.lines if ln.get_label().startswith("obstacle")]
    assert len(curves) == len(obstacles)
    # the drawn clearance is the reported one (cm): its minimum per obstacle
    for ln, reported in zip(curves, out["min_clearance_true"]):
        assert float(np.min(ln.get_ydata())) == pytest.approx(100 * reported, rel=1e-12)
    labels = {ln.get_label() for ln in panels["Fig. 2.12: obstacle avoidance"].lines}
    assert {"target", "reference", "encoder pose"} <= labels
    assert any(lab.startswith("limit cycles") for lab in labels)
