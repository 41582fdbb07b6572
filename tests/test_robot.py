"""Robot laws (2.4)-(2.7), the simulated robot, and the Chapter 2 scenarios' outcomes."""
import json
import math

import numpy as np
import pytest

from nhgen.cli import main
from nhgen.errors import ArgumentError, ModelError
from nhgen.sim import robot as R
from nhgen.sim.avoidance import AvoidanceSupervisor, Obstacle, assign_slots, segment_entry
from nhgen.sim.robot_scenarios import run_avoid, run_coordinate, run_track
from nhgen.model.settings import load_kanayama, load_trajectory

r, l = 0.028, 0.12


def test_odometry_2_4_midpoint_and_arc():
    odo = R.law("diffdrive", "odometry", "odometry_update")
    pose, st = odo({"x": 0.1, "y": -0.2, "theta": 0.3, "dphiR": 0.2, "dphiL": 0.1, "r": r, "l": l})
    Tv, Tw = r * 0.3 / 2, r * 0.1 / l
    assert st == 0
    assert np.allclose(pose, [0.1 + Tv * math.cos(0.3 + Tw / 2), -0.2 + Tv * math.sin(0.3 + Tw / 2), 0.3 + Tw])
    # constant wheel increments: the midpoint rule stays on the true arc to 2nd order in T omega
    p = np.zeros(3)
    for _ in range(100):
        p = np.array(odo({"x": p[0], "y": p[1], "theta": p[2], "dphiR": 0.05, "dphiL": 0.03, "r": r, "l": l})[0])
    v, w = r * 0.08 / 2, r * 0.02 / l        # per sample
    rad = v / w
    assert math.hypot(p[0], p[1] - rad) == pytest.approx(rad, rel=1e-5)


def test_kanayama_zero_error_and_inversion():
    g = load_kanayama()
    kan = R.law("diffdrive", "kanayama", "kanayama_law")
    wheels = R.law("diffdrive", "kanayama", "kanayama_wheels")
    vals = {"x": 0.3, "y": 0.4, "theta": 1.0, "x_r": 0.3, "y_r": 0.4, "theta_r": 1.0, "v_r": 0.12,
            "omega_r": 0.7, "kx": g.kx, "ky": g.ky, "ktheta": g.ktheta, "r": r, "l": l}
    (v, w), st = kan(vals)
    assert (v, w) == pytest.approx((0.12, 0.7))
    (wR, wL), st = wheels(vals)
    assert r * (wR + wL) / 2 == pytest.approx(0.12) and r * (wR - wL) / l == pytest.approx(0.7)   # (2.3)
    # the error is wrapped: theta_r - theta = 2 pi + 0.1 acts like 0.1
    e, _ = R.law("diffdrive", "kanayama", "tracking_error")({**vals, "theta_r": 1.0 + 2 * math.pi + 0.1})
    assert e[2] == pytest.approx(0.1)
    (v2, w2), _ = kan({**vals, "theta_r": 1.0 + 2 * math.pi + 0.1})
    (v3, w3), _ = kan({**vals, "theta_r": 1.1})
    assert (v2, w2) == pytest.approx((v3, w3))


def test_kanayama_gain_file_errors(tmp_path):
    src = load_kanayama().path.read_text()
    for bad in ("kx     = { value = 0.0", "ky     = { value = -64.0"):
        p = tmp_path / "k.toml"
        p.write_text(src.replace(bad.split("=")[0] + "= { value = " + ("10.0" if "kx" in bad else "64.0"), bad))
        with pytest.raises(ModelError, match="must be positive"):
            load_kanayama(p)
    p.write_text(src.replace("period = { value = 0.01", "period = { value = 0"))
    with pytest.raises(ModelError, match="sampling.period"):
        load_kanayama(p)


def test_sensor_rates_and_quantisation():
    cyc = R.Cycle(a=0.4, b=0.4, centre=(0.8, 0.0), Omega=0.4)
    ref = R.ReferenceGenerator((0.0, 0.0), cyc, R.Ramp(3.0))
    run = R.simulate_robot(ref, 3.0, R.RobotConfig(), progress=False)
    # camera: a new frame every 5 samples (20 Hz) -> 60 distinct frames in 3 s (+ the first)
    changes = np.count_nonzero(np.any(np.diff(run.camera, axis=0) != 0, axis=1))
    assert changes == 60
    assert np.all(np.diff(run.t) == pytest.approx(0.01))           # 100 Hz encoders and control
    noise = run.camera[:, :2] - run.true[:, :2]
    assert 0.001 < np.std(noise) < 0.01                              # camera noise present, small


