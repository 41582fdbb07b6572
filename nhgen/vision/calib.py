"""Camera calibration: intrinsics and distortion from chessboard views, and the
floor or water plane as a homography (thesis Appendix A: "calibration with
lights or a calibration bar").

Camera model: OpenCV's pinhole camera with radial and tangential distortion
``(k1, k2, p1, p2[, k3])``.  The plane is the homography ``H`` from plane
coordinates ``(X, Y, 1)`` (m) to *undistorted, normalised* image coordinates, so
lens distortion is removed before the plane mapping.  With the intrinsics known,
``H = lam [r1 r2 t]`` holds the camera's rotation and position, which gives the
homography of a parallel plane at height ``h`` (an LED on a mast):
``H_h = H + lam h r3 e3^T``.

The calibration file is JSON: ``image_size``, ``camera_matrix``,
``dist_coeffs``, ``rms_px`` and the views, plus ``plane`` once
``nhgen camera plane`` has run.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ArgumentError, ModelError
from ..fileio import write_json
from . import CameraError, cv2

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
MIN_VIEWS = 6


@dataclass
class Plane:
    """Plane (X, Y, 1) in m -> undistorted normalised image coordinates (homogeneous)."""

    H: np.ndarray
    R: np.ndarray          # camera rotation, world -> camera (columns r1, r2, r3)
    t: np.ndarray          # world origin in the camera frame (m)
    lam: float             # H = lam [r1 r2 t] (least-squares fit)
    rms_m: float = math.nan
    max_m: float = math.nan
    rms_px: float = math.nan
    n_points: int = 0
    source: str = ""

    def at_height(self, h: float) -> np.ndarray:
        """Homography of the parallel plane h metres above this one."""
        Hh = self.H.copy()
        Hh[:, 2] += self.lam * h * self.R[:, 2]
        return Hh

    @property
    def camera_height(self) -> float:
        """Height of the camera centre above the plane (m)."""
        return float(-(self.R.T @ self.t)[2])

    def to_json(self) -> dict:
        return {"homography": self.H.tolist(), "rotation": self.R.tolist(), "translation": self.t.tolist(),
                "scale": self.lam, "rms_m": self.rms_m, "max_m": self.max_m, "rms_px": self.rms_px,
                "points": self.n_points, "source": self.source}


@dataclass
class Calibration:
    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]                   # (width, height) px
    rms_px: float = math.nan
    views_used: list[str] = field(default_factory=list)
    views_skipped: list[dict] = field(default_factory=list)
    board: dict = field(default_factory=dict)
    plane: Plane | None = None
    file: str = ""

    # ------------------------------------------------------------------ mapping
    def undistort(self, px) -> np.ndarray:
        """Pixel positions (N, 2) -> undistorted normalised coordinates (N, 2)."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        if len(pts) == 0:
            return np.zeros((0, 2))
        crit = (cv2().TERM_CRITERIA_COUNT | cv2().TERM_CRITERIA_EPS, 40, 1e-12)
        return cv2().undistortPointsIter(pts, self.K, self.dist, None, None, crit).reshape(-1, 2)

    def distort(self, xn) -> np.ndarray:
        """Undistorted normalised coordinates (N, 2) -> pixel positions (N, 2)."""
        xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
        if len(xn) == 0:
            return np.zeros((0, 2))
        obj = np.c_[xn, np.ones(len(xn))]
        out, _ = cv2().projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def require_plane(self) -> Plane:
        if self.plane is None:
            raise ModelError(self.file or "calibration", "plane",
                             "missing: run `nhgen camera plane` on this calibration first")
        return self.plane

    def to_plane(self, px, height: float = 0.0) -> np.ndarray:
        """Pixel positions (N, 2) -> plane coordinates (N, 2) in m, for points ``height`` above the plane."""
        xn = self.undistort(px)
        Hinv = np.linalg.inv(self.require_plane().at_height(height))
        q = np.c_[xn, np.ones(len(xn))] @ Hinv.T
        return q[:, :2] / q[:, 2:3]

    def to_image(self, xy, height: float = 0.0) -> np.ndarray:
        """Plane coordinates (N, 2) at ``height`` -> pixel positions (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        q = np.c_[xy, np.ones(len(xy))] @ self.require_plane().at_height(height).T
        return self.distort(q[:, :2] / q[:, 2:3])

    def metres_per_pixel(self, height: float = 0.0) -> float:
        """Ground sampling distance at the image centre (m/px)."""
        c = np.array([[self.size[0] / 2, self.size[1] / 2], [self.size[0] / 2 + 1, self.size[1] / 2],
                      [self.size[0] / 2, self.size[1] / 2 + 1]])
        p = self.to_plane(c, height)
        a, b = p[1] - p[0], p[2] - p[0]
        return float(math.sqrt(abs(a[0] * b[1] - a[1] * b[0])))

    # ------------------------------------------------------------------ file
    def to_json(self) -> dict:
        out = {"format": "nhgen-camera-calibration/1", "image_size": list(self.size),
               "camera_matrix": self.K.tolist(), "dist_coeffs": self.dist.ravel().tolist(),
               "rms_px": self.rms_px, "views_used": self.views_used, "views_skipped": self.views_skipped,
               "board": self.board}
        if self.plane is not None:
            out["plane"] = self.plane.to_json()
        return out

    def save(self, path, argument="--out") -> None:
        write_json(path, self.to_json(), argument)


def _matrix(value, file, key, shape) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelError(file, key, f"expected a {shape} array of numbers") from None
    if a.shape != shape or not np.isfinite(a).all():
        raise ModelError(file, key, f"expected a finite {'x'.join(map(str, shape))} array, got shape {a.shape}")
    return a


def load_calibration(path, argument="--calib") -> Calibration:
    """Read and validate a calibration file; every problem names the file and key."""
    p = Path(path)
    if not p.is_file():
        raise ArgumentError(argument, f"{p}: no such calibration file")
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ModelError(p, None, f"not a JSON calibration file: {exc}") from None
    if not isinstance(data, dict):
        raise ModelError(p, None, "expected a JSON object")
    for k in ("image_size", "camera_matrix", "dist_coeffs"):
        if k not in data:
            raise ModelError(p, k, "missing")
    size = data["image_size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise ModelError(p, "image_size", "expected [width, height] in pixels")
    K = _matrix(data["camera_matrix"], p, "camera_matrix", (3, 3))
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[1, 0] == K[2, 0] == K[2, 1] == 0):
        raise ModelError(p, "camera_matrix", "not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    dist = np.asarray(data["dist_coeffs"], dtype=np.float64).ravel() if isinstance(data["dist_coeffs"], list) else None
    if dist is None or len(dist) not in (4, 5, 8) or not np.isfinite(dist).all():
        raise ModelError(p, "dist_coeffs", "expected 4, 5 or 8 finite distortion coefficients")
    cal = Calibration(K, dist, (size[0], size[1]), float(data.get("rms_px", math.nan)),
                      list(data.get("views_used", [])), list(data.get("views_skipped", [])),
                      dict(data.get("board", {})), None, str(p))
    if "plane" in data:
        pl = data["plane"]
        if not isinstance(pl, dict):
            raise ModelError(p, "plane", "expected an object")
        for k in ("homography", "rotation", "translation", "scale"):
            if k not in pl:
                raise ModelError(p, f"plane.{k}", "missing")
        H = _matrix(pl["homography"], p, "plane.homography", (3, 3))
        R = _matrix(pl["rotation"], p, "plane.rotation", (3, 3))
        t = _matrix(pl["translation"], p, "plane.translation", (3,))
        if abs(np.linalg.det(R) - 1) > 1e-6 or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ModelError(p, "plane.rotation", "not a rotation matrix")
        lam = pl["scale"]
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not math.isfinite(lam) or lam == 0:
            raise ModelError(p, "plane.scale", "expected a finite nonzero number")
        cal.plane = Plane(H, R, t, float(lam), float(pl.get("rms_m", math.nan)), float(pl.get("max_m", math.nan)),
                          float(pl.get("rms_px", math.nan)), int(pl.get("points", 0)), str(pl.get("source", "")))
    return cal


# ---------------------------------------------------------------------- intrinsics
def parse_board(text: str) -> tuple[int, int]:
    """``COLSxROWS`` inner corners of the chessboard."""
    a, sep, b = str(text).lower().partition("x")
    if not sep or not a.isdigit() or not b.isdigit() or int(a) < 3 or int(b) < 3:
        raise ArgumentError("--board", f"{text!r}: expected COLSxROWS inner corners, each at least 3 (e.g. 9x6)")
    return int(a), int(b)


def board_points(board: tuple[int, int], square: float) -> np.ndarray:
    """The board's inner corners in its own frame (m), row by row as OpenCV orders them."""
    cols, rows = board
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64) * square
    return np.c_[g, np.zeros(len(g))]


