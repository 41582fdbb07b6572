"""Synthetic camera frames with a known truth, for tests, benchmarks and demos.

Everything is projected forward with ``cv2.projectPoints`` through a pinhole
camera with lens distortion (:class:`TrueCamera`), so the pose pipeline, which
runs the inverse (undistortion and the plane homography of a calibration), is
checked against an independent forward model:

* LED frames (:func:`render_frame`): every LED is a disc on a plane parallel to
  the floor or water at its declared height, sampled by equal-area points that
  are projected and splatted into the image; then blur (optics), glare (a broad
  soft highlight), specular glints, sensor noise and an optional per-LED image
  jitter.  Partial occlusion removes part of a disc;
* chessboard views (:func:`render_chessboard`): the board's squares, with edges
  sampled densely so that the distortion bends them, filled on a 4x supersampled
  canvas and reduced by area averaging;
* scenes (:func:`pool_scene`, :func:`bad_frame`): vehicles at known poses with
  distractors, and the kinds of bad frame a vision system meets on water:
  a missing LED, merged LEDs, a reflection and a distractor light.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model.leds import LedLayout
from . import cv2
from .calib import Calibration, fit_plane

GOLDEN = math.pi * (3 - math.sqrt(5))


@dataclass
class TrueCamera:
    """The camera that renders: intrinsics, distortion, pose (world -> camera)."""

    K: np.ndarray
    dist: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    size: tuple[int, int] = (640, 480)

    def project(self, xyz) -> np.ndarray:
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        out, _ = cv2().projectPoints(xyz, self.rvec, self.tvec, self.K, self.dist)
        return out.reshape(-1, 2)

    def project_cam(self, xyz_cam) -> np.ndarray:
        """Points already in the camera frame."""
        out, _ = cv2().projectPoints(np.asarray(xyz_cam, dtype=np.float64).reshape(-1, 3), np.zeros(3),
                                     np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def pool_camera() -> TrueCamera:
    """The overhead camera of a 2 m x 3 m pool: 640x480, 2.4 m above the water, tilted
    by 1.6 deg, with a wide lens's barrel distortion (k1 = -0.28); the pool fills the
    image from u = 44 to 610 px and v = 45 to 425 px, about 5.3 mm per pixel."""
    K = np.array([[520.0, 0.0, 321.7], [0.0, 518.5, 238.4], [0.0, 0.0, 1.0]])
    dist = np.array([-0.28, 0.09, 8e-4, -5e-4, 0.0])
    R0 = np.diag([1.0, -1.0, -1.0])                        # camera looks down; image y is world -y
    R = _rot("x", math.radians(0.5)) @ _rot("y", math.radians(1.5)) @ R0
    C = np.array([0.05, 0.0, 2.4])                       # camera centre in the world (m)
    t = -R @ C
    return TrueCamera(K, dist, cv2().Rodrigues(R)[0].ravel(), t)


# ---------------------------------------------------------------------- LED frames
@dataclass
class Light:
    """A disc of light on the plane at height z (m), brightness ``level`` (grey levels)."""

    x: float
    y: float
    z: float
    radius: float
    level: float = 200.0
    cut: float = 0.0            # fraction of the disc's diameter occluded (partial occlusion)
    cut_dir: float = 0.0        # direction of the occluding edge in the plane (rad)
    jitter: tuple[float, float] = (0.0, 0.0)     # image offset of this light (px)


def _disc(n: int = 400) -> np.ndarray:
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    return np.c_[r * np.cos(i * GOLDEN), r * np.sin(i * GOLDEN)]


_DISC = _disc()
_BG_CACHE: dict = {}


def background(cam: TrueCamera) -> np.ndarray:
    """A pool floor seen through the water: a smooth gradient and tile lines, 15 to 45 grey levels."""
    key = (cam.size, cam.rvec.tobytes(), cam.tvec.tobytes())
    if key not in _BG_CACHE:
        w, h = cam.size
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        bg = 25 + 12 * (xx / w) + 6 * np.sin(yy / h * 3.0)
        bg[(yy.astype(int) % 60) < 2] += 8
        bg[(xx.astype(int) % 60) < 2] += 8
        _BG_CACHE[key] = cv2().GaussianBlur(bg.astype(np.float32), (0, 0), 1.5)
    return _BG_CACHE[key]


def _splat(canvas: np.ndarray, uv: np.ndarray, w: np.ndarray) -> None:
    h, wd = canvas.shape
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    for dx, dy, ww in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < wd) & (yi >= 0) & (yi < h)
        np.add.at(canvas, (yi[ok], xi[ok]), (w * ww)[ok])


def render_frame(cam: TrueCamera, lights, rng: np.random.Generator, *, blur: float = 0.8, noise: float = 2.0,
                 glare=(), glints=()) -> np.ndarray:
    """One grey frame (uint8).  ``glare``/``glints``: (u, v, sigma_px, amplitude) Gaussians in the image."""
    w, h = cam.size
    layer = np.zeros((h, w), np.float32)
    for L in lights:
        pts = np.c_[L.x + L.radius * _DISC[:, 0], L.y + L.radius * _DISC[:, 1], np.full(len(_DISC), L.z)]
        uv = cam.project(pts)
        cov = np.cov(uv.T)
        area = 4 * math.pi * math.sqrt(max(np.linalg.det(cov), 1e-12))    # uniform disc: cov = r^2/4 I
        keep = np.ones(len(_DISC), bool)
        if L.cut > 0:
            keep = (_DISC @ np.array([math.cos(L.cut_dir), math.sin(L.cut_dir)])) < 1 - 2 * L.cut
        uv = uv[keep] + np.asarray(L.jitter)
        _splat(layer, uv, np.full(len(uv), L.level * area / len(_DISC), np.float32))
    for u, v, s, a in glints:
        _gauss(layer, u, v, s, a)
    c = cv2()
    if blur > 0:
        layer = c.GaussianBlur(layer, (0, 0), blur)
    img = c.add(background(cam), layer)
    for u, v, s, a in glare:
        _gauss(img, u, v, s, a)
    if noise > 0:                      # Gaussian sensor noise, seeded from rng (cv2.randn is fast)
        c.setRNGSeed(int(rng.integers(2 ** 31)))
        n = np.empty_like(img)
        c.randn(n, 0.0, float(noise))
        img = c.add(img, n)
    img += 0.5
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


def _gauss(img, u, v, s, a):
    h, w = img.shape
    r = int(3 * s + 2)
    x0, x1, y0, y1 = max(0, int(u) - r), min(w, int(u) + r + 1), max(0, int(v) - r), min(h, int(v) + r + 1)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    img[y0:y1, x0:x1] += (a * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * s * s))).astype(np.float32)


def vehicle_lights(layout: LedLayout, pose, level: float = 200.0) -> list[Light]:
    return [Light(x, y, z, r, level) for x, y, z, r in layout.world_leds(pose).values()]


# ---------------------------------------------------------------------- scenes
POOL = (-1.5, 1.5, -1.0, 1.0)      # x from -1.5 to 1.5 m, y from -1 to 1 m


@dataclass
class Frame:
    """A frame to render and its truth: vehicles' poses, and which ones must give no pose."""

    lights: list[Light]
    poses: list[tuple[float, float, float]]
    no_pose: set[int] = field(default_factory=set)   # vehicle indices the frame makes unmeasurable
    kind: str = "clean"
    glare: list = field(default_factory=list)
    glints: list = field(default_factory=list)


