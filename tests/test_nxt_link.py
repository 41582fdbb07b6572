"""The app's control and protocol logic, built for the host with a stub ECRobot
layer, against the Python host over an os.openpty() pair with a simulated plant
and fault injection; then the same logic cross-compiled, replayed under
qemu-arm -cpu ti925t on the recorded inputs, bit for bit.  The robot app
(Chapter 2); the USV app is in tests/test_nxt_usv_link.py, the shared
machinery in tests/nxt_harness.py."""
from __future__ import annotations

import time
import pytest

from nhgen import project

GENERATED_DIR = project.current().generated
from nhgen.nxt.app import load_app
from nhgen.nxt.link import ParamRefused
from nxt_harness import (TX_DROP_EVERY, SimRun, applied_seqs, check_arm_replay_matches_host,
                         check_bluetooth_reconnect, check_first_step_no_encoder_jump,
                         check_fault_outcomes, check_link_loss_stop_and_resume, check_no_command_applied_twice,
                         check_stop_after_bad_frames, check_telemetry_reasons_and_gaps)

# the robot app's host build over a pty, fault injection, replays
pytestmark = pytest.mark.slow

FAULTS = {6: "drop", 10: "corrupt", 14: "dup", 18: "swap", 22: "delay:0.3"}


def _robot_app():
    """The real app with the generated laws; missing laws fail the test (no fixture fallback)."""
    a = load_app("robot")
    missing = [f"{m}/c/{b}.c" for m, b in a.bundles if not (GENERATED_DIR / m / "c" / f"{b}.c").is_file()]
    assert not missing, f"generated laws missing: {missing}: run `nhgen derive`"
    return a, None


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One 3.4 s run of the robot app with every fault, shared by the assertions below."""
    app, gen = _robot_app()
    run = SimRun(app, gen, tmp_path_factory.mktemp("nxtlink"), 3400, TX_DROP_EVERY)
    link1 = run.link(FAULTS)
    link1.open()
    t0 = time.monotonic()
    marks = {}

    def drive(link, until):
        last = 0.0
        while time.monotonic() - t0 < until:
            if time.monotonic() - last >= 0.04:
                link.command("onboard", [0.4, 0.2])
                last = time.monotonic()
            link.poll()
            time.sleep(0.003)

    drive(link1, 1.8)
    link1.poll()
    link1.close()
    marks["disconnect"] = time.monotonic() - t0
    run.disconnect()          # the radio link goes: ECRobot's status stays BT_STREAM
    time.sleep(0.7)           # longer than the app's reconnect_ms: it closes and re-inits the slave
    run.connect()
    link2 = run.link()   # a fresh host: learns the last accepted seq from HELLO
    link2.open()
    marks["reconnect"] = time.monotonic() - t0
    drive(link2, 3.0)
    link2.close()
    ev = run.finish()
    return {"run": run, "ev": ev, "links": (link1, link2), "marks": marks}


def test_no_command_applied_twice_and_host_never_resends(session):
    check_no_command_applied_twice(session["ev"], *session["links"])


def test_each_fault_has_its_outcome(session):
    check_fault_outcomes(session["ev"], session["run"].ports[0], FAULTS)


def test_motors_stop_within_200ms_of_a_bad_frame(session):
    check_stop_after_bad_frames(session["ev"], 4)


def test_motors_stop_within_200ms_of_link_loss_and_resume(session):
    check_link_loss_stop_and_resume(session["ev"])
    assert session["marks"]["disconnect"] > 1.0


def test_bluetooth_loss_closes_and_reinits_the_slave(session):
    check_bluetooth_reconnect(session["ev"], session["run"].app)


def test_first_control_step_sees_no_encoder_jump(session):
    check_first_step_no_encoder_jump(session["ev"], session["run"].app)
    first = session["ev"]["O"][0][5:8]               # x, y, theta: the odometry did not move
    assert first == ["00000000"] * 3, first


def test_telemetry_reports_stop_reasons_and_gaps(session):
    check_telemetry_reasons_and_gaps(session["ev"], *session["links"])


def test_robot_tracks_towards_the_target(session):
    x = session["ev"]["X"][0]
    px, py = float(x[1]), float(x[2])
    # the reference starts at the robot and converges on (0.4, 0.2) with k = 0.5 1/s (2.12)
    assert 0.15 < px < 0.45 and 0.07 < py < 0.25, (px, py)


def test_parameter_update_confirmed(tmp_path):
    app, gen = _robot_app()
    run = SimRun(app, gen, tmp_path, 800)
    link = run.link()
    link.open()
    seq = link.set_params({"kx": 5.0, "speed_kp": 3.0})
    assert seq >= 1
    assert link.telemetry[-1].param_seq == seq
    # refused on board (speed_alpha is in (0, 1]): reported, named, nothing applied
    with pytest.raises(ParamRefused, match="speed_alpha: value out of bounds") as exc:
        link.set_params({"kx": 6.0, "speed_alpha": 1.5}, check=False)
    assert exc.value.reason == 4 and exc.value.name == "speed_alpha"
    assert link.telemetry[-1].param_seq == seq
    link.close()
    ev = run.finish(timeout=10)
    in_use = [int(m[1]) for m in ev["M"]]          # the control step that took each set into use
    assert in_use == [seq]
    assert [int(f[1]) for f in ev["F"]] == [exc.value.seq]


@pytest.mark.arm
def test_emulated_armv4t_replay_matches_host_bit_for_bit(session):
    # every control step: PWM, stop reason and the bits of every app variable
    check_arm_replay_matches_host(session["run"], session["ev"], 200)
