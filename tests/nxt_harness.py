"""Shared machinery of the NXT host link runs (tests/test_nxt_link.py,
tests/test_nxt_usv_link.py): an app's control and protocol logic built for the
host with the stub ECRobot layer (templates/nxt/host/ecrobot_sim.c), driven by
the Python host over an os.openpty() pair, with fault injection on the host's
frames, and the checks that every app's run must pass (docs/nxt.md)."""
from __future__ import annotations

import os
import struct
import subprocess
import time
from pathlib import Path

from conftest import require_tool
from nhgen.nxt.build import build_host, build_replay_arm
from nhgen.nxt.hostsim import spawn_host_build
from nhgen.toolchain import qemu
from nhgen.nxt.link import Link

TX_DROP_EVERY = 7
HELLO = 0x01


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


def parse_log(path: Path):
    ev = {k: [] for k in "IRPCOAJSTKXBZNLFM"}   # F: a refused PARAM_SET, M: parameters in use
    for line in path.read_text().splitlines():
        parts = line.split()
        ev[parts[0]].append(parts[1:])
    return ev


class SimRun:
    """The host build of an app's logic (``sim``) running in real time on one end of a pty."""

    def __init__(self, app, gen, tmp: Path, duration_ms: int, tx_drop_every: int | None = None):
        self.app, self.tmp = app, tmp
        self.dir, self.proc, self.slave, self.url, self.log = spawn_host_build(
            app, tmp, duration_ms, gen, extra=(tx_drop_every,) if tx_drop_every else ())
        self.ports: list[FaultyPort] = []

    def link(self, faults: dict[int, str] | None = None) -> Link:
        """A host on the pty; the first port opened carries ``faults``."""
        import serial

        def factory(u):
            p = FaultyPort(serial.serial_for_url(u, timeout=0), (faults or {}) if not self.ports else {})
            self.ports.append(p)
            return p

        return Link(self.url, self.app.manifest(), port_factory=factory)

    def disconnect(self):
        """The host's radio link goes away (ECRobot's bt_status stays BT_STREAM)."""
        self.proc.stdin.write(b"D")
        self.proc.stdin.flush()

    def connect(self):
        self.proc.stdin.write(b"C")
        self.proc.stdin.flush()

    def finish(self, timeout: float = 20.0):
        self.proc.stdin.close()
        self.proc.wait(timeout=timeout)
        os.close(self.slave)
        return parse_log(self.log)


def applied_seqs(ev):
    return [int(a[1]) for a in ev["A"]]


def first_stop_after(ev, t):
    for o in ev["O"]:
        if int(o[0]) >= t and int(o[1]) == 0 and int(o[2]) == 0:
            return int(o[0])
    return None


# ------------------------------------------------------------------ checks shared by every app's run
def check_no_command_applied_twice(ev, l1, l2):
    sent = [r.seq for r in l1.sent + l2.sent if r.mtype != HELLO]
    assert all(r.seq == 0 for r in l1.sent + l2.sent if r.mtype == HELLO)
    assert len(sent) == len(set(sent)), "the host reused a sequence number"
    assert min(r.seq for r in l2.sent if r.mtype != HELLO) > max(r.seq for r in l1.sent)
    applied = applied_seqs(ev)
    assert len(applied) > 40
    assert applied == sorted(set(applied)), "an applied seq repeated or went backwards"
    assert set(applied) <= set(sent)


def check_fault_outcomes(ev, port, faults: dict[int, str]):
    """Dropped: never arrives; corrupted: CRC fails (reason 3); duplicated: first copy applied,
    second rejected (reason 4); reordered: the later frame applied, the overtaken one rejected;
    delayed past later frames: rejected (reason 4)."""
    applied = set(applied_seqs(ev))
    rejects = {(int(j[1]), int(j[2])) for j in ev["J"]}
    for s, act in faults.items():
        if act == "drop":
            assert s not in applied, (s, act)
        elif act == "corrupt":
            assert s not in applied and (0, 3) in rejects, (s, act)
        elif act == "dup":
            assert s in applied and (s, 4) in rejects, (s, act)
        elif act == "swap":
            assert s + 1 in applied and (s, 4) in rejects and s not in applied, (s, act)
        else:
            assert s not in applied and (s, 4) in rejects, (s, act)
    assert [s for s, _ in port.applied] == sorted(faults)