def test_slip_separates_encoder_from_truth():
    cyc = R.Cycle(a=0.3, b=0.3, centre=(0.6, 0.0), Omega=0.5)
    gaps = []
    for cfg in (R.RobotConfig(slip0=0.0, slip_turn=0.0, slip_noise=0.0), R.RobotConfig.high_slip()):
        ref = R.ReferenceGenerator((0.0, 0.0), cyc, R.Ramp(3.0))
        run = R.simulate_robot(ref, 12.0, cfg, progress=False)
        gaps.append(np.max(np.hypot(*(run.encoder[:, :2] - run.true[:, :2]).T)))
    assert gaps[0] < 0.005          # no slip: odometry follows the truth (quantisation only)
    assert gaps[1] > 5 * gaps[0] and gaps[1] > 0.03


@pytest.fixture(scope="module")
def gains():
    return load_kanayama()


@pytest.mark.slow
def test_robot_track_closed_loop_cuts_error(gains):
    out, runs, obstacles = run_track(load_trajectory("tracking_demo"), gains, progress=False)
    assert out["closed_loop"]["max_error_encoder"] < 0.02
    assert out["error_ratio_encoder"] >= 5
    assert out["error_ratio_true"] >= 2
    assert min(out["closed_loop"]["min_clearance"]) > 0
    assert out["high_slip"]["max_error_camera"] > 3 * out["closed_loop"]["max_error_camera"]
    assert out["max_reference_speed"] < out["robot_speed_limit"]


@pytest.mark.slow
def test_robot_coordinate_phase_spacing_holds(gains):
    out, runs, cyc, phases, slots = run_coordinate(load_trajectory("coordination"), gains, progress=False)
    # convergence: every reference within 1 cm of the ellipse from then on (independent of the phases)
    assert out["converged"] and out["convergence_time"] < 30
    assert out["convergence_criterion"]["reference_distance_to_ellipse_m"] == 0.01
    assert out["max_deviation_measured_encoder"] < 0.02          # the thesis' "within 2 cm" (encoders)
    assert out["max_deviation_true"] is not None and out["max_deviation_measured_camera"] is not None
    for rb in out["robots"]:
        assert rb["max_deviation_true_after_convergence"] >= 0
    # the phase spacing then settles as e' = -kappa Omega sin e predicts (Section 2.3, slot clock) ...
    ph = out["phase_spacing"]
    assert ph["settle_time"] is not None
    assert abs(ph["settle_time"] - ph["predicted_settle_time"]) < 1.0
    # ... and is held: well inside 0.02 rad over the last 10 s
    assert ph["max_error_last_10s"] < 0.005
    # slots evenly spaced, 120 deg apart
    assert np.allclose(sorted(R.wrap_angle(np.array(slots) - slots[0]) % (2 * math.pi)),
                       [0, 2 * math.pi / 3, 4 * math.pi / 3])
    assert out["min_inter_robot_distance"] > 0.2
    assert all(rb["min_level_reference"] > -1e-6 for rb in out["robots"])   # all start outside: no crossing


def test_coordinate_convergence_needs_a_hold(gains):
    """Inside the band at the end of a run but only for less than the hold time: not converged."""
    out, *_ = run_coordinate(load_trajectory("coordination"), gains, duration=6.0, progress=False)
    assert not out["converged"] and out["convergence_time"] is None
    assert out["max_deviation_measured_encoder"] is None


def test_assign_slots_keeps_cyclic_order():
    cyc = R.Cycle(a=0.5, b=0.3, phi=0.5)
    starts = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    slots = assign_slots(starts, cyc)
    diffs = sorted(R.wrap_angle(np.array(slots) - slots[0]) % (2 * math.pi))
    assert np.allclose(diffs, [0, math.pi / 2, math.pi, 3 * math.pi / 2])