def find_board(gray, board: tuple[int, int]):
    """Sub-pixel inner corners (N, 2) of a chessboard in a grey image, or None."""
    c = cv2()
    flags = c.CALIB_CB_ADAPTIVE_THRESH | c.CALIB_CB_NORMALIZE_IMAGE
    found, corners = c.findChessboardCorners(gray, board, flags=flags)
    if not found:
        return None
    crit = (c.TERM_CRITERIA_EPS | c.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = c.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
    return corners.reshape(-1, 2).astype(np.float64)


def calibrate_images(images_dir, board: tuple[int, int], square: float, max_rms: float = 0.5,
                     min_views: int = MIN_VIEWS, max_images: int = 200, log=print) -> Calibration:
    """Intrinsics and distortion (k1, k2, p1, p2; k3 fixed at 0) from chessboard views.

    Images without a found board are listed and skipped; fewer than ``min_views``
    usable views, or an RMS reprojection error above ``max_rms`` px, is an error."""
    c = cv2()
    d = Path(images_dir)
    if not d.is_dir():
        raise ArgumentError("--images", f"{d}: not a directory")
    if not (math.isfinite(square) and square > 0):
        raise ArgumentError("--square", f"{square!r}: must be a finite length in m, > 0")
    if not (math.isfinite(max_rms) and max_rms > 0):
        raise ArgumentError("--max-rms", f"{max_rms!r}: must be a finite number of pixels, > 0")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise ArgumentError("--images", f"{d}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))})")
    if len(files) > max_images:
        raise ArgumentError("--images", f"{d}: {len(files)} images, at most {max_images} are read")
    obj = board_points(board, square).astype(np.float32)
    used, skipped, img_pts, size = [], [], [], None
    for f in files:
        gray = c.imread(str(f), c.IMREAD_GRAYSCALE)
        if gray is None:
            skipped.append({"file": f.name, "reason": "unreadable"})
        elif size is not None and (gray.shape[1], gray.shape[0]) != size:
            skipped.append({"file": f.name, "reason": f"size {gray.shape[1]}x{gray.shape[0]}, not {size[0]}x{size[1]}"})
        else:
            size = (gray.shape[1], gray.shape[0])
            corners = find_board(gray, board)
            if corners is None:
                skipped.append({"file": f.name, "reason": f"no {board[0]}x{board[1]} board found"})
            else:
                used.append(f.name)
                img_pts.append(corners.astype(np.float32).reshape(-1, 1, 2))
    for s in skipped:
        log(f"skipped {s['file']}: {s['reason']}")
    if len(used) < min_views:
        raise ArgumentError("--images", f"{d}: the board was found in {len(used)} of {len(files)} images, "
                                        f"at least {min_views} views are needed")
    flags = c.CALIB_FIX_K3
    rms, K, dist, rvecs, tvecs = c.calibrateCamera([obj] * len(used), img_pts, size, None, None, flags=flags)
    per_view = []
    for ip, rv, tv in zip(img_pts, rvecs, tvecs):
        proj, _ = c.projectPoints(obj, rv, tv, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - ip.reshape(-1, 2)) ** 2, axis=1)))))
    cal = Calibration(K, dist.ravel()[:5], size, float(rms), used, skipped,
                      {"cols": board[0], "rows": board[1], "square_m": square,
                       "per_view_rms_px": dict(zip(used, per_view))})
    if not rms <= max_rms:
        raise CameraError(f"--images {d}: calibration refused: RMS reprojection error {rms:.3f} px is above "
                          f"--max-rms {max_rms:g} px (worst view {used[int(np.argmax(per_view))]}, "
                          f"{max(per_view):.3f} px)")
    return cal


