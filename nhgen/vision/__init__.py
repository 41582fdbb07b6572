"""Overhead-camera pose (thesis Appendix A): calibration, plane homography, LED
detection, multi-vehicle tracking, synthetic frames and the live host loop.

Modules:

* :mod:`.calib`  -- chessboard intrinsics and distortion (``cv2.calibrateCamera``),
  the floor or water plane as a homography, the calibration file;
* :mod:`.detect` -- LED blobs: top-hat, threshold, components, sub-pixel centroids;
* :mod:`.pose`   -- bow/stern pairing from the declared layout (``nhgen.model.leds``),
  pose, and identities across frames (``scipy.optimize.linear_sum_assignment``);
* :mod:`.synth`  -- synthetic frames from a pinhole camera with distortion
  (``cv2.projectPoints``), chessboard views, scenes with bad frames, video files;
* :mod:`.video`  -- video files and devices (``cv2.VideoCapture``/``VideoWriter``);
* :mod:`.loop`   -- ``nhgen run``: capture, pose, filter, the NXT link;
* :mod:`.cli`    -- the ``camera`` and ``run`` verbs.

OpenCV is an optional dependency (``pip install 'nhgen[camera]'``, the
``opencv-python-headless`` wheel); :func:`cv2` gives a one-line error without it.
"""
from __future__ import annotations

from ..errors import NhgenError


class CameraError(NhgenError):
    """A calibration, video or device problem the user can fix; one line, exit code 2."""


def cv2():
    """The OpenCV module, or a one-line error naming the extra to install."""
    try:
        import cv2 as _cv2
    except ImportError:
        raise CameraError("OpenCV is not installed: pip install 'nhgen[camera]' "
                          "(opencv-python-headless)") from None
    return _cv2
