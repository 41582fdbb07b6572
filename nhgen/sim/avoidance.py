"""Real-time obstacle avoidance with limit cycles (thesis Section 2.4) and coordination slots (2.3).

:class:`AvoidanceSupervisor` runs at every sample before the reference posture
is taken.  It looks along the straight segment from the reference point to
the target and picks the nearest obstacle whose limit cycle (a circle of
radius ``obstacle radius + margin``) the segment enters.  While one blocks the
way the reference follows that obstacle's cycle (2.16)-(2.22); when the way
is clear it switches to the next blocking obstacle or back to target tracking
(2.12), (2.13).  Obstacles may move (the cycle centre then moves with them).

Why no crossing: on a cycle the reference converges from outside without
crossing it (V' = -2 k V (V - 1)).  Target tracking with ``k1 = k2`` and a
static target moves along the straight segment to the target, and it is
used only while that segment is clear of every cycle, so it cannot enter one
either.  A moving obstacle that drives into a reference from the side of the
path is outside this argument; the runs report the clearance they achieved.

:func:`assign_slots` gives N robots evenly spaced phase slots on one ellipse
(Section 2.3, this project's design; see docs/robot.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError
from .robot import Cycle, Ramp, ReferenceGenerator, Target


@dataclass
class Obstacle:
    centre: tuple[float, float]
    radius: float
    velocity: tuple[float, float] = (0.0, 0.0)

    def at(self, t):
        return (self.centre[0] + self.velocity[0] * t, self.centre[1] + self.velocity[1] * t)


def segment_entry(p, q, c, R):
    """Distance along the segment ``p -> q`` at which it enters the open disc ``|x - c| < R``; None if never."""
    p, q, c = (np.asarray(v, dtype=float) for v in (p, q, c))
    d = q - p
    L = float(np.hypot(*d))
    f = p - c
    if float(f @ f) < R * R:
        return 0.0
    if L == 0.0:
        return None
    u = d / L
    bq = float(f @ u)
    disc = bq * bq - (float(f @ f) - R * R)
    if disc <= 0.0:
        return None
    s = -bq - math.sqrt(disc)
    # strictly inside the segment, and a real chord (not a grazing touch)
    if 0.0 <= s <= L and math.sqrt(disc) > 1e-9 * R:
        return s
    return None


@dataclass
class AvoidanceSupervisor:
    """Switch between target tracking and the nearest blocking obstacle's limit cycle."""

    target: Target
    obstacles: list[Obstacle]
    margin: float = 0.05
    speed: float = 0.1
    k: float = 0.3
    restart_ramp: bool = True
    active: int | None = None          # index of the obstacle being circled; None: target tracking
    switches: list = field(default_factory=list)
    #: re-engaging the obstacle just left needs the path to cut this fraction of its radius deep
    hysteresis: float = 0.1
    last: int | None = None

    def __post_init__(self):
        if not (self.speed > 0 and self.k > 0):
            raise ArgumentError("avoidance", "speed and gain k must be positive")
        if self.margin < 0:
            raise ArgumentError("avoidance.margin", f"must be >= 0, got {self.margin}")
        for i, o in enumerate(self.obstacles):
            if not o.radius > 0:
                raise ArgumentError(f"obstacle {i + 1}", f"radius must be positive, got {o.radius}")
        for i, o in enumerate(self.obstacles):
            for j in range(i + 1, len(self.obstacles)):
                q = self.obstacles[j]
                dist = math.dist(o.at(0.0), q.at(0.0))
                if dist < self.cycle_radius(i) + self.cycle_radius(j):
                    raise ArgumentError("obstacles", f"obstacles {i + 1} and {j + 1} overlap: their limit cycles "
                                        f"(radius + margin) need centres {self.cycle_radius(i) + self.cycle_radius(j):.3g} m "
                                        f"apart, got {dist:.3g} m")
            if math.dist(o.at(0.0), self.target.at(0.0)) <= self.cycle_radius(i):
                raise ArgumentError("target", f"target {self.target.at(0.0)} is inside obstacle {i + 1}'s limit cycle "
                                    f"(centre {o.at(0.0)}, radius + margin {self.cycle_radius(i):.3g} m)")

    def cycle_radius(self, i):
        return self.obstacles[i].radius + self.margin

    def check_start(self, start):
        for i, o in enumerate(self.obstacles):
            if math.dist(start, o.at(0.0)) <= self.cycle_radius(i):
                raise ArgumentError("start", f"start {tuple(start)} is inside obstacle {i + 1}'s limit cycle "
                                    f"(centre {o.at(0.0)}, radius + margin {self.cycle_radius(i):.3g} m)")

    def cycle(self, i, p, t) -> Cycle:
        o = self.obstacles[i]
        c = o.at(t)
        tgt = self.target.at(t)
        cross = (tgt[0] - p[0]) * (c[1] - p[1]) - (tgt[1] - p[1]) * (c[0] - p[0])
        d = 1.0 if cross >= 0.0 else -1.0        # obstacle on the left: pass it on the right
        R = self.cycle_radius(i)
        # Cycle.centre is the centre at t = 0 for a constant velocity
        c0 = (c[0] - o.velocity[0] * t, c[1] - o.velocity[1] * t)
        return Cycle(a=R, b=R, direction=d, centre=c0, centre_velocity=o.velocity,
                     Omega=self.speed / R, k1=self.k, k2=self.k)

    def choose(self, p, t):
        tgt = self.target.at(t)
        best, best_s = None, math.inf
        for i, o in enumerate(self.obstacles):
            R = self.cycle_radius(i) * ((1.0 - self.hysteresis) if i == self.last and self.active is None else 1.0)
            s = segment_entry(p, tgt, o.at(t), R)
            if s is not None and s < best_s:
                best, best_s = i, s
        return best

    def field(self, mode, p, t):
        """Direction field of ``mode`` at ``p`` with the final (un-ramped) gains and rate."""
        probe = ReferenceGenerator(p, mode, Ramp(period=1e-6, floor=0.01, t0=-1.0))
        return probe.rate(t, np.asarray(p, dtype=float))

    def entering(self, mode, p, t, skip=None):
        """The first obstacle near ``p`` (within half a radius of its cycle) that ``mode``'s field enters."""
        f = None
        for m, o in enumerate(self.obstacles):
            if m == skip:
                continue
            c = o.at(t)
            dist = math.dist(p, c)
            if dist - self.cycle_radius(m) > 0.5 * self.cycle_radius(m):
                continue
            if f is None:
                f = self.field(mode, p, t)
            rel = (p[0] - c[0], p[1] - c[1])
            vrel = (f[0] - o.velocity[0], f[1] - o.velocity[1])
            if rel[0] * vrel[0] + rel[1] * vrel[1] < 0.0:
                return m
        return None

    def _switch(self, choice, ref, t):
        mode = self.target if choice is None else self.cycle(choice, ref.p, t)
        # back onto the obstacle just left (a moving obstacle drifting into the path): keep the ramp
        again = choice is not None and choice == self.last and self.active is None
        ref.switch(mode, t, restart_ramp=(self.restart_ramp and not again) or t == 0)
        if self.active is not None and self.active != -1:
            self.last = self.active
        if t > 0:
            self.switches.append({"t": round(t, 6), "from": _name(self.active), "to": _name(choice)})
        self.active = choice

    def __call__(self, t, ref: ReferenceGenerator):
        """Once per sample: keep, or switch, the reference mode (see the module docstring)."""
        p = tuple(ref.p)
        cand = self.choose(p, t)
        if t == 0:
            self.active = -1
        if cand == self.active:
            if cand is not None:          # still circling: does the field push into a neighbour?
                m = self.entering(self.cycle(cand, p, t), p, t, skip=cand)
                if m is not None and self.entering(self.cycle(m, p, t), p, t, skip=m) != cand:
                    self._switch(m, ref, t)
            return
        if cand is None:                  # the straight segment is clear: target tracking is safe
            self._switch(None, ref, t)
            return
        m = self.entering(self.cycle(cand, p, t), p, t, skip=cand)
        if m is None:
            self._switch(cand, ref, t)
        elif m != self.active:
            self._switch(m, ref, t)
        if self.active == -1:             # t = 0 and no admissible choice: the entered obstacle
            self._switch(m, ref, t)


def _name(i):
    return "target" if i is None else f"obstacle {i + 1}"


def assign_slots(starts, cycle: Cycle) -> list[float]:
    """Evenly spaced phase slots for robots starting at ``starts`` (Section 2.3).

    Robots keep their cyclic order around the ellipse (sorted by their initial
    phase ``atan2(xi2/b, xi1/a)`` in the direction of motion), slot ``j`` of
    ``N`` is ``offset + d 2 pi j / N``, and ``offset`` is the circular mean of
    the robots' phases minus their slot spacing, so the total phase correction
    is as small as possible.
    """
    n = len(starts)
    if n == 0:
        return []
    ph = [cycle.phase(x, y, 0.0) for x, y in starts]
    d = cycle.direction
    order = sorted(range(n), key=lambda i: (d * ph[i]) % (2 * math.pi))
    rank = {i: j for j, i in enumerate(order)}
    rel = [ph[i] - d * 2 * math.pi * rank[i] / n for i in range(n)]
    offset = math.atan2(sum(math.sin(r) for r in rel), sum(math.cos(r) for r in rel))
    return [offset + d * 2 * math.pi * rank[i] / n for i in range(n)]