def random_poses(rng, layouts, margin: float = 0.25, min_gap: float = 0.5):
    """Random poses in the pool, vehicles at least ``min_gap`` apart."""
    x0, x1, y0, y1 = POOL
    for _ in range(1000):
        poses = [(rng.uniform(x0 + margin, x1 - margin), rng.uniform(y0 + margin, y1 - margin),
                  rng.uniform(-math.pi, math.pi)) for _ in layouts]
        if all(math.dist(a[:2], b[:2]) >= min_gap for i, a in enumerate(poses) for b in poses[i + 1:]):
            return poses
    raise RuntimeError("no room for the vehicles")


def _far_point(rng, cam, avoid, min_dist: float):
    x0, x1, y0, y1 = POOL
    for _ in range(200):
        p = (rng.uniform(x0, x1), rng.uniform(y0, y1))
        if all(math.dist(p, a) >= min_dist for a in avoid):
            return p
    return None


def clutter(rng, cam: TrueCamera, poses, n_glints: int = 3, n_glare: int = 1, n_distractors: int = 1,
            keep_clear: float = 0.7):
    """Glare, glints and distractor lights away from the vehicles (``keep_clear`` m)."""
    glare, glints, extra = [], [], []
    avoid = [p[:2] for p in poses]
    for _ in range(n_glare):
        p = _far_point(rng, cam, avoid, keep_clear + 0.2)
        if p:
            u, v = cam.project([[p[0], p[1], 0.0]])[0]
            glare.append((u, v, rng.uniform(25, 45), rng.uniform(60, 110)))
    for _ in range(n_glints):
        p = _far_point(rng, cam, avoid, keep_clear)
        if p:
            u, v = cam.project([[p[0], p[1], 0.0]])[0]
            glints.append((u, v, rng.uniform(0.6, 1.5), rng.uniform(80, 220)))
    for _ in range(n_distractors):
        p = _far_point(rng, cam, avoid, keep_clear)
        if p:
            extra.append(Light(p[0], p[1], 0.0, rng.uniform(0.006, 0.02), rng.uniform(120, 220)))
    return glare, glints, extra


