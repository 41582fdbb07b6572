"""LED blobs in a grey frame: background removal, threshold, components, sub-pixel centroids.

1. A white top-hat (the frame minus its morphological opening with a square of
   ``kernel`` px) removes everything broader than an LED: the pool floor, the
   gradient of the light and broad glare on the water.
2. A fixed threshold on the top-hat gives the candidate pixels, and their outer
   contours (``cv2.findContours``) the blobs, each filled to its own pixel mask.
3. Each blob's centroid is the intensity-weighted mean of its top-hat values
   above a floor, over its bounding box grown by 2 px (pixels of other blobs
   excluded): sub-pixel, and unbiased by the threshold's cut through the blur.
4. Its size is the radius of the flat-topped disc with the same volume and
   peak, ``sqrt(sum / (pi peak))``: continuous (not a pixel count), independent of
   the LED's brightness, and growing with the disc's true radius under blur.  Its
   elongation is the square root of the ratio of the eigenvalues of its
   intensity-weighted second moments.  A merged pair of LEDs is elongated; a
   single LED is round.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import cv2


@dataclass(frozen=True)
class DetectorSettings:
    threshold: float = 40.0         # grey levels above the top-hat background
    kernel: int = 15                # top-hat square (px), larger than any LED image
    min_area: int = 2               # px above threshold
    max_area: int = 600


@dataclass
class Blobs:
    """Detected blobs, arrays of one entry per blob."""

    uv: np.ndarray          # (N, 2) sub-pixel centroid (px)
    radius: np.ndarray      # (N,) equivalent flat-top radius sqrt(volume / (pi peak)) (px)
    elongation: np.ndarray  # (N,) >= 1
    peak: np.ndarray        # (N,) top-hat peak (grey levels)
    area: np.ndarray        # (N,) px above threshold

    def __len__(self) -> int:
        return len(self.uv)


def to_grey(frame) -> np.ndarray:
    if frame.ndim == 3:
        return cv2().cvtColor(frame, cv2().COLOR_BGR2GRAY)
    return frame


_KERNELS: dict[int, np.ndarray] = {}


def detect_blobs(frame, settings: DetectorSettings = DetectorSettings()) -> Blobs:
    c = cv2()
    grey = to_grey(frame)
    k = _KERNELS.get(settings.kernel)
    if k is None:
        k = _KERNELS[settings.kernel] = c.getStructuringElement(c.MORPH_RECT, (settings.kernel, settings.kernel))
    th = c.morphologyEx(grey, c.MORPH_TOPHAT, k)
    _, mask = c.threshold(th, settings.threshold, 255, c.THRESH_BINARY)
    contours, _ = c.findContours(mask, c.RETR_EXTERNAL, c.CHAIN_APPROX_SIMPLE)
    h, w = grey.shape
    floor = settings.threshold / 4
    out_uv, out_r, out_e, out_p, out_a = [], [], [], [], []
    for cnt in contours:
        x, y, bw, bh = c.boundingRect(cnt)
        if bw * bh < settings.min_area or bw * bh > 4 * settings.max_area:
            continue
        x0, y0, x1, y1 = max(0, x - 2), max(0, y - 2), min(w, x + bw + 2), min(h, y + bh + 2)
        own = np.zeros((y1 - y0, x1 - x0), np.uint8)
        c.drawContours(own, [cnt], -1, 255, -1, offset=(-x0, -y0))
        own = own > 0
        area = int((own & (mask[y0:y1, x0:x1] > 0)).sum())
        if area < settings.min_area or area > settings.max_area:
            continue
        others = (mask[y0:y1, x0:x1] > 0) & ~own          # pixels of another blob in the box
        val = th[y0:y1, x0:x1].astype(np.float64)
        wgt = np.where(others, 0.0, np.maximum(val - floor, 0.0))
        s = wgt.sum()
        if s <= 0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        cx, cy = (wgt * xx).sum() / s, (wgt * yy).sum() / s
        dx, dy = xx - cx, yy - cy
        cxx, cyy, cxy = (wgt * dx * dx).sum() / s, (wgt * dy * dy).sum() / s, (wgt * dx * dy).sum() / s
        tr, det = cxx + cyy, cxx * cyy - cxy * cxy
        disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
        l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 1e-9)
        peak = float(val[own].max())
        out_uv.append((cx, cy))
        out_r.append(math.sqrt(s / (math.pi * wgt.max())))
        out_e.append(math.sqrt(l1 / l2))
        out_p.append(peak)
        out_a.append(area)
    return Blobs(np.asarray(out_uv, dtype=np.float64).reshape(-1, 2), np.asarray(out_r), np.asarray(out_e),
                 np.asarray(out_p), np.asarray(out_a))


def naive_detect(frame, threshold: float = 100.0):
    """Baseline for the benchmark: a global threshold and ``cv2.moments`` of each contour (no
    background removal, centroid of the binary shape), as a first attempt would do."""
    c = cv2()
    grey = to_grey(frame)
    _, mask = c.threshold(grey, threshold, 255, c.THRESH_BINARY)
    contours, _ = c.findContours(mask, c.RETR_EXTERNAL, c.CHAIN_APPROX_NONE)
    out = []
    for cnt in contours:
        m = c.moments(cnt)
        a = c.contourArea(cnt)
        if m["m00"] > 0:
            out.append((m["m10"] / m["m00"], m["m01"] / m["m00"], max(a, len(cnt))))
        elif len(cnt):
            p = cnt.reshape(-1, 2).mean(axis=0)
            out.append((p[0], p[1], len(cnt)))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)
