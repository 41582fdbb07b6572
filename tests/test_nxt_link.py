"""The app's control and protocol logic, built for the host with a stub ECRobot
layer, against the Python host over an os.openpty() pair with a simulated plant
and fault injection; then the same logic cross-compiled, replayed under
qemu-arm -cpu ti925t on the recorded inputs, bit for bit."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest

from conftest import require_tool
from nhgen import GENERATED_DIR
from nhgen.nxt.app import load_app, render_app
from nhgen.nxt.build import build_host, build_replay_arm, run_qemu
from nhgen.nxt.link import Link

FIX = Path(__file__).parent / "fixtures"
TX_DROP_EVERY = 7


def _robot_app():
    a = load_app("robot")
    if all((GENERATED_DIR / m / "c" / f"{b}.c").is_file() for m, b in a.bundles):
        return a, None
    return load_app(FIX / "nxt_apps" / "robot.toml"), FIX / "nxt_generated"


class FaultyPort:
    """Wraps a pyserial port; applies a fault to the frame carrying a given sequence number."""

    def __init__(self, port, faults: dict[int, str]):
        self.port, self.faults = port, faults
        self.held: list[tuple[float, bytes]] = []
        self.swap: bytes | None = None
        self.applied: list[tuple[int, str]] = []

    def _release(self):
        now = time.monotonic()
        for item in [h for h in self.held if h[0] <= now]:
            self.held.remove(item)
            self.port.write(item[1])

    def write(self, data: bytes):
        self._release()
        seq = struct.unpack_from("<I", data, 4)[0]
        act = self.faults.get(seq)
        if act:
            self.applied.append((seq, act))
        if act == "drop":
            return len(data)
        if act == "corrupt":
            b = bytearray(data)
            b[9] ^= 0x5A
            data = bytes(b)
        if act == "swap":
            self.swap = data
            return len(data)
        if act and act.startswith("delay"):
            self.held.append((time.monotonic() + float(act.split(":")[1]), data))
            return len(data)
        self.port.write(data)
        if act == "dup":
            self.port.write(data)
        if self.swap is not None and act != "swap":
            self.port.write(self.swap)
            self.swap = None
        return len(data)

    @property
    def in_waiting(self):
        self._release()
        return self.port.in_waiting

    def read(self, n):
        return self.port.read(n)

    def close(self):
        self.port.close()


def _parse_log(path: Path):
    ev = {k: [] for k in "IPCOAJSTX"}
    for line in path.read_text().splitlines():
        parts = line.split()
        ev[parts[0]].append(parts[1:])
    return ev


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One 3.4 s run of the robot app with every fault, shared by the assertions below."""
    import serial

    tmp = tmp_path_factory.mktemp("nxtlink")
    app, gen = _robot_app()
    d = tmp / "app"
    d.mkdir()
    for n, t in render_app(app, gen).items():
        (d / n).write_text(t)
    sim = build_host(d, "sim", tmp / "sim")
    master, slave = os.openpty()
    tty.setraw(slave)
    log = tmp / "sim.log"
    proc = subprocess.Popen([str(sim), str(master), "3400", str(log), str(TX_DROP_EVERY)], pass_fds=[master])
    os.close(master)
    url = os.ttyname(slave)
    faults = {6: "drop", 10: "corrupt", 14: "dup", 18: "swap", 22: "delay:0.3"}
    ports = []

    def factory(u):
        p = FaultyPort(serial.serial_for_url(u, timeout=0), faults if not ports else {})
        ports.append(p)
        return p

    man = app.manifest()
    link1 = Link(url, man, port_factory=factory)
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
    time.sleep(0.5)
    link2 = Link(url, man, port_factory=factory)   # a fresh host: learns the last accepted seq from HELLO
    link2.open()
    marks["reconnect"] = time.monotonic() - t0
    drive(link2, 3.0)
    link2.close()
    proc.wait(timeout=20)
    os.close(slave)
    return {"app": app, "dir": d, "log": log, "ev": _parse_log(log), "links": (link1, link2),
            "ports": ports, "marks": marks, "tmp": tmp}


def _applied(ev):
    return [int(a[1]) for a in ev["A"]]


def _first_stop_after(ev, t):
    for o in ev["O"]:
        if int(o[0]) >= t and int(o[1]) == 0 and int(o[2]) == 0:
            return int(o[0])
    return None


def test_no_command_applied_twice_and_host_never_resends(session):
    l1, l2 = session["links"]
    hello = 0x01
    sent = [r.seq for r in l1.sent + l2.sent if r.mtype != hello]
    assert all(r.seq == 0 for r in l1.sent + l2.sent if r.mtype == hello)
    assert len(sent) == len(set(sent)), "the host reused a sequence number"
    assert min(r.seq for r in l2.sent if r.mtype != hello) > max(r.seq for r in l1.sent)
    applied = _applied(session["ev"])
    assert len(applied) > 40
    assert applied == sorted(set(applied)), "an applied seq repeated or went backwards"
    assert set(applied) <= set(sent)


