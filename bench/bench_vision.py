"""Overhead-camera pose: accuracy, speed and bad frames, against a naive detector in the same run.

Synthetic 640x480 frames of the 2 m x 3 m pool (nhgen.vision.synth.pool_camera: 2.4 m
high, barrel distortion k1 = -0.28, about 4.6 mm per pixel), the USV's LEDs at random
poses, with blur, glare, glints and a distractor light, written to an MJPG AVI and read
back.  The calibration is the full pipeline: 14 rendered chessboard views through
cv2.calibrateCamera, then the plane from 12 marked points with 0.3 px marking error.

Conditions (each N frames):
  noise_1     sensor noise 1 grey level (sigma)
  noise_4     sensor noise 4 grey levels
  jitter_1px  each LED's image displaced by 1 px (sigma, per axis) + 2 grey levels
  occluded    one LED 25 % occluded + 2 grey levels

Baseline ("naive"): a global threshold (100) and cv2.moments of each contour, blobs of 2 to
200 px, the pair whose distance is closest to the bow-stern spacing with the larger blob as
the bow, mapped through the same calibration and plane (undistortion and LED height
included, so the comparison is of the detectors), and no rejection of doubtful frames.

Bad frames: each kind of nhgen.vision.synth.bad_frame, for the USV alone and for three
robots, after a clean frame; "wrong" = a pose off by more than 10 mm or 2 deg.

Prints one JSON object.  Usage: .venv/bin/python bench/bench_vision.py [--frames N] [--seed S]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nhgen.model.leds import load_leds
from nhgen.vision import cv2, synth
from nhgen.vision.calib import calibrate_images, fit_plane
from nhgen.vision.detect import detect_blobs, naive_detect
from nhgen.vision.pose import Tracker, wrap
from nhgen.vision.video import VideoOut, VideoSource

WRONG_M, WRONG_RAD = 0.01, math.radians(2.0)


def calibration(cam, rng, tmp: Path):
    d = tmp / "views"
    d.mkdir()
    board, square = (9, 6), 0.04
    for i, (rv, tv) in enumerate(synth.calibration_views(cam, board, square, 14, rng)):
        cv2().imwrite(str(d / f"v{i:02d}.png"), synth.render_chessboard(cam, board, square, rv, tv, rng))
    cal = calibrate_images(d, board, square, log=lambda m: None)
    px, world = synth.plane_marks(cam, rng)
    cal.plane = fit_plane(cal, px, world)
    return cal


def naive_pose(cal, layout, frame):
    """Threshold + moments, blobs of 2 to 200 px, the pair whose distance is closest to the
    bow-stern spacing, the larger one the bow; no rejection of doubtful frames."""
    b = naive_detect(frame)
    b = b[(b[:, 2] >= 2) & (b[:, 2] <= 200)]
    if len(b) < 2:
        return None
    pb = cal.to_plane(b[:, :2], layout.bow.z)
    ps = cal.to_plane(b[:, :2], layout.stern.z)
    best, pair = math.inf, None
    for i in range(len(b)):
        for j in range(len(b)):
            if i != j and b[i, 2] >= b[j, 2]:
                e = abs(math.dist(pb[i], ps[j]) - layout.spacing)
                if e < best:
                    best, pair = e, (i, j)
    return layout.pose_from(pb[pair[0]], ps[pair[1]]) if pair else None


def stats(errs):
    e = np.asarray(errs, dtype=float).reshape(-1, 2)
    if len(e) == 0:
        return {"n": 0}
    worst = int(np.argmax(e[:, 0] / 0.005 + np.degrees(e[:, 1])))
    return {"n": len(e), "rms_mm": 1000 * float(np.sqrt(np.mean(e[:, 0] ** 2))),
            "rms_deg": float(np.degrees(np.sqrt(np.mean(e[:, 1] ** 2)))),
            "max_mm": 1000 * float(e[:, 0].max()), "max_deg": float(np.degrees(e[:, 1].max())),
            "worst_frame": {"index": worst, "mm": 1000 * float(e[worst, 0]), "deg": float(np.degrees(e[worst, 1]))}}


def accuracy(cam, cal, layout, rng, n, tmp: Path, condition: str):
    noise, jitter, occl = {"noise_1": (1.0, 0.0, 0.0), "noise_4": (4.0, 0.0, 0.0),
                           "jitter_1px": (2.0, 1.0, 0.0), "occluded": (2.0, 0.0, 0.25)}[condition]
    truth = [synth.random_poses(rng, [layout])[0] for _ in range(n)]
    path = tmp / f"{condition}.avi"
    with VideoOut(path, cam.size, 20.0, "bench") as out:
        for p in truth:
            f = synth.clean_frame(rng, cam, [layout], [p], jitter_px=jitter, occlude=occl)
            out.write(synth.draw(cam, f, rng, noise=noise))
    src = VideoSource(str(path))
    ours, base, t_ours, t_base, t_read, ok = [], [], [], [], [], 0
    for p in truth:
        a = time.perf_counter()
        frame, t = src.read()
        grey = cv2().cvtColor(frame, cv2().COLOR_BGR2GRAY)
        b = time.perf_counter()
        r = Tracker(cal, [("usv", layout, p[:2])]).update(detect_blobs(grey), 0.0)[0]
        c = time.perf_counter()
        q = naive_pose(cal, layout, grey)
        d = time.perf_counter()
        t_read.append(b - a)
        t_ours.append(c - b)
        t_base.append(d - c)
        if r.pose is not None:
            ok += 1
            ours.append((math.dist(r.pose[:2], p[:2]), abs(wrap(r.pose[2] - p[2]))))
        if q is not None:
            base.append((math.dist(q[:2], p[:2]), abs(wrap(q[2] - p[2]))))
    src.close()
    right = [e for e in base if e[0] <= WRONG_M and e[1] <= WRONG_RAD]
    return {"ours": {**stats(ours), "pose_rate": ok / n},
            "naive": {**stats(base), "pose_rate": len(base) / n, "right_blobs": {**stats(right), "frames": len(right)}},
            "ms_per_frame": {"ours_median": 1000 * float(np.median(t_ours)),
                             "ours_p90": 1000 * float(np.percentile(t_ours, 90)),
                             "naive_median": 1000 * float(np.median(t_base)),
                             "decode_median": 1000 * float(np.median(t_read))}}


def bad_frames(cam, cal, layouts, rng, n):
    out = {}
    for kind in synth.BAD_KINDS:
        c = {"no_pose": 0, "right_pose": 0, "wrong_pose": 0, "others_ok": 0, "others": 0,
             "naive_wrong_pose": 0, "naive_no_pose": 0}
        for _ in range(n):
            poses = synth.random_poses(rng, layouts)
            tr = Tracker(cal, [(f"v{i}", lay, p[:2]) for i, (lay, p) in enumerate(zip(layouts, poses))])
            tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, layouts, poses), rng)), 0.0)
            img = synth.draw(cam, synth.bad_frame(kind, rng, cam, layouts, poses), rng)
            res = tr.update(detect_blobs(img), 0.05)
            for k, (r, p) in enumerate(zip(res, poses)):
                wrong = r.pose is not None and (math.dist(r.pose[:2], p[:2]) > WRONG_M
                                                 or abs(wrap(r.pose[2] - p[2])) > WRONG_RAD)
                if k == 0:
                    c["no_pose"] += r.pose is None
                    c["right_pose"] += r.pose is not None and not wrong
                else:
                    c["others"] += 1
                    c["others_ok"] += r.pose is not None and not wrong
                c["wrong_pose"] += wrong
            if len(layouts) == 1:
                q = naive_pose(cal, layouts[0], img)
                if q is None:
                    c["naive_no_pose"] += 1
                elif math.dist(q[:2], poses[0][:2]) > WRONG_M or abs(wrap(q[2] - poses[0][2])) > WRONG_RAD:
                    c["naive_wrong_pose"] += 1
        if len(layouts) > 1:
            del c["naive_wrong_pose"], c["naive_no_pose"]
        out[kind] = c
    return out


def clean_rejections(cam, cal, layouts, rng, n):
    rejected = 0
    for _ in range(n):
        poses = synth.random_poses(rng, layouts)
        tr = Tracker(cal, [(f"v{i}", lay, p[:2]) for i, (lay, p) in enumerate(zip(layouts, poses))])
        res = tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, layouts, poses), rng)), 0.0)
        rejected += sum(r.pose is None for r in res)
    return {"frames": n, "vehicles": n * len(layouts), "no_pose": rejected}


def identities(cam, cal, layout, rng, n):
    """Three robots on the coordination circle; an identity error is a pose nearer another
    robot's truth than the one its track started on."""
    truth = [synth.trajectory_poses(k / 20, 3) for k in range(n)]
    tr = Tracker(cal, [(f"r{i}", layout, None) for i in range(3)])
    owner: dict[int, int] = {}
    ok = errors = 0
    ms = []
    for k, p in enumerate(truth):
        img = synth.draw(cam, synth.clean_frame(rng, cam, [layout] * 3, p), rng)
        a = time.perf_counter()
        res = tr.update(detect_blobs(img), k / 20)
        ms.append(1000 * (time.perf_counter() - a))
        for j, r in enumerate(res):
            if r.pose is not None:
                ok += 1
                near = int(np.argmin([math.dist(r.pose[:2], q[:2]) for q in p]))
                errors += owner.setdefault(j, near) != near
    return {"frames": n, "poses": ok, "of": 3 * n, "identity_errors": errors,
            "ms_per_frame_median": float(np.median(ms))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--bad", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    cam = synth.pool_camera()
    usv, bot = load_leds("usv"), load_leds("diffdrive")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cal = calibration(cam, rng, tmp)
        out = {"setup": {"image": list(cam.size), "pool_m": [3.0, 2.0], "mm_per_px_centre": 1000 * cal.metres_per_pixel(),
                         "calibration_rms_px": cal.rms_px, "fx_error_percent": 100 * (cal.K[0, 0] / cam.K[0, 0] - 1),
                         "plane_rms_mm": 1000 * cal.plane.rms_m, "codec": "MJPG AVI, quality 95",
                         "wrong_pose": "off by more than 10 mm or 2 deg"}}
        out["accuracy_usv"] = {}
        for cond in ("noise_1", "noise_4", "jitter_1px", "occluded"):
            print(f"accuracy {cond} ...", file=sys.stderr, flush=True)
            out["accuracy_usv"][cond] = accuracy(cam, cal, usv, rng, args.frames, tmp, cond)
    print("bad frames ...", file=sys.stderr, flush=True)
    out["bad_frames"] = {"usv": bad_frames(cam, cal, [usv], rng, args.bad),
                         "three_robots": bad_frames(cam, cal, [bot] * 3, rng, args.bad)}
    out["clean_frames_rejected"] = {"usv": clean_rejections(cam, cal, [usv], rng, args.bad),
                                    "three_robots": clean_rejections(cam, cal, [bot] * 3, rng, args.bad)}
    print("identities ...", file=sys.stderr, flush=True)
    out["three_robots_tracking"] = identities(cam, cal, bot, rng, 200)
    a = out["accuracy_usv"]["noise_1"]["ms_per_frame"]
    out["speed_ratio_naive_over_ours"] = a["naive_median"] / a["ours_median"]
    out["bench_seconds"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
