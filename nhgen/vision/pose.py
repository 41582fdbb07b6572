"""Vehicle poses from LED blobs, and identities across frames.

Per frame (``Tracker.update``):

1. Every blob is mapped to the plane at each LED height of the layouts
   (undistortion, then the plane homography at that height, nhgen.vision.calib).
2. *LED-like* blobs are round (elongation at most ``MAX_ELONGATION``) and no larger
   than the layout's biggest LED allows.
3. *Pairs*: two LED-like blobs whose distance is the declared bow-stern spacing
   within the layout's tolerance.  Bow and stern are told apart by size and/or by
   the marker LED, found where the pose puts it in one orientation and not in the
   other.
   Blur shrinks the measured size ratio towards 1, so the larger blob is the bow
   (or the stern, as declared) when the log of the measured ratio has the right
   sign and at least ``SIZE_DEAD_ZONE`` times the declared log-ratio; inside the
   dead zone the pair is undecided.
4. A pair is a *candidate* only if none of its blobs belongs to another pair (no
   rival partner), its orientation is decided, and no other blob lies within the
   layout's footprint plus ``GUARD_MARGIN`` around it (a reflection, a glint or a merged light next to
   the vehicle).  Everything else is a rejected pair, remembered by position.
5. Candidates are assigned to the tracks of vehicles with that layout by
   ``scipy.optimize.linear_sum_assignment`` on the distance to the last pose over
   a gate (``max_speed`` times the time since the last pose, plus tolerances),
   and the heading change over its own gate (``max_yaw_rate``), so that a pose
   flipped end for end or a jump is refused: continuity between frames.
   Each track keeps a running size of each of its LEDs; a candidate whose blobs
   changed size by more than ``SIZE_MEMORY`` (a merged light, a swapped pair) is
   refused.
6. A vehicle without an assigned candidate gets *no pose* and a status:
   ``missing`` (nothing near it), ``ambiguous`` (a rejected pair near it) or
   ``jump`` (a candidate near it that fails the continuity gate).

Pose = the midpoint and heading of the bow and stern LEDs moved to the body
origin (``LedLayout.pose_from``).  A vehicle's first pose is taken near its
declared start, or, for vehicles without one, on the first frame that shows
exactly as many candidates as vehicles of that layout and no rejected pair,
numbered in order of increasing x.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..model.leds import LedLayout
from .calib import Calibration
from .detect import Blobs

MAX_ELONGATION = 1.22     # a round LED measures <= 1.21 at 4 grey levels of noise; merged pairs above
SIZE_MEMORY = 1.25        # a tracked LED's size may change by this factor from frame to frame
ACQUIRE_RADIUS = 0.3      # m around a declared start
GATE_MAX = 1.0            # m, the largest gate of a vehicle lost for a while
HEADING_MARGIN = 0.15     # rad, added to max_yaw_rate * dt
SIZE_DEAD_ZONE = 0.25     # |log measured ratio| below this fraction of |log declared ratio|: undecided
GUARD_MARGIN = 0.05       # m beyond the layout's footprint where any other light voids the pose
INVALID = 1e6


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class VehiclePose:
    id: str
    model: str
    status: str                       # ok, missing, ambiguous, jump, acquiring
    pose: tuple[float, float, float] | None = None
    leds_px: dict[str, tuple[float, float]] | None = None

    def to_json(self) -> dict:
        d = {"id": self.id, "model": self.model, "status": self.status}
        if self.pose is not None:
            d.update(x=self.pose[0], y=self.pose[1], psi=self.pose[2])
        return d


@dataclass
class _Pair:
    blobs: tuple[int, ...]
    pose: tuple[float, float, float] | None
    centre: tuple[float, float]
    ok: bool
    reason: str
    names: dict[str, int] = field(default_factory=dict)


@dataclass
class Track:
    id: str
    layout: LedLayout
    start: tuple[float, float] | None = None
    pose: tuple[float, float, float] | None = None
    t: float | None = None
    sizes: dict[str, float] = field(default_factory=dict)     # running size of each LED (px)

    def size_consistent(self, cand: "_Pair", blobs: Blobs) -> bool:
        """Each LED's blob is within a factor SIZE_MEMORY of its running size (a merged or swapped
        blob is not)."""
        for name, k in cand.names.items():
            ref = self.sizes.get(name)
            if ref is not None and abs(math.log(blobs.radius[k] / ref)) > math.log(SIZE_MEMORY):
                return False
        return True


def layout_pairs(layout: LedLayout, blobs: Blobs, plane: dict[float, np.ndarray], gsd: float) -> list[_Pair]:
    """Every pair of LED-like blobs at the bow-stern spacing, judged (steps 2 to 4)."""
    n = len(blobs)
    if n < 2:
        return []
    r_m = blobs.radius * gsd
    rmax = max(led.radius for led in layout.leds.values())
    like = (blobs.elongation <= MAX_ELONGATION) & (r_m <= 2.5 * rmax + 1.5 * gsd)
    idx = np.flatnonzero(like)
    bow, stern, marker = layout.bow, layout.stern, layout.marker
    pb, ps = plane[bow.z], plane[stern.z]
    log_rho = math.log(bow.radius / stern.radius)
    pairs: list[_Pair] = []
    for a in range(len(idx)):
        for b in range(a + 1, len(idx)):
            i, j = int(idx[a]), int(idx[b])
            fits = [abs(math.dist(pb[p], ps[q]) - layout.spacing) <= layout.tolerance for p, q in ((i, j), (j, i))]
            if not any(fits):
                continue
            options = []                       # (bow blob, stern blob) orientations still possible
            if layout.by_size:
                lr = math.log(max(blobs.radius[i], 1e-6) / max(blobs.radius[j], 1e-6))
                if abs(lr) > abs(log_rho) + math.log(SIZE_MEMORY):
                    pass            # blur only brings the ratio towards 1: one blob is too large for an LED
                elif lr * math.copysign(1, log_rho) >= SIZE_DEAD_ZONE * abs(log_rho):
                    options = [(i, j)]
                elif -lr * math.copysign(1, log_rho) >= SIZE_DEAD_ZONE * abs(log_rho):
                    options = [(j, i)]
            else:
                options = [(i, j), (j, i)]
            options = [o for o in options if fits[0 if o == (i, j) else 1]]
            found = {}
            if marker is not None:
                pm = plane[marker.z]
                for o in ([(i, j), (j, i)] if not options else options):
                    pose = layout.pose_from(pb[o[0]], ps[o[1]])
                    mx, my, _, _ = layout.world_leds(pose)["marker"]
                    d = np.hypot(pm[idx, 0] - mx, pm[idx, 1] - my)
                    d[(idx == i) | (idx == j)] = np.inf
                    k = int(np.argmin(d))
                    if d[k] <= 1.5 * layout.tolerance:
                        found[o] = int(idx[k])
                if layout.by_size:
                    options = [o for o in options if o in found]
                else:
                    options = [o for o in ([(i, j), (j, i)]) if o in found and fits[0 if o == (i, j) else 1]]
            centre = tuple(((pb[i] + ps[j]) / 2).tolist())
            if len(options) != 1:
                reason = ("marker LED not found" if marker is not None and not found
                          else "bow and stern not told apart")
                pairs.append(_Pair((i, j), None, centre, False, reason))
                continue
            o = options[0]
            names = {"bow": o[0], "stern": o[1]}
            if marker is not None:
                names["marker"] = found[o]
            pose = layout.pose_from(pb[o[0]], ps[o[1]])
            pairs.append(_Pair(tuple(names.values()), pose, centre, True, "", names))
    # step 4: rival partners and extra blobs
    count = np.zeros(n, int)
    for p in pairs:
        count[list(p.blobs)] += 1
    guard = layout.footprint + GUARD_MARGIN + layout.tolerance
    zs = plane[bow.z]
    for p in pairs:
        if not p.ok:
            continue
        if (count[list(p.blobs)] > 1).any():
            p.ok, p.reason = False, "an LED pairs with more than one partner"
            continue
        c = p.centre
        d = np.hypot(zs[:, 0] - c[0], zs[:, 1] - c[1])
        d[list(p.blobs)] = np.inf
        if (d <= guard).any():
            p.ok, p.reason = False, "another light next to the vehicle"
    return pairs


class Tracker:
    """Poses of several vehicles with identities kept across frames."""

    def __init__(self, cal: Calibration, vehicles):
        """``vehicles``: list of ``(id, LedLayout, start (x, y) or None)``."""
        cal.require_plane()
        self.cal = cal
        self.tracks = [Track(i, lay, start) for i, lay, start in vehicles]
        ids = [t.id for t in self.tracks]
        if len(set(ids)) != len(ids):
            raise ValueError("vehicle ids must be unique")
        self.layouts: dict[str, LedLayout] = {}
        for t in self.tracks:
            self.layouts.setdefault(str(t.layout.file), t.layout)
        self.heights = sorted({z for lay in self.layouts.values() for z in lay.heights})
        self.gsd = {z: cal.metres_per_pixel(z) for z in self.heights}

    def update(self, blobs: Blobs, t: float) -> list[VehiclePose]:
        plane = {z: self.cal.to_plane(blobs.uv, z) if len(blobs) else np.zeros((0, 2)) for z in self.heights}
        results: dict[str, VehiclePose] = {}
        pairs = {key: layout_pairs(lay, blobs, plane, self.gsd[lay.bow.z]) for key, lay in self.layouts.items()}
        if len(pairs) > 1:                   # a blob claimed by candidates of two layouts belongs to neither
            use = np.zeros(len(blobs), int)
            for ps in pairs.values():
                for b in {k for p in ps if p.ok for k in p.blobs}:
                    use[b] += 1
            for ps in pairs.values():
                for p in ps:
                    if p.ok and (use[list(p.blobs)] > 1).any():
                        p.ok, p.reason = False, "an LED is also claimed by another vehicle type"
        for key, lay in self.layouts.items():
            tracks = [tr for tr in self.tracks if str(tr.layout.file) == key]
            cands = [p for p in pairs[key] if p.ok]
            rejected = [p for p in pairs[key] if not p.ok]
            self._assign(tracks, cands, rejected, t, blobs, results)
        return [results[tr.id] for tr in self.tracks]

    def _gates(self, tr: Track, t: float):
        lay = tr.layout
        if tr.pose is not None:
            dt = max(t - tr.t, 0.0)
            return (tr.pose[:2], min(lay.max_speed * dt + 3 * lay.tolerance + 0.02, GATE_MAX),
                    lay.max_yaw_rate * dt + HEADING_MARGIN)
        if tr.start is not None:
            return tr.start, ACQUIRE_RADIUS, math.inf
        return None, math.inf, math.inf

    def _assign(self, tracks, cands, rejected, t, blobs, results):
        free = [tr for tr in tracks if tr.pose is None and tr.start is None]
        if free and len(free) == len(tracks):
            # nobody acquired yet and no starts: wait for an unambiguous view, number by x
            if len(cands) == len(tracks) and not rejected:
                order = sorted(range(len(cands)), key=lambda k: (cands[k].pose[0], cands[k].pose[1]))
                for tr, k in zip(tracks, order):
                    self._accept(tr, cands[k], t, blobs, results)
            else:
                for tr in tracks:
                    results[tr.id] = VehiclePose(tr.id, tr.layout.model, "acquiring")
            return
        cost = np.full((len(tracks), len(cands)), INVALID)
        for a, tr in enumerate(tracks):
            centre, gate, hgate = self._gates(tr, t)
            if centre is None:
                continue
            for b, c in enumerate(cands):
                d = math.dist(centre, c.pose[:2])
                dpsi = abs(wrap(c.pose[2] - tr.pose[2])) if tr.pose is not None else 0.0
                if d <= gate and dpsi <= hgate:
                    cost[a, b] = d / gate + (dpsi / hgate if math.isfinite(hgate) else 0.0)
        taken, resized = set(), set()
        if cands:
            rows, cols = linear_sum_assignment(cost)
            for a, b in zip(rows, cols):
                if cost[a, b] < INVALID:
                    if tracks[a].size_consistent(cands[b], blobs):
                        self._accept(tracks[a], cands[b], t, blobs, results)
                        taken.add(a)
                    else:
                        resized.add(a)
        for a, tr in enumerate(tracks):
            if a in taken:
                continue
            centre, gate, _ = self._gates(tr, t)
            status = "missing"
            if a in resized:
                status = "ambiguous"
            elif centre is not None:
                if any(math.dist(centre, p.centre) <= gate + tr.layout.spacing for p in rejected):
                    status = "ambiguous"
                elif any(math.dist(centre, c.pose[:2]) <= gate for c in cands):
                    status = "jump"
            results[tr.id] = VehiclePose(tr.id, tr.layout.model, status)

    @staticmethod
    def _accept(tr: Track, cand: _Pair, t: float, blobs: Blobs, results):
        tr.pose, tr.t = cand.pose, t
        for name, k in cand.names.items():
            r = float(blobs.radius[k])
            tr.sizes[name] = r if name not in tr.sizes else 0.8 * tr.sizes[name] + 0.2 * r
        results[tr.id] = VehiclePose(tr.id, tr.layout.model, "ok", cand.pose,
                                     {n: tuple(blobs.uv[k].tolist()) for n, k in cand.names.items()})