def test_each_fault_has_its_outcome(session):
    ev = session["ev"]
    applied = set(_applied(ev))
    rejects = {(int(j[1]), int(j[2])) for j in ev["J"]}
    assert 6 not in applied                          # dropped: never arrives
    assert 10 not in applied and (0, 3) in rejects   # corrupted: CRC fails (reason 3)
    assert 14 in applied and (14, 4) in rejects      # duplicated: first copy applied, second rejected
    assert 19 in applied and (18, 4) in rejects and 18 not in applied   # reordered
    assert 22 not in applied and (22, 4) in rejects  # delayed past later frames
    assert [s for s, _ in session["ports"][0].applied] == [6, 10, 14, 18, 22]


def test_motors_stop_within_200ms_of_a_bad_frame(session):
    ev = session["ev"]
    bad = [int(j[0]) for j in ev["J"]]
    assert len(bad) >= 4
    for t in bad:
        stop = _first_stop_after(ev, t)
        assert stop is not None and stop - t <= 200, (t, stop)


def test_motors_stop_within_200ms_of_link_loss_and_resume(session):
    ev = session["ev"]
    t_disc_host = session["marks"]["disconnect"]
    # last packet the NXT received before the gap of >= 400 ms
    ps = [int(p[0]) for p in ev["P"]]
    gaps = [(a, b) for a, b in zip(ps, ps[1:]) if b - a >= 400]
    assert len(gaps) == 1, gaps
    t_last, t_back = gaps[0]
    stops = [(int(s[0]), int(s[1])) for s in ev["S"]]
    timeout_stops = [t for t, r in stops if r == 2 and t_last < t < t_back]
    assert timeout_stops, stops
    assert timeout_stops[0] - t_last <= 200
    stop = _first_stop_after(ev, t_last)
    assert stop is not None and stop - t_last <= 200
    # after the reconnect, commands are applied and the wheels turn again
    assert any(int(a[0]) > t_back for a in ev["A"])
    assert any(int(o[0]) > t_back + 100 and (int(o[1]) != 0 or int(o[2]) != 0) for o in ev["O"])
    assert t_disc_host > 1.0


def test_telemetry_reports_stop_reasons_and_gaps(session):
    ev = session["ev"]
    l1, l2 = session["links"]
    reasons = {t.stop_reason for t in l1.telemetry} | {t.stop_reason for t in l2.telemetry}
    assert {3, 4} <= reasons                     # corrupt and out-of-order were reported
    assert l2.telemetry[0].stop_reason == 2      # the HELLO answer after the outage says: link timeout
    assert l2.telemetry[0].rx_corrupt >= 1 and l2.telemetry[0].rx_seq_err >= 3
    dropped = {int(t[1]) for t in ev["T"] if t[2] == "0"}
    assert dropped
    for link in (l1, l2):
        seqs = [t.seq for t in link.telemetry]
        expect = {s for s in dropped if seqs[0] < s < seqs[-1]}
        missing = set(range(seqs[0], seqs[-1] + 1)) - set(seqs)
        assert link.gaps == len(missing)
        assert expect <= missing                 # every frame the NXT dropped shows up as a gap
    assert l1.telemetry[-1].tx_dropped >= len([s for s in dropped if s <= l1.telemetry[-1].seq]) - 1


def test_robot_tracks_towards_the_target(session):
    x = session["ev"]["X"][0]
    px, py = float(x[1]), float(x[2])
    # the reference starts at the robot and converges on (0.4, 0.2) with k = 0.5 1/s (2.12)
    assert 0.15 < px < 0.45 and 0.07 < py < 0.25, (px, py)


def test_parameter_update_confirmed(tmp_path):
    import serial

    app, gen = _robot_app()
    d = tmp_path / "app"
    d.mkdir()
    for n, t in render_app(app, gen).items():
        (d / n).write_text(t)
    sim = build_host(d, "sim", tmp_path / "sim")
    master, slave = os.openpty()
    tty.setraw(slave)
    log = tmp_path / "sim.log"
    proc = subprocess.Popen([str(sim), str(master), "800", str(log)], pass_fds=[master])
    os.close(master)
    link = Link(os.ttyname(slave), app.manifest(), port_factory=lambda u: serial.serial_for_url(u, timeout=0))
    link.open()
    seq = link.set_params({"kx": 5.0, "speed_kp": 3.0})
    assert seq >= 1
    assert link.telemetry[-1].param_seq == seq
    link.close()
    proc.wait(timeout=10)
    os.close(slave)
    applied = _applied(_parse_log(log))
    assert applied.count(seq) == 1


@pytest.mark.arm
def test_emulated_armv4t_replay_matches_host_bit_for_bit(session):
    require_tool("arm-none-eabi-gcc")
    require_tool("qemu-arm")
    d, tmp = session["dir"], session["tmp"]
    recorded = "".join(line + "\n" for line in session["log"].read_text().splitlines() if line[0] in "IPC")
    host = build_host(d, "replay", tmp / "replay_host")
    arm = build_replay_arm(d, tmp / "replay_arm.elf")
    out_host = subprocess.run([str(host)], input=recorded, capture_output=True, text=True, check=True).stdout
    out_arm = run_qemu(arm, recorded)
    lines_host, lines_arm = out_host.splitlines(), out_arm.splitlines()
    sim_outputs = [" ".join(["O", *o]) for o in session["ev"]["O"]]
    assert len(lines_arm) == len(sim_outputs) > 200
    # every control step: PWM, stop reason and the bits of every app variable
    assert lines_arm == lines_host
    assert lines_host == sim_outputs