def clean_frame(rng, cam, layouts, poses, jitter_px: float = 0.0, occlude: float = 0.0) -> Frame:
    lights = []
    for lay, pose in zip(layouts, poses):
        for L in vehicle_lights(lay, pose, rng.uniform(170, 230)):
            if jitter_px:
                L.jitter = tuple(rng.normal(0.0, jitter_px, 2))
            lights.append(L)
    if occlude:
        L = lights[rng.integers(len(lights))]
        L.cut, L.cut_dir = occlude, rng.uniform(-math.pi, math.pi)
    glare, glints, extra = clutter(rng, cam, poses)
    return Frame(lights + extra, list(poses), set(), "clean", glare, glints)


BAD_KINDS = ("missing", "merged", "reflection", "distractor")


def bad_frame(kind: str, rng, cam, layouts, poses) -> Frame:
    """A frame where vehicle 0 cannot be measured, of the given kind.

    * ``missing``: one of its LEDs is fully occluded;
    * ``merged``: a second light touches one LED, so the two make one blob;
    * ``reflection``: a specular reflection of an LED on the water, a dimmer disc
      of the same size 2 to 5 cm away;
    * ``distractor``: a light of the other LED's size at exactly the bow-stern
      spacing from one LED, so that it pairs with it as well as the true partner."""
    f = clean_frame(rng, cam, layouts, poses)
    lay, pose = layouts[0], poses[0]
    own = f.lights[:len(lay.leds)]
    which = int(rng.integers(2))            # 0 bow, 1 stern
    L = own[which]
    other = own[1 - which]
    if kind == "missing":
        f.lights.remove(L)
    elif kind == "merged":
        a = rng.uniform(-math.pi, math.pi)
        d = L.radius + 0.6 * other.radius
        f.lights.append(Light(L.x + d * math.cos(a), L.y + d * math.sin(a), L.z, other.radius, L.level))
    elif kind == "reflection":
        a = rng.uniform(-math.pi, math.pi)
        d = rng.uniform(0.02, 0.05) + L.radius
        f.lights.append(Light(L.x + d * math.cos(a), L.y + d * math.sin(a), L.z, L.radius, 0.6 * L.level))
    elif kind == "distractor":
        base = math.atan2(other.y - L.y, other.x - L.x)
        a = base + rng.choice([-1, 1]) * rng.uniform(0.6, math.pi - 0.6)
        s = lay.spacing
        f.lights.append(Light(L.x + s * math.cos(a), L.y + s * math.sin(a), L.z, other.radius, other.level))
    else:
        raise ValueError(kind)
    f.kind = kind
    f.no_pose = {0}
    return f


def draw(cam, frame: Frame, rng, blur: float = 0.8, noise: float = 2.0) -> np.ndarray:
    return render_frame(cam, frame.lights, rng, blur=blur, noise=noise, glare=frame.glare, glints=frame.glints)


def trajectory_poses(t: float, n: int):
    """Smooth test trajectories: n vehicles on a circle of 0.6 m radius, 120 deg apart (coordination,
    Section 2.4), 0.25 m/s; n = 1: one vehicle on a figure of eight."""
    if n == 1:
        w = 0.25
        x, y = 0.9 * math.sin(w * t), 0.5 * math.sin(2 * w * t)
        dx, dy = 0.9 * w * math.cos(w * t), 1.0 * w * math.cos(2 * w * t)
        return [(x, y, math.atan2(dy, dx))]
    w = 0.25 / 0.6
    out = []
    for k in range(n):
        a = w * t + 2 * math.pi * k / n
        out.append((0.6 * math.cos(a), 0.6 * math.sin(a), (a + math.pi / 2 + math.pi) % (2 * math.pi) - math.pi))
    return out


