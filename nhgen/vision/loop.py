"""``nhgen run``: the live host loop from camera to boat (Sections 2.1, 3.4).

Per frame: **capture** (a video file, a device or a synthetic camera), **pose**
(LED blobs and the tracker, nhgen.vision.pose), **filter**, **send** (the pose
and the setpoint in the NXT app's ``pose`` mode, over nhgen.nxt.link; the
hybrid setpoint law runs on board, docs/nxt.md).  Each stage is timed.

The filter is declared, not an estimator: the pose is used as measured, and
the body velocities the law needs come from backward differences of
consecutive poses over their time step, rotated into the body frame by the
kinematic relations (3.1)-(3.3), through a first-order low-pass of time
constant ``tau`` (as the thesis did, Section 3.4, and as
``nhgen.sim.common.VelocityEstimator`` models).  A gap longer than the pose
timeout restarts the differences.

When no pose has arrived for ``pose_timeout`` seconds the host sends STOP
(reason 5 on the NXT) and then heartbeats only, so the link stays up and the
motors stay stopped; the next pose resumes the commands.  The NXT's own link
timeout (150 ms) stops the motors if the host itself goes silent.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError
from ..nxt.link import LinkError
from .detect import DetectorSettings, detect_blobs
from .pose import Tracker, wrap

STAGES = ("capture", "pose", "filter", "send")


class PoseFilter:
    """Body velocities (vx, vy, omega) from poses at irregular times: backward differences,
    (3.1)-(3.3) rotated into the body frame, first-order low-pass ``tau``."""

    def __init__(self, tau: float, max_gap: float):
        self.tau, self.max_gap = tau, max_gap
        self.prev = None
        self.v = np.zeros(3)

    def __call__(self, pose, t: float) -> np.ndarray:
        if self.prev is None or not (0 < t - self.prev[1] <= self.max_gap):
            self.prev, self.v = (pose, t), np.zeros(3)
            return self.v.copy()
        (px, py, ppsi), pt = self.prev
        dt = t - pt
        dx, dy, dpsi = pose[0] - px, pose[1] - py, wrap(pose[2] - ppsi)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        raw = np.array([c * dx + s * dy, -s * dx + c * dy, dpsi]) / dt     # (3.1)-(3.3) inverted
        a = dt / (self.tau + dt) if self.tau > 0 else 1.0
        self.v = self.v + a * (raw - self.v)
        self.prev = (pose, t)
        return self.v.copy()


@dataclass
class LoopReport:
    frames: int = 0
    poses: int = 0
    commands: int = 0
    stops: list[float] = field(default_factory=list)        # loop time of each STOP sent
    resumes: list[float] = field(default_factory=list)
    latency_ms: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in (*STAGES, "total")})
    log: list[dict] = field(default_factory=list)
    ended: str = ""
    reconnects: int = 0

    def summary(self) -> dict:
        lat = {}
        for k, v in self.latency_ms.items():
            if v:
                a = np.asarray(v)
                lat[k] = {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
                          "max_ms": float(a.max()), "n": len(a)}
        return {"frames": self.frames, "poses": self.poses, "commands": self.commands, "stops": len(self.stops),
                "resumes": len(self.resumes), "reconnects": self.reconnects, "latency": lat, "ended": self.ended}


def _send(link, rep, action):
    """One link action; a failed port is reopened (HELLO, fresh sequence numbers above the NXT's
    last accepted one, docs/nxt.md) and the action is not repeated: the next frame supersedes it."""
    try:
        return action()
    except LinkError:
        rep.reconnects += 1
        link.reconnect()
        return None


def check_setpoint(text) -> tuple[float, float, float]:
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise ArgumentError("--setpoint", f"{text!r}: expected XS,YS,PSIS (m, m, rad), finite")
    return tuple(vals)


def run_loop(source, tracker: Tracker, vehicle: str, link, setpoint, *, pose_timeout: float = 0.2,
             tau: float = 0.05, duration: float = math.inf, max_frames: int = 1_000_000,
             settings: DetectorSettings = DetectorSettings(), heartbeat: float = 0.05, on_frame=None,
             clock=time.monotonic) -> LoopReport:
    """Run until the source ends, ``duration`` s pass, ``max_frames`` frames or Ctrl-C; STOP at the
    end, however the loop ends."""
    ids = [t.id for t in tracker.tracks]
    if vehicle not in ids:
        raise ArgumentError("--vehicle", f"{vehicle!r} is not a tracked vehicle ({', '.join(ids)})")
    if not (math.isfinite(pose_timeout) and 0 < pose_timeout):
        raise ArgumentError("--pose-timeout", f"{pose_timeout!r}: must be a finite number of seconds > 0")
    k = ids.index(vehicle)
    filt = PoseFilter(tau, pose_timeout)
    rep = LoopReport()
    start = clock()
    last_ok = start
    stopped = False
    last_sent = start
    xs, ys, psis = setpoint
    try:
        while rep.frames < max_frames and clock() - start < duration:
            if hasattr(source, "wait"):
                source.wait()                       # a camera's frame period, or a file played in real time
            t0 = clock()
            item = source.read()
            t1 = clock()
            if item is None:
                rep.ended = "end of video"
                break
            frame, t_frame = item
            rep.frames += 1
            res = tracker.update(detect_blobs(frame, settings), t_frame)
            t2 = clock()
            r = res[k]
            entry = {"t": t_frame, "loop_t": t1 - start, "status": r.status}
            if r.status == "ok":
                rep.poses += 1
                v = filt(r.pose, t_frame)
                t3 = clock()
                _send(link, rep, lambda: link.command("pose", [*r.pose, *v.tolist(), xs, ys, psis]))
                rep.commands += 1
                last_sent = t4 = clock()
                if stopped:
                    rep.resumes.append(t4 - start)
                    stopped = False
                last_ok = t4
                entry.update(x=r.pose[0], y=r.pose[1], psi=r.pose[2], vx=float(v[0]), vy=float(v[1]),
                             omega=float(v[2]))
                for name, a, b in (("capture", t0, t1), ("pose", t1, t2), ("filter", t2, t3), ("send", t3, t4)):
                    rep.latency_ms[name].append(1000 * (b - a))
                rep.latency_ms["total"].append(1000 * (t4 - t0))
            else:
                now = clock()
                if not stopped and now - last_ok >= pose_timeout:
                    _send(link, rep, link.stop)
                    rep.stops.append(now - start)
                    stopped = True
                    last_sent = now
                elif now - last_sent >= heartbeat:
                    _send(link, rep, link.heartbeat)
                    last_sent = now
            _send(link, rep, link.poll)
            entry["stopped"] = stopped
            rep.log.append(entry)
            if on_frame is not None:
                on_frame(frame, res, entry)
        else:
            rep.ended = "duration" if clock() - start >= duration else "max frames"
    except KeyboardInterrupt:
        rep.ended = "interrupted"
    finally:
        try:                                    # the vehicle is stopped however the loop ends
            link.stop()
        except LinkError:
            pass
        rep.stops.append(clock() - start)
    return rep
