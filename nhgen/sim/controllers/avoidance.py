"""Real-time obstacle avoidance with limit cycles (thesis Section 2.4) and coordination slots (2.3).

:class:`AvoidanceSupervisor` runs at every sample before the reference posture
is taken.  It looks along the (predicted) straight path from the reference
point to the target and picks the first obstacle whose limit cycle (a circle
of radius ``obstacle radius + margin``, predicted at the obstacle's velocity)
the path enters.  While one blocks the
way the reference follows that obstacle's cycle (2.16)-(2.22); when the way
is clear it switches to the next blocking obstacle or back to target tracking
(2.12), (2.13).  Obstacles may move (the cycle centre then moves with them).

Why no crossing: on a cycle the reference converges from outside without
crossing it (V' = -2 k V (V - 1)), and the cycle moves with its obstacle
((2.19)-(2.22), moving centre).  Target tracking with ``k1 = k2`` solves
(2.12), (2.13) in closed form, ``p_r(t + tau) = p_t(t + tau) + (p_r - p_t)
exp(-int k)`` with the ramped gain (2.14), (2.15): for a static target it
moves along the straight segment to the target.  "The way is clear" is
tested on that predicted motion against each obstacle's predicted cycle
(constant velocity) over the whole approach, not against the cycle's
current position, so a moving obstacle cannot drive into a reference that
has just switched to target tracking (and is still slow, its gain ramp
having restarted).  A reference that a moving obstacle did push inside a
cycle converges to it from inside and never reaches it exactly; it may
leave as soon as its predicted motion gets no closer to the moving centre.
Obstacles that accelerate, or that drive into a reference on another
obstacle's cycle, are outside this argument; the runs report the clearance
they achieved.

:func:`assign_slots` gives N robots evenly spaced phase slots on one ellipse
(Section 2.3, this project's design; see docs/robot.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ...errors import ArgumentError
from .reference import Cycle, Ramp, ReferenceGenerator, Target, ramp_values


def _ramp_integral_table(period, final, floor, n=400):
    """``s -> int_0^s k`` of the gain ramp (2.14), (2.15) on ``[0, period]`` (trapezoidal, cached)."""
    key = (float(period), float(final), float(floor), n)
    tab = _RAMP_TABLES.get(key)
    if tab is None:
        s = np.linspace(0.0, period, n + 1)
        k = np.array([ramp_values(float(u), 0.0, period, final, floor)[0] for u in s])
        tab = (s, np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(s))]))
        _RAMP_TABLES[key] = tab
    return tab


_RAMP_TABLES: dict = {}


def gain_integral(ramp: Ramp, final: float, t: float, tau: np.ndarray) -> np.ndarray:
    """``int_t^{t + tau} k`` for the ramped gain ``k`` of (2.14), (2.15) (held at ``final`` after the ramp)."""
    s, G = _ramp_integral_table(ramp.period, final, ramp.floor)

    def cum(u):
        u = np.asarray(u, dtype=float)
        below = final * ramp.floor * np.minimum(u, 0.0)            # before t0 the gain sits at its floor
        inside = np.interp(np.clip(u, 0.0, ramp.period), s, G)
        after = final * np.maximum(u - ramp.period, 0.0)
        return below + inside + after

    return cum(t + tau - ramp.t0) - cum(t - ramp.t0)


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
    #: prediction of the target-tracking path: horizon (s), step (s), tolerance (m)
    horizon: float = 30.0
    dt_predict: float = 0.02
    tol: float = 1e-6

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

    # ------------------------------------------------------------------ prediction (Section 2.4)
    def predict(self, p, t, ramp: Ramp):
        """Target-tracking reference from ``p`` at ``t``: ``(tau, path)`` over the approach.

        With ``k1 = k2 = k``, (2.12), (2.13) give ``e' = -k(t) e`` for ``e = p_r - p_t``
        (``p_t`` moving at constant velocity), so ``p_r(t + tau) = p_t(t + tau) + e(t)
        exp(-int k)`` with the ramped gain (2.14), (2.15).  The horizon ends when ``|e|``
        is below 1 mm (the reference has arrived) or at ``horizon`` seconds.
        """
        tau = np.arange(0.0, self.horizon + 0.5 * self.dt_predict, self.dt_predict)
        e0 = np.subtract(p, self.target.at(t))
        decay = np.exp(-gain_integral(ramp, self.k, t, tau))
        n = int(np.searchsorted(-decay * float(np.hypot(*e0)), -1e-3)) + 1
        tau, decay = tau[:n], decay[:n]
        pt = np.asarray(self.target.at(t)) + np.outer(tau, self.target.velocity)
        return tau, pt + np.outer(decay, e0)

    def _centres(self, i, t, tau):
        o = self.obstacles[i]
        return np.asarray(o.at(t)) + np.outer(tau, o.velocity)

    def _tracking_ramp(self, ref: ReferenceGenerator, t):
        """The ramp target tracking would run on from ``t``: restarted by a switch (``_switch``)."""
        if self.active is None or not self.restart_ramp:
            return ref.ramp
        return replace(ref.ramp, t0=t)

    def blocking(self, p, t, ramp: Ramp):
        """``(i, tau_entry)`` of the first obstacle whose predicted cycle the predicted path enters.

        "Enters" means: comes closer to the obstacle's predicted centre than the cycle radius
        (``1 - hysteresis`` of it for the obstacle just left), or than it is now if a moving
        obstacle has already pushed the reference inside (it may then leave, moving outwards).
        """
        tau, path = self.predict(p, t, ramp)
        best, best_tau = None, math.inf
        for i in range(len(self.obstacles)):
            R = self.cycle_radius(i) * ((1.0 - self.hysteresis) if i == self.last and self.active is None else 1.0)
            c = self._centres(i, t, tau)
            dist = np.hypot(path[:, 0] - c[:, 0], path[:, 1] - c[:, 1])
            inside = np.nonzero(dist < min(R, float(dist[0])) - self.tol)[0]
            if inside.size and tau[inside[0]] < best_tau:
                best, best_tau = i, float(tau[inside[0]])
        return best, best_tau

    def direction(self, i, p, t, ramp: Ramp) -> float:
        """Orbit direction ``d`` for obstacle ``i``: pass on the side away from its predicted centre.

        The side is taken at the predicted closest approach of the target-tracking path to the
        moving centre, so an obstacle crossing the path is passed behind, on the side it moves
        away from (for a static obstacle: the side away from its centre, as before).
        """
        tau, path = self.predict(p, t, ramp)
        c = self._centres(i, t, tau)
        j = int(np.argmin(np.hypot(path[:, 0] - c[:, 0], path[:, 1] - c[:, 1])))
        u = np.subtract(self.target.at(t), p)
        rel = c[j] - path[j]
        cross = u[0] * rel[1] - u[1] * rel[0]
        return 1.0 if cross >= 0.0 else -1.0    # obstacle on the left: pass it on the right

    def cycle(self, i, p, t, ramp: Ramp | None = None) -> Cycle:
        o = self.obstacles[i]
        c = o.at(t)
        d = self.direction(i, p, t, ramp if ramp is not None else Ramp(period=1e-6, floor=1.0))
        R = self.cycle_radius(i)
        # Cycle.centre is the centre at t = 0 for a constant velocity
        c0 = (c[0] - o.velocity[0] * t, c[1] - o.velocity[1] * t)
        return Cycle(a=R, b=R, direction=d, centre=c0, centre_velocity=o.velocity,
                     Omega=self.speed / R, k1=self.k, k2=self.k)

    def choose(self, p, t, ramp: Ramp | None = None):
        return self.blocking(p, t, ramp if ramp is not None else Ramp(period=1e-6, floor=1.0))[0]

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
        mode = self.target if choice is None else self.cycle(choice, ref.p, t, self._tracking_ramp(ref, t))
        # back onto the obstacle just left (a moving obstacle drifting into the path): keep the ramp
        again = choice is not None and choice == self.last and self.active is None
        ref.switch(mode, t, restart_ramp=(self.restart_ramp and not again) or t == 0)
        if self.active is not None and self.active != -1:
            self.last = self.active
        # the initial mode is the first entry (from None at t = 0), then every switch
        self.switches.append({"t": round(t, 6), "from": None if t == 0 else _name(self.active),
                              "to": _name(choice)})
        self.active = choice

    def __call__(self, t, ref: ReferenceGenerator):
        """Once per sample: keep, or switch, the reference mode (see the module docstring)."""
        p = tuple(ref.p)
        if t == 0:
            self.active = -1
        ramp = self._tracking_ramp(ref, t)
        cand = self.choose(p, t, ramp)
        if cand == self.active:
            if cand is not None:          # still circling: does the field push into a neighbour?
                mode = ref.mode if isinstance(ref.mode, Cycle) else self.cycle(cand, p, t, ramp)
                m = self.entering(mode, p, t, skip=cand)
                if m is not None and self.entering(self.cycle(m, p, t, ramp), p, t, skip=m) != cand:
                    self._switch(m, ref, t)
            return
        if cand is None:                  # the predicted path is clear: target tracking is safe
            self._switch(None, ref, t)
            return
        m = self.entering(self.cycle(cand, p, t, ramp), p, t, skip=cand)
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