# ---------------------------------------------------------------------- calibration views
def render_chessboard(cam: TrueCamera, board, square: float, rvec, tvec, rng, ss: int = 4,
                      blur: float = 0.6, noise: float = 2.0) -> np.ndarray:
    """A grey view of a chessboard (``board`` inner corners) at pose (rvec, tvec), uint8."""
    c = cv2()
    w, h = cam.size
    cols, rows = board
    canvas = np.full((h * ss, w * ss), 90, np.uint8)

    def poly(x0, y0, x1, y1, n=12):
        t = np.linspace(0, 1, n, endpoint=False)
        pts = np.concatenate([np.c_[x0 + (x1 - x0) * t, np.full(n, y0)], np.c_[np.full(n, x1), y0 + (y1 - y0) * t],
                              np.c_[x1 - (x1 - x0) * t, np.full(n, y1)], np.c_[np.full(n, x0), y1 - (y1 - y0) * t]])
        uv, _ = c.projectPoints(np.c_[pts, np.zeros(len(pts))], rvec, tvec, cam.K, cam.dist)
        uv = (uv.reshape(-1, 2) + 0.5) * ss - 0.5
        return np.round(uv * 16).astype(np.int32)

    s = square
    c.fillPoly(canvas, [poly(-2 * s, -2 * s, (cols + 1) * s, (rows + 1) * s)], 225, lineType=c.LINE_AA, shift=4)
    sq = [poly((i - 1) * s, (j - 1) * s, i * s, j * s)
          for i in range(cols + 1) for j in range(rows + 1) if (i + j) % 2 == 0]
    c.fillPoly(canvas, sq, 25, lineType=c.LINE_AA, shift=4)
    img = c.resize(canvas.astype(np.float32), (w, h), interpolation=c.INTER_AREA)
    if blur > 0:
        img = c.GaussianBlur(img, (0, 0), blur)
    img = img + noise * rng.standard_normal(img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def calibration_views(cam: TrueCamera, board, square: float, n: int, rng, margin: float = 12.0):
    """n board poses (rvec, tvec) spread over the image, tilted up to 40 deg, fully in view."""
    cols, rows = board
    w, h = cam.size
    outline = np.array([[-2 * square, -2 * square, 0], [(cols + 1) * square, -2 * square, 0],
                        [(cols + 1) * square, (rows + 1) * square, 0], [-2 * square, (rows + 1) * square, 0]])
    centre = np.array([(cols - 1) * square / 2, (rows - 1) * square / 2, 0])
    Kinv = np.linalg.inv(cam.K)
    grid = [(u, v) for v in (0.28, 0.5, 0.72) for u in (0.22, 0.5, 0.78)]
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n:
            raise RuntimeError("no board pose fits the image")
        gu, gv = grid[len(out) % len(grid)]
        u, v = (gu + rng.uniform(-0.08, 0.08)) * w, (gv + rng.uniform(-0.08, 0.08)) * h
        depth = rng.uniform(0.75, 1.1)
        pc = depth * (Kinv @ np.array([u, v, 1.0]))
        R = _rot("z", rng.uniform(-0.4, 0.4)) @ _rot("x", rng.uniform(-0.7, 0.7)) @ _rot("y", rng.uniform(-0.7, 0.7))
        t = pc - R @ centre
        pts_cam = outline @ R.T + t
        if (pts_cam[:, 2] < 0.3).any():
            continue
        uv = cam.project_cam(pts_cam)
        if (uv[:, 0] < margin).any() or (uv[:, 0] > w - margin).any() or (uv[:, 1] < margin).any() \
                or (uv[:, 1] > h - margin).any():
            continue
        out.append((cv2().Rodrigues(R)[0].ravel(), t))
    return out


# ---------------------------------------------------------------------- the plane
def plane_marks(cam: TrueCamera, rng, sigma_px: float = 0.3):
    """Marked points a user would click: a 4 x 3 grid over the pool (m), with their pixels
    (true projection plus ``sigma_px`` of marking error)."""
    xs, ys = np.linspace(-1.4, 1.4, 4), np.linspace(-0.9, 0.9, 3)
    world = np.array([(x, y) for y in ys for x in xs])
    px = cam.project(np.c_[world, np.zeros(len(world))]) + rng.normal(0.0, sigma_px, (len(world), 2))
    return px, world


def calibration_from_truth(cam: TrueCamera, rng, sigma_px: float = 0.3) -> Calibration:
    """The true intrinsics with a plane fitted to marked points (the intrinsics' own test is
    the chessboard calibration; this keeps the pose tests fast)."""
    cal = Calibration(cam.K.copy(), cam.dist.copy(), cam.size, 0.0, file="synthetic")
    px, world = plane_marks(cam, rng, sigma_px)
    cal.plane = fit_plane(cal, px, world, source="synthetic marks")
    return cal
