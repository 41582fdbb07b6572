"""The README's "Results at a glance" figures against a fresh run's ``--json``, so that they cannot go stale.

Each row is found by its first cell; the numbers in its second cell are compared with the JSON of the
command that produces them, within one unit of the last printed digit.
"""
from __future__ import annotations

import json
import re

import pytest

from nhgen import project
from nhgen.cli import main

# full scenario runs behind the README's figures
pytestmark = pytest.mark.slow

README = project.current().root / "README.md"
_NUM = r"([0-9]+(?:\.[0-9]+)?(?:e-?[0-9]+)?)"


def _rows() -> dict[str, str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Results at a glance", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2:
            rows[cells[0]] = cells[1]
    return rows


def _tolerance(text: str) -> float:
    """One unit of the last printed digit of ``text`` (``2.44`` -> 0.01, ``1.2e-6`` -> 1e-7)."""
    mant, _, exp = text.partition("e")
    decimals = len(mant.split(".")[1]) if "." in mant else 0
    return 10.0 ** (-decimals + (int(exp) if exp else 0))


_runs: dict[tuple, dict] = {}


def _json(tmp_path_factory, *argv) -> dict:
    if argv not in _runs:
        out = tmp_path_factory.mktemp("readme") / "r.json"
        code = main(["simulate", *argv, "--quiet", "--json", str(out)])
        assert code == 0, f"{' '.join(argv)} did not converge (exit {code})"
        _runs[argv] = json.loads(out.read_text())
    return _runs[argv]


#: row -> (pattern of its figures, [(command, JSON key path, scale to the printed unit), ...])
ROWS = {
    "USV setpoint case 1, reach times": (
        rf"tau1 {_NUM} s \(analytic {_NUM} s\), tau2 {_NUM} s, final error {_NUM} m",
        [(("usv-setpoint", "--case", "1"), k, 1.0) for k in ("tau1", "tau1_analytic", "tau2",
                                                             "final_position_error")]),
    "USV setpoint case 2, reach times": (
        rf"tau1 {_NUM} s, tau2 {_NUM} s, final error {_NUM} m",
        [(("usv-setpoint", "--case", "2"), k, 1.0) for k in ("tau1", "tau2", "final_position_error")]),
    "USV tracking on line and circle, power-law plant": (
        rf"RMS error {_NUM} / {_NUM} mm after convergence",
        [(("usv-track", "--target", t), "rms_position_error", 1000.0) for t in ("line", "circle")]),
    "USV predictive sliding-mode cascade (Chapter 5), line / circle, propeller limits": (
        rf"ITSE {_NUM} / {_NUM} of the fixed-gain SMC, reach time {_NUM} / {_NUM} s \(fixed-gain {_NUM} / {_NUM} s\)",
        [(("usv-cascade", "--target", t), "cost_ratio.itse", 1.0) for t in ("line", "circle")]
        + [(("usv-cascade", "--target", t), "cascade.reach_time_s", 1.0) for t in ("line", "circle")]
        + [(("usv-cascade", "--target", t), "fixed_gain_smc.reach_time_s", 1.0) for t in ("line", "circle")]),
    "robot tracking on the generated EKF (encoders + camera)": (
        rf"true pose {_NUM} cm max \(the EKF believes {_NUM} cm, the encoders {_NUM} cm\)",
        [(("robot-ekf",), "true.max_error", 100.0), (("robot-ekf",), "belief.ekf.max_error", 100.0),
         (("robot-ekf",), "belief.encoder.max_error", 100.0)]),
    "coordination on the EKF": (
        rf"true deviation {_NUM} cm after convergence \(the encoders believe {_NUM} cm\)",
        [(("robot-ekf", "--task", "coordinate"), "true.max_deviation_after_convergence", 100.0),
         (("robot-ekf", "--task", "coordinate"), "belief.encoder.max_deviation_after_convergence", 100.0)]),
    "USV tracking from camera pose only (EKF velocities)": (
        rf"RMS error {_NUM} cm after convergence on the line",
        [(("usv-ekf", "--task", "track"), "rms_position_error", 100.0)]),
    "obstacle avoidance": (
        rf"clearance {_NUM} / {_NUM} cm, target reached at {_NUM} s",
        [(("robot-avoid",), "min_clearance_true.0", 100.0), (("robot-avoid",), "min_clearance_true.1", 100.0),
         (("robot-avoid",), "time_to_target", 1.0)]),
}
SLOW_ROWS = {
    "USV setpoint with the experiment's force limits (`--saturate`)": (
        rf"both cases converge \({_NUM} m, {_NUM} m\)",
        [(("usv-setpoint", "--case", c, "--saturate"), "final_position_error", 1.0) for c in ("1", "2")]),
    "robot tracking, open loop / closed loop max error": (
        rf"true pose {_NUM} / {_NUM} cm \(ratio {_NUM}x\); the encoders believe {_NUM} / {_NUM} cm",
        [(("robot-track",), "open_loop.max_error_true", 100.0), (("robot-track",), "closed_loop.max_error_true", 100.0),
         (("robot-track",), "error_ratio_true", 1.0), (("robot-track",), "open_loop.max_error_encoder", 100.0),
         (("robot-track",), "closed_loop.max_error_encoder", 100.0)]),
    "coordination of three robots": (
        rf"true deviation {_NUM} cm \(the encoders believe {_NUM} cm\); min distance {_NUM} m",
        [(("robot-coordinate",), "max_deviation_true", 100.0),
         (("robot-coordinate",), "max_deviation_measured_encoder", 100.0),
         (("robot-coordinate",), "min_inter_robot_distance", 1.0)]),
}


def _get(d, path):
    for part in path.split("."):
        d = d[int(part)] if isinstance(d, list) else d[part]
    return d


def _check(tmp_path_factory, row, pattern, figures):
    rows = _rows()
    assert row in rows, f"README results table has no row {row!r}"
    m = re.search(pattern, rows[row])
    fresh = [_get(_json(tmp_path_factory, *cmd), key) * scale for cmd, key, scale in figures]
    want = " ".join(f"{v:.3g}" for v in fresh)
    assert m, f"README row {row!r} does not read {pattern!r}; a fresh run gives {want}"
    for text, v, (cmd, key, _) in zip(m.groups(), fresh, figures):
        assert abs(float(text) - v) <= _tolerance(text) * (1 + 1e-9), \
            f"README {row!r}: {text} for {key} of `nhgen simulate {' '.join(cmd)}`, a fresh run gives {v:.4g}"


@pytest.mark.parametrize("row", list(ROWS))
def test_readme_results_match_a_fresh_run(tmp_path_factory, row):
    _check(tmp_path_factory, row, *ROWS[row])


@pytest.mark.slow
@pytest.mark.parametrize("row", list(SLOW_ROWS))
def test_readme_results_match_a_fresh_run_slow(tmp_path_factory, row):
    _check(tmp_path_factory, row, *SLOW_ROWS[row])