def check_stop_after_bad_frames(ev, n_bad: int):
    bad = [int(j[0]) for j in ev["J"]]
    assert len(bad) >= n_bad
    for t in bad:
        stop = first_stop_after(ev, t)
        assert stop is not None and stop - t <= 200, (t, stop)


def check_link_loss_stop_and_resume(ev):
    """Returns (last packet before the outage, first packet after it), NXT time in ms."""
    # Times are the sim's own 1 ms ticks, not the host's wall clock, so a loaded machine delays
    # them but does not stretch them.  The outage is the longest silence (the host is away
    # 0.5 s); a starved host may leave shorter ones, and every silence longer than the link
    # timeout must stop the motors within 200 ms as well.
    ps = [int(p[0]) for p in ev["P"]]
    silences = sorted(((b - a, a, b) for a, b in zip(ps, ps[1:])), reverse=True)
    assert silences and silences[0][0] >= 400, silences[:3]
    _, t_last, t_back = silences[0]
    stops = [(int(s[0]), int(s[1])) for s in ev["S"]]
    for _, a, b in silences[1:]:
        if b - a > 200:
            stop = first_stop_after(ev, a)
            assert stop is not None and stop - a <= 200, (a, b, stop)
    timeout_stops = [t for t, r in stops if r == 2 and t_last < t < t_back]
    assert timeout_stops, stops
    assert timeout_stops[0] - t_last <= 200
    stop = first_stop_after(ev, t_last)
    assert stop is not None and stop - t_last <= 200
    # after the reconnect, commands are applied and the motors run again
    assert any(int(a[0]) > t_back for a in ev["A"])
    assert any(int(o[0]) > t_back + 100 and (int(o[1]) != 0 or int(o[2]) != 0) for o in ev["O"])
    return t_last, t_back


def check_telemetry_reasons_and_gaps(ev, l1, l2, n_reordered: int = 3):
    reasons = {t.stop_reason for t in l1.telemetry} | {t.stop_reason for t in l2.telemetry}
    assert {3, 4} <= reasons                     # corrupt and out-of-order were reported
    # every stop on a bad frame reaches the host: the telemetry of that very control step
    reported = {(t.control_ms, t.stop_reason) for t in l1.telemetry + l2.telemetry}
    for t, r in ((int(x[0]), int(x[1])) for x in ev["S"]):
        if r in (3, 4):
            assert (t, r) in reported, (t, r)
    assert l2.telemetry[0].stop_reason == 2      # the HELLO answer after the outage says: link timeout
    assert l2.telemetry[0].rx_corrupt >= 1 and l2.telemetry[0].rx_seq_err >= n_reordered
    dropped = {int(t[1]) for t in ev["T"] if t[2] == "0"}
    assert dropped
    for link in (l1, l2):
        seqs = [t.seq for t in link.telemetry]
        expect = {s for s in dropped if seqs[0] < s < seqs[-1]}
        missing = set(range(seqs[0], seqs[-1] + 1)) - set(seqs)
        assert link.gaps == len(missing)
        assert expect <= missing                 # every frame the NXT dropped shows up as a gap
    assert l1.telemetry[-1].tx_dropped >= len([s for s in dropped if s <= l1.telemetry[-1].seq]) - 1


