"""The host build of an NXT app, driven in lock step by the host.

:class:`HostSim` renders an app, builds its control and protocol logic for the host with the
stub ECRobot layer (``templates/nxt/host/ecrobot_sim.c``, the same sources the NXT runs) and
starts it on one end of an ``os.openpty()`` pair, in the sim's ``lockstep`` mode: the sim's
millisecond clock advances only when the host says so, after every byte the host has written
has arrived.  So a host loop sees exactly the control steps it asked for, whatever the load of
the machine, and a closed loop over the link is reproducible.  :class:`RealTimeClock` is the
same interface for a brick (or a real-time sim): one control period of wall-clock time.
"""
from __future__ import annotations

import os
import select
import subprocess
import time
import tty
from pathlib import Path

from .link import LinkError


class CountingPort:
    """A pyserial port that counts the bytes written to and read from it."""

    def __init__(self, port):
        self.port = port
        self.tx_bytes = 0
        self.rx_bytes = 0

    def write(self, data: bytes):
        n = self.port.write(data)
        self.tx_bytes += len(data)
        return n

    @property
    def in_waiting(self):
        return self.port.in_waiting

    def read(self, n):
        data = self.port.read(n)
        self.rx_bytes += len(data or b"")
        return data

    def close(self):
        self.port.close()


def spawn_host_build(app, work: Path, duration_ms: int, generated: Path | None = None, extra=(),
                     stdout=None):
    """Render ``app`` into ``work/app``, build its host sim (``work/sim``) and start it on the master
    end of a new pty, with the log ``work/sim.log`` and the sim's further arguments ``extra``.
    Returns ``(dir, proc, slave, url, log)``: the pty's slave end stays open for the host."""
    from .app import render_app
    from .build import build_host

    work = Path(work)
    app_dir = work / "app"
    app_dir.mkdir(parents=True, exist_ok=True)
    for name, text in render_app(app, generated).items():
        (app_dir / name).write_text(text)
    exe = build_host(app_dir, "sim", work / "sim")
    master, slave = os.openpty()
    tty.setraw(slave)
    log = work / "sim.log"
    proc = subprocess.Popen([str(exe), str(master), str(int(duration_ms)), str(log), *map(str, extra)],
                            pass_fds=[master], stdin=subprocess.PIPE, stdout=stdout)
    os.close(master)
    return app_dir, proc, slave, os.ttyname(slave), log


class HostSim:
    """An app's host build in lock step on a pty (``url``); :meth:`advance` runs its clock."""

    def __init__(self, app, work: Path, duration_ms: int, generated: Path | None = None):
        self.app = app
        self.dir, self.proc, self.slave, self.url, self.log = spawn_host_build(
            app, work, duration_ms, generated, extra=("0", "lockstep"), stdout=subprocess.PIPE)
        self.port: CountingPort | None = None
        self.now_ms = 0

    def port_factory(self, url: str) -> CountingPort:
        import serial

        self.port = CountingPort(serial.serial_for_url(url, timeout=0))
        return self.port

    def advance(self, until_ms: int, link=None, timeout: float = 20.0) -> list:
        """Run the sim's ticks up to ``until_ms``, once every byte written so far has arrived;
        then read, through ``link``, every frame the sim sent up to then.  Returns the
        telemetry frames received."""
        sent = self.port.tx_bytes if self.port is not None else 0
        self.proc.stdin.write(f"G {int(until_ms)} {sent}\n".encode())
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline().decode() if ready else ""
        parts = line.split()
        if len(parts) != 3 or parts[0] != "D":
            raise LinkError(f"host sim: no answer to the clock step to {until_ms} ms ({line.strip()!r})")
        self.now_ms, tx = int(parts[1]), int(parts[2])
        out = []
        if link is not None:
            deadline = time.monotonic() + timeout
            while self.port is not None and self.port.rx_bytes < tx:
                out += link.poll()
                if time.monotonic() > deadline:
                    raise LinkError(f"host sim: {tx - self.port.rx_bytes} bytes of telemetry never arrived")
                if self.port.rx_bytes < tx:
                    time.sleep(0.0002)
        return out

    def finish(self, timeout: float = 20.0) -> Path:
        """End the run (stdin closed); returns the sim's log."""
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            try:
                os.close(self.slave)
            except OSError:
                pass
        return self.log


class LockStepClock:
    """The clock interface of the host loops over a :class:`HostSim`."""

    lockstep = True

    def __init__(self, sim: HostSim):
        self.sim = sim

    def start(self, link) -> int:
        # the first background step (10 ms) brings ECRobot's Bluetooth to BT_STREAM; before it the
        # sim drops every byte, as the radio would
        self.sim.advance(20, link)
        return self.sim.now_ms

    def run_to(self, until_ms: int, link) -> list:
        return self.sim.advance(until_ms, link)


class RealTimeClock:
    """Wall-clock time for a brick: the board's time is its own; ``run_to`` waits until the
    host's estimate of the board's time reaches ``until_ms`` and polls the link meanwhile."""

    lockstep = False

    def __init__(self):
        self.t0 = None
        self.board0 = 0

    def start(self, link) -> int:
        self.t0 = time.monotonic()
        self.board0 = link.telemetry[-1].time_ms if link.telemetry else 0
        return self.board0

    def run_to(self, until_ms: int, link) -> list:
        out = []
        target = self.t0 + (until_ms - self.board0) / 1000.0
        while True:
            out += link.poll()
            if time.monotonic() >= target:
                return out
            time.sleep(0.001)