def test_robot_avoid_positive_clearance_and_reaches_target(gains):
    out, run, obstacles, target, sup = run_avoid(load_trajectory("avoidance"), gains, progress=False)
    # the initial mode is the first entry; with obstacle 2 at y = +0.1 the path leaving cycle 1 clears it
    assert out["switches"][0] == {"t": 0.0, "from": None, "to": "obstacle 1"}
    assert [s["to"] for s in out["switches"]] == ["obstacle 1", "target"]
    assert min(out["min_clearance_true"]) > 0.02
    assert min(out["min_clearance_reference"]) >= sup.margin - 1e-6      # the reference stays outside the cycles
    assert out["time_to_target"] is not None and out["time_to_target"] < 60
    assert out["final_distance_true"] < 0.05


def test_avoid_moving_obstacle(gains, tmp_path):
    src = (load_trajectory("avoidance").path).read_text()
    src = src.replace("velocities = [[0.0, 0.0], [0.0, 0.0]]", "velocities = [[0.0, 0.005], [0.0, -0.005]]")
    p = tmp_path / "moving.toml"
    p.write_text(src)
    out, run, obstacles, target, sup = run_avoid(load_trajectory(p), gains, progress=False)
    assert min(out["min_clearance_true"]) > 0.02
    assert min(out["min_clearance_reference"]) > 0.02
    assert out["time_to_target"] is not None


def test_segment_entry():
    assert segment_entry((0, 0), (2, 0), (1, 0), 0.5) == pytest.approx(0.5)
    assert segment_entry((0, 0), (2, 0), (1, 1), 0.5) is None
    assert segment_entry((0, 0), (2, 0), (1, 0.5), 0.5) is None       # tangent: clear