# ---------------------------------------------------------------------- the plane
def fit_plane(cal: Calibration, px, world, source: str = "", max_px: float = 1.0) -> Plane:
    """The plane homography from marked image points and their plane coordinates (m).

    At least 4 points, not all on one line.  The RMS reprojection error above
    ``max_px`` pixels is an error."""
    c = cv2()
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    world = np.asarray(world, dtype=np.float64).reshape(-1, 2)
    if len(px) < 4 or len(px) != len(world):
        raise ArgumentError("--points", f"{len(px)} points: at least 4 marked points with plane coordinates needed")
    if not (np.isfinite(px).all() and np.isfinite(world).all()):
        raise ArgumentError("--points", "the points must be finite numbers")
    w0 = world - world.mean(axis=0)
    if np.linalg.svd(w0, compute_uv=False)[-1] < 1e-3 * max(1e-9, np.abs(w0).max()) * math.sqrt(len(w0)):
        raise ArgumentError("--points", "the plane points lie on one line: the plane is not determined")
    xn = cal.undistort(px)
    H, _ = c.findHomography(world, xn, 0)
    if H is None or not np.isfinite(H).all():
        raise ArgumentError("--points", "no homography fits these points")
    lam = (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1])) / 2
    M = H / lam
    if M[2, 2] < 0:          # the world origin lies in front of the camera: t_z > 0
        lam, M = -lam, -M
    r1, r2 = M[:, 0], M[:, 1]
    U, _, Vt = np.linalg.svd(np.c_[r1, r2, np.cross(r1, r2)])
    R = U @ Vt
    if R[2, 2] >= 0:       # the plane's z axis must point up, towards the camera
        raise ArgumentError("--points", "the plane coordinates are mirrored (x, y and up must be right-handed: "
                                        "check the sign of one axis)")
    plane = Plane(H, R, M[:, 2].copy(), float(lam), n_points=len(px), source=source)
    cal_tmp = Calibration(cal.K, cal.dist, cal.size, plane=plane)
    back = cal_tmp.to_plane(px)
    err_m = np.linalg.norm(back - world, axis=1)
    err_px = np.linalg.norm(cal_tmp.to_image(world) - px, axis=1)
    plane.rms_m = float(np.sqrt(np.mean(err_m ** 2)))
    plane.max_m = float(err_m.max())
    plane.rms_px = float(np.sqrt(np.mean(err_px ** 2)))
    if not plane.rms_px <= max_px:
        raise CameraError(f"--points: plane refused: RMS reprojection error {plane.rms_px:.3f} px is above "
                          f"--max-error {max_px:g} px (worst point {int(np.argmax(err_px))}, {err_px.max():.3f} px)")
    return plane


