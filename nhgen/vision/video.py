"""Video files and capture devices through ``cv2.VideoCapture`` / ``cv2.VideoWriter``.

Writers pick the codec from the suffix: ``.avi`` is Motion-JPEG through
OpenCV's own MJPEG writer (quality 95, always available in
opencv-python-headless), ``.mp4`` is MPEG-4 part 2 (``mp4v``) through FFmpeg.
A video is written to a temporary sibling and moved into place when it is
complete, so a failed run leaves no half-written file.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import ArgumentError
from ..fileio import check_writable
from . import CameraError, cv2

WRITERS = {".avi": "MJPG", ".mp4": "mp4v"}


class VideoSource:
    """Frames of a video file (timestamps from the file) or a device (monotonic clock)."""

    def __init__(self, video: str | None = None, device: int | None = None, realtime: bool = False,
                 size: tuple[int, int] | None = None):
        c = cv2()
        if (video is None) == (device is None):
            raise ArgumentError("--video", "give exactly one of --video FILE and --device N")
        self.realtime = realtime
        self.is_file = video is not None
        self._t0 = None
        self._last_t = 0.0
        if video is not None:
            p = Path(video)
            if not p.exists():
                raise ArgumentError("--video", f"{p}: no such file")
            if not p.is_file():
                raise ArgumentError("--video", f"{p}: not a file")
            if not os.access(p, os.R_OK):
                raise ArgumentError("--video", f"{p}: not readable")
            self.cap = c.VideoCapture(str(p))
            if not self.cap.isOpened():
                raise ArgumentError("--video", f"{p}: not a video file OpenCV can read")
            self.name = str(p)
        else:
            if isinstance(device, bool) or not isinstance(device, int) or device < 0:
                raise ArgumentError("--device", f"{device!r}: expected a device number >= 0")
            self.cap = c.VideoCapture(device)
            if not self.cap.isOpened():
                raise ArgumentError("--device", f"{device}: the capture device does not open")
            self.name = f"device {device}"
        self._first = self.cap.read()
        if not self._first[0] or self._first[1] is None:
            self.cap.release()
            arg = "--video" if self.is_file else "--device"
            raise ArgumentError(arg, f"{self.name}: no frame could be read (not a video, or empty)")
        self._first_t = self._stamp()
        fh, fw = self._first[1].shape[:2]
        self.size = (fw, fh)
        if size is not None and tuple(size) != self.size:
            self.cap.release()
            arg = "--video" if self.is_file else "--device"
            raise ArgumentError(arg, f"{self.name}: frames are {fw}x{fh}, the calibration is for "
                                     f"{size[0]}x{size[1]}")
        fps = self.cap.get(c.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else 20.0

    def _stamp(self) -> float:
        if self.is_file:
            return self.cap.get(cv2().CAP_PROP_POS_MSEC) / 1000.0
        return time.monotonic()

    def read(self):
        """``(frame, t)`` or ``None`` at the end."""
        if self._first is not None:
            ok, frame = self._first
            t = self._first_t
            self._first = None
        else:
            ok, frame = self.cap.read()
            t = self._stamp() if ok else None
        if not ok or frame is None:
            return None
        if self._t0 is None:
            self._t0 = time.monotonic() - t
        self._last_t = t
        return frame, t

    def wait(self) -> None:
        """With ``realtime``, a file plays at its own frame rate: sleep until the next frame is due."""
        if self.realtime and self.is_file and self._t0 is not None:
            due = self._t0 + self._last_t + 1.0 / self.fps
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def close(self) -> None:
        self.cap.release()


class VideoOut:
    """A video written atomically: frames go to a temporary sibling, ``finish()`` moves it in place."""

    def __init__(self, path, size: tuple[int, int], fps: float = 20.0, argument: str = "--annotate"):
        c = cv2()
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in WRITERS:
            raise ArgumentError(argument, f"{self.path}: use a .avi (MJPG) or .mp4 (mp4v) file name")
        check_writable(self.path, argument)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=suffix, dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        api = c.CAP_OPENCV_MJPEG if suffix == ".avi" else c.CAP_FFMPEG
        self.writer = c.VideoWriter(str(self.tmp), api, c.VideoWriter_fourcc(*WRITERS[suffix]), fps, size, True)
        if not self.writer.isOpened():
            self.tmp.unlink(missing_ok=True)
            raise CameraError(f"{argument} {self.path}: OpenCV cannot write {WRITERS[suffix]} video here")
        if suffix == ".avi":
            self.writer.set(c.VIDEOWRITER_PROP_QUALITY, 95)
        self.size = size
        self.frames = 0

    def write(self, frame) -> None:
        if frame.ndim == 2:
            frame = cv2().cvtColor(frame, cv2().COLOR_GRAY2BGR)
        self.writer.write(frame)
        self.frames += 1

    def finish(self) -> None:
        self.writer.release()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self.writer.release()
        self.tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.finish()
        else:
            self.abort()


STATUS_COLOURS = {"ok": (0, 200, 0), "missing": (0, 0, 255), "ambiguous": (0, 165, 255), "jump": (255, 0, 255),
                  "acquiring": (200, 200, 0)}


def annotate(frame, results, blobs=None, t: float | None = None) -> np.ndarray:
    """A colour copy of the frame with every blob (grey ring), each vehicle's LEDs and heading,
    and its id and status."""
    c = cv2()
    img = c.cvtColor(frame, c.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
    if blobs is not None:
        for (u, v), r in zip(blobs.uv, blobs.radius):
            c.circle(img, (int(round(u)), int(round(v))), int(r) + 4, (128, 128, 128), 1, c.LINE_AA)
    y = 16
    for res in results:
        col = STATUS_COLOURS.get(res.status, (255, 255, 255))
        label = f"{res.id}: {res.status}"
        if res.pose is not None:
            label += f" x={res.pose[0]:+.3f} y={res.pose[1]:+.3f} psi={np.degrees(res.pose[2]):+.1f} deg"
        if res.leds_px:
            b, s = res.leds_px["bow"], res.leds_px["stern"]
            c.line(img, (int(s[0]), int(s[1])), (int(b[0]), int(b[1])), col, 1, c.LINE_AA)
            for name, (u, v) in res.leds_px.items():
                c.circle(img, (int(round(u)), int(round(v))), 6 if name == "bow" else 4, col, 1, c.LINE_AA)
            c.putText(img, res.id, (int(b[0]) + 6, int(b[1]) - 6), c.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, c.LINE_AA)
        c.putText(img, label, (6, y), c.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, c.LINE_AA)
        y += 14
    if t is not None:
        c.putText(img, f"t = {t:.3f} s", (6, img.shape[0] - 8), c.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                  c.LINE_AA)
    return img