def check_arm_replay_matches_host(run: SimRun, ev, min_steps: int):
    """The recorded inputs (log lines I, P, T, K, C) replayed by the host build and by the
    cross-compiled build under qemu-arm -cpu ti925t: every control step's PWM, stop
    reason and the bits of every app variable equal, and equal to the live run."""
    require_tool("arm-none-eabi-gcc")
    require_tool("qemu-arm")
    d, tmp = run.dir, run.tmp
    recorded = "".join(line + "\n" for line in run.log.read_text().splitlines() if line[0] in "IRTKCB")
    host = build_host(d, "replay", tmp / "replay_host")
    arm = build_replay_arm(d, tmp / "replay_arm.elf")
    out_host = subprocess.run([str(host)], input=recorded, capture_output=True, text=True, check=True).stdout
    out_arm = qemu.run(arm, recorded, timeout=60)
    lines_host, lines_arm = out_host.splitlines(), out_arm.splitlines()
    sim_outputs = [" ".join(["O", *o]) for o in ev["O"]]
    assert len(lines_arm) == len(sim_outputs) > min_steps
    assert lines_arm == lines_host
    assert lines_host == sim_outputs


# ------------------------------------------------------------------ Bluetooth as ECRobot does it
BT_NO_INIT, BT_INITIALIZED, BT_CONNECTED, BT_STREAM = 4, 5, 6, 7   # ecrobot_interface.h SYSTEM_T


def check_bluetooth_reconnect(ev, app):
    """Through the sim's model of ECRobot's Bluetooth (bt_status stays BT_STREAM after a real
    disconnect): the app's watchdog stops the motors within 200 ms, closes the connection
    (ecrobot_term_bt_connection) after reconnect_ms without a valid frame, re-initialises the
    slave, which reaches BT_STREAM only once the host is back, and commands resume."""
    lost = [int(x[0]) for x in ev["L"] if x[1] == "0"]
    back = [int(x[0]) for x in ev["L"] if x[1] == "1"]
    assert len(lost) == 1 and len(back) == 1 and back[0] > lost[0], ev["L"]
    t_lost, t_back = lost[0], back[0]
    # the status never left BT_STREAM on its own: every background step between the loss and
    # the app's own ecrobot_term_bt_connection saw BT_STREAM
    terms = [int(z[0]) for z in ev["Z"] if t_lost <= int(z[0]) <= t_back]
    assert len(terms) == 1, ev["Z"]
    t_term = terms[0]
    assert all(int(b[1]) == BT_STREAM for b in ev["B"] if t_lost <= int(b[0]) < t_term)
    # the last valid frame lies between the last applied command and the last frame parsed
    # (a starved sim may still parse frames that were buffered before the loss)
    last_p = max(int(p[0]) for p in ev["P"] if int(p[0]) <= t_term)
    last_a = max(int(a[0]) for a in ev["A"] if int(a[0]) <= t_term)
    # (a command is traced when the control step applies it, up to one period after it arrived)
    assert t_term - last_a > app.reconnect_ms - app.period_ms and t_term - last_p <= app.reconnect_ms + 10, \
        (last_a, last_p, t_term)
    stop = first_stop_after(ev, last_p)
    assert stop is not None and stop - last_p <= 200 and stop < t_term
    # re-init: the slave waits (BT_INITIALIZED) while the host is away, BT_STREAM after it is back
    seen = [int(b[1]) for b in ev["B"] if t_term < int(b[0]) < t_back]
    assert seen and set(seen) <= {BT_NO_INIT, BT_INITIALIZED} and BT_INITIALIZED in seen, seen
    streams = [int(n[0]) for n in ev["N"] if int(n[0]) > t_term]
    assert streams and t_back <= streams[0] <= t_back + 30, (t_back, streams)
    # commands resume after the new stream, each applied once
    after = [int(a[1]) for a in ev["A"] if int(a[0]) > streams[0]]
    assert len(after) > 5 and len(after) == len(set(after))
    assert min(after) > max(int(a[1]) for a in ev["A"] if int(a[0]) < t_lost)


def check_first_step_no_encoder_jump(ev, app):
    """ECRobot zeroes the motor counters after ecrobot_device_initialize (the sim's I line shows
    the counts before): the app takes its baseline at the first control step, so that step
    sees no increment."""
    assert any(int(e) != 0 for e in ev["I"][0][1:]), ev["I"][0]
    first = ev["O"][0][5:]
    names = [v["name"] for v in app.vars]
    for m in app.motors:
        inc = m.get("increment")
        if inc:
            assert first[names.index(inc)] == "00000000", (inc, first[names.index(inc)])