def read_points(path) -> tuple[np.ndarray, np.ndarray]:
    """Marked points: JSON ``[{"pixel": [u, v], "plane": [X, Y]}, ...]`` or CSV lines ``u,v,X,Y``."""
    p = Path(path)
    if not p.is_file():
        raise ArgumentError("--points", f"{p}: no such file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ArgumentError("--points", f"{p}: cannot read: {exc}") from None
    rows = []
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise ModelError(p, None, f"not JSON: {exc}") from None
        if not isinstance(data, list):
            raise ModelError(p, None, "expected a list of {\"pixel\": [u, v], \"plane\": [X, Y]}")
        for i, item in enumerate(data):
            try:
                rows.append([float(v) for v in (*item["pixel"], *item["plane"])])
            except (TypeError, KeyError, ValueError):
                raise ModelError(p, f"[{i}]", "expected {\"pixel\": [u, v], \"plane\": [X, Y]}") from None
            if len(rows[-1]) != 4:
                raise ModelError(p, f"[{i}]", "expected {\"pixel\": [u, v], \"plane\": [X, Y]}")
    else:
        for n, line in enumerate(text.splitlines(), 1):
            line = line.split("#")[0].strip()
            if not line or line.lower().startswith("u,"):
                continue
            try:
                vals = [float(v) for v in line.split(",")]
            except ValueError:
                vals = []
            if len(vals) != 4:
                raise ModelError(p, f"line {n}", f"expected u,v,X,Y, got {line!r}")
            rows.append(vals)
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    return a[:, :2], a[:, 2:]


def plane_from_board(cal: Calibration, gray, board: tuple[int, int], square: float, max_px: float = 1.0,
                     source: str = "") -> Plane:
    """The plane from a chessboard lying on it, in the board's frame: origin at the inner corner
    OpenCV lists first, x along its rows; seen from above a board's corners come mirrored, so
    the row order is reversed when needed to make x, y and up right-handed."""
    corners = find_board(gray, board)
    if corners is None:
        raise ArgumentError("--image", f"{source}: no {board[0]}x{board[1]} board found")
    world = board_points(board, square)[:, :2]
    try:
        return fit_plane(cal, corners, world, source=source, max_px=max_px)
    except ArgumentError as exc:
        if "mirrored" not in str(exc):
            raise
    flipped = corners.reshape(board[1], board[0], 2)[::-1].reshape(-1, 2)
    return fit_plane(cal, flipped, world, source=source, max_px=max_px)