@pytest.mark.parametrize("change,msg", [
    (("position = [1.5, 0.0]", "position = [0.52, 0.0]"), "target"),
    (("[[0.5, 0.0], [1.0, 0.1]]", "[[0.5, 0.0], [0.8, 0.1]]"), "overlap"),
    (("start = [0.0, 0.0]", "start = [0.45, 0.05]"), "start"),
    (("radii = [0.15, 0.15]", "radii = [0.15, 0.0]"), "must be positive"),
])
def test_avoid_bad_input_one_line(tmp_path, capsys, change, msg):
    src = load_trajectory("avoidance").path.read_text().replace(*change)
    p = tmp_path / "bad.toml"
    p.write_text(src)
    assert main(["simulate", "robot-avoid", "--trajectory", str(p), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and msg in err


def test_coordinate_robot_at_centre_is_an_error(tmp_path, capsys):
    src = load_trajectory("coordination").path.read_text().replace("[-1.0, 0.0], [0.5, 0.5]", "[0.0, 0.0], [0.5, 0.5]")
    p = tmp_path / "c.toml"
    p.write_text(src)
    assert main(["simulate", "robot-coordinate", "--trajectory", str(p), "--quiet"]) == 2
    assert "centre" in capsys.readouterr().err


def test_cycle_rejects_nonpositive_axes():
    with pytest.raises(ArgumentError):
        R.Cycle(a=0.0, b=0.3)
    with pytest.raises(ArgumentError):
        R.Cycle(a=0.5, b=0.3, Omega=-1)


def test_cli_avoid_json_and_plot(tmp_path):
    j, pl = tmp_path / "a.json", tmp_path / "a.png"
    assert main(["simulate", "robot-avoid", "--json", str(j), "--plot", str(pl), "--quiet"]) == 0
    out = json.loads(j.read_text())
    assert {"min_clearance_true", "time_to_target", "switches", "thesis"} <= set(out)
    assert out["law_source"]["diffdrive/kanayama"] == "generated"
    assert pl.stat().st_size > 10000


@pytest.mark.parametrize("speed", [0.01, 0.02])
def test_avoid_obstacle_moving_across_path_reaches_target(gains, tmp_path, speed):
    """Fig. 2.12 with obstacle 2 moving across the path (Section 2.4, "obstacles may move").

    Before the way-is-clear test used the predicted motion, at 1 cm/s the reference
    left cycle 2, was caught by the obstacle while its ramp restarted, and then stayed on
    the cycle's inside for the whole run.
    """
    src = load_trajectory("avoidance").path.read_text()
    src = src.replace("velocities = [[0.0, 0.0], [0.0, 0.0]]", f"velocities = [[0.0, 0.0], [0.0, {-speed}]]")
    p = tmp_path / "moving.toml"
    p.write_text(src)
    out, run, obstacles, target, sup = run_avoid(load_trajectory(p), gains, duration=40.0, progress=False)
    assert min(out["min_clearance_true"]) > 0.02
    assert min(out["min_clearance_reference"]) >= sup.margin - 1e-3    # the reference stays outside the cycles
    assert out["time_to_target"] is not None and out["time_to_target"] < 40
    assert out["final_distance_true"] < 0.05
    assert [s["to"] for s in out["switches"]] == ["obstacle 1", "obstacle 2", "target"]


def test_predicted_path_and_direction_account_for_obstacle_motion():
    """The way-is-clear test and the orbit side use the obstacle's predicted position (Section 2.4)."""
    tgt = R.Target((2.0, 0.0), (0.0, 0.0), 0.3, 0.3)
    ramp = R.Ramp(period=4.0, floor=0.01)

    def sup(c, v=(0.0, 0.0)):
        return AvoidanceSupervisor(tgt, [Obstacle(c, 0.15, v)])

    assert sup((1.0, 0.5)).choose((0.0, 0.0), 0.0, ramp) is None               # off the path
    assert sup((1.0, 0.5), (0.0, -0.1)).choose((0.0, 0.0), 0.0, ramp) == 0     # drives into it
    assert sup((1.0, 0.0)).choose((0.0, 0.0), 0.0, ramp) == 0                  # on the path
    assert sup((1.0, 0.0), (0.0, 0.2)).choose((0.0, 0.0), 0.0, ramp) is None   # gone before we pass
    # centre left of the path: pass on the right (d = +1) ...
    assert sup((1.0, 0.05)).cycle(0, (0.0, 0.0), 0.0, ramp).direction == 1.0
    # ... unless it moves across to the right before we pass: then pass behind it, on the left
    assert sup((1.0, 0.05), (0.0, -0.05)).cycle(0, (0.0, 0.0), 0.0, ramp).direction == -1.0


def test_gain_integral_matches_ramp():
    from nhgen.sim.avoidance import gain_integral
    ramp = R.Ramp(period=4.0, floor=0.01, t0=2.0)
    # symmetric ramp (2.14) from floor * k to k over the period, then k
    assert gain_integral(ramp, 0.3, 2.0, np.array([4.0, 6.0])) == pytest.approx([0.606, 1.206], rel=1e-4)


@pytest.mark.parametrize("arg,msg", [("2:0,x", "expected N:VX,VY"), ("3:0,0", "does not exist")])
def test_cli_avoid_bad_obstacle_velocity_one_line(capsys, arg, msg):
    assert main(["simulate", "robot-avoid", "--obstacle-velocity", arg, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and msg in err


def test_avoid_obstacle_2_south_follows_cycle_2(gains):
    """Fig. 2.12 with the other sign of obstacle 2's y (``--obstacle 2:1,-0.1``): cycles 1, 2, then the target."""
    out, run, obstacles, target, sup = run_avoid(load_trajectory("avoidance"), gains, duration=30.0, progress=False,
                                                 obstacles_override={1: (1.0, -0.1, None)})
    assert out["obstacles"][1] == {"centre": [1.0, -0.1], "radius": 0.15}
    assert [s["to"] for s in out["switches"]] == ["obstacle 1", "obstacle 2", "target"]
    assert min(out["min_clearance_true"]) > 0.02
    assert out["time_to_target"] is not None


@pytest.mark.parametrize("cmd", ["robot-track", "robot-coordinate", "robot-avoid"])
@pytest.mark.parametrize("args,arg", [
    (["--seed", "-1"], "--seed"), (["--seed", "x"], "--seed"), (["--seed", "1.5"], "--seed"),
    (["--duration", "0.001"], "--duration"), (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"), (["--duration", "-3"], "--duration"), (["--duration", "inf"], "--duration"),
    (["--rate", "0"], "--rate"), (["--rate", "nan"], "--rate"), (["--rate", "-100"], "--rate"),
    (["--rate", "30"], "--rate"),
    (["--gain", "kx=0"], "--gain"), (["--gain", "ky=-1"], "--gain"), (["--gain", "ktheta=nan"], "--gain"),
    (["--gain", "kx"], "--gain"), (["--gain", "bogus=1"], "--gain"), (["--gain", "kx=abc"], "--gain"),
])
def test_cli_bad_numeric_options_one_line_nothing_written(tmp_path, capsys, cmd, args, arg):
    j, pl = tmp_path / "o.json", tmp_path / "o.png"
    assert main(["simulate", cmd, *args, "--json", str(j), "--plot", str(pl), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("nhgen: error: ") and arg in err
    assert "Traceback" not in err
    assert not j.exists() and not pl.exists()


@pytest.mark.parametrize("cmd,args,msg", [
    ("robot-track", ["--gain", "k1=0"], "k1 must be positive"),
    ("robot-track", ["--gain", "k=1"], "unknown gain"),
    ("robot-coordinate", ["--gain", "kappa=1"], "kappa must lie in (0, 1)"),
    ("robot-coordinate", ["--gain", "k2=-0.5"], "k2 must be positive"),
    ("robot-avoid", ["--gain", "k=0"], "k must be positive"),
    ("robot-avoid", ["--obstacle", "2:1,x"], "expected N:X,Y"),
    ("robot-avoid", ["--obstacle", "2:1,nan"], "finite"),
    ("robot-avoid", ["--obstacle", "2:1,0.1,-0.1"], "radius must be positive"),
    ("robot-avoid", ["--obstacle", "3:1,0"], "does not exist"),
    ("robot-avoid", ["--obstacle", "2:0.55,0"], "overlap"),
    ("robot-avoid", ["--obstacle-velocity", "1:nan,0"], "finite"),
])
def test_cli_bad_scenario_options_one_line(tmp_path, capsys, cmd, args, msg):
    j = tmp_path / "o.json"
    assert main(["simulate", cmd, *args, "--json", str(j), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and msg in err
    assert not j.exists()


def test_cli_rate_and_gains_are_applied(tmp_path):
    j = tmp_path / "a.json"
    # 0.5 s is too short to reach the target: the run ends with exit code 1 (ran, not converged)
    assert main(["simulate", "robot-avoid", "--duration", "0.5", "--rate", "200", "--gain", "kx=5",
                 "--gain", "k=0.4", "--noise-seed", "3", "--slip", "none", "--json", str(j), "--quiet"]) == 1
    out = json.loads(j.read_text())
    assert out["rate"] == 200 and out["seed"] == 3 and out["slip"] == "none"
    assert out["gains"] == {"kx": 5.0, "ky": 64.0, "ktheta": 16.0, "k": 0.4}
    ref = R.ReferenceGenerator((0.0, 0.0), R.Cycle(a=0.4, b=0.4, centre=(0.8, 0.0)), R.Ramp(3.0))
    run = R.simulate_robot(ref, 0.2, R.RobotConfig(dt=0.005), progress=False)
    assert np.all(np.diff(run.t) == pytest.approx(0.005))


def test_nonfinite_law_status_stops_the_run():
    """Status 2 (NONFINITE) of a generated law is a SimulationError naming the time, the state and the law."""
    from dataclasses import replace
    from nhgen.errors import SimulationError
    odo = R.law("diffdrive", "odometry", "odometry_update")
    vals = {"x": 0.0, "y": 0.0, "theta": 0.0, "dphiR": float("nan"), "dphiL": 0.0, "r": r, "l": l}
    assert odo(vals)[-1] == 2                               # the generated code flags it ...
    with pytest.raises(SimulationError, match=r"t = 1\.500 s: generated law odometry_update returned status 2"):
        odo.checked(vals, 1.5, (0.0, 0.0, 0.0))             # ... and the simulation refuses it
    ref = R.ReferenceGenerator((0.0, 0.0), R.Cycle(a=0.4, b=0.4, centre=(0.8, 0.0)), R.Ramp(3.0))
    bad = replace(load_kanayama(), kx=float("nan"))
    with pytest.raises(SimulationError, match=r"t = 0\.000 s: generated law kanayama_wheels .*state \["):
        R.simulate_robot(ref, 0.1, R.RobotConfig(), gains=bad, progress=False)
