"""The ``camera`` verbs (calibrate, plane, pose, synth) and ``run`` (the live loop)."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import ArgumentError
from ..fileio import atomic_write_bytes, atomic_write_text, check_writable, write_json


def _cv():
    from . import cv2
    return cv2()


def parse_vehicle(text: str):
    """``MODEL[:ID][@X,Y]``: a model name or file, an id (default the model name), a start position."""
    from ..model.leds import load_leds

    spec, _, start = str(text).partition("@")
    model, _, vid = spec.partition(":")
    if not model:
        raise ArgumentError("--vehicle", f"{text!r}: expected MODEL[:ID][@X,Y]")
    pos = None
    if start:
        try:
            pos = tuple(float(v) for v in start.split(","))
        except ValueError:
            pos = ()
        if len(pos) != 2 or not all(math.isfinite(v) for v in pos):
            raise ArgumentError("--vehicle", f"{text!r}: the start is X,Y in m, finite")
    layout = load_leds(model)
    return (vid or layout.model, layout, pos)


def _vehicles(items):
    if not items:
        raise ArgumentError("--vehicle", "at least one --vehicle MODEL[:ID][@X,Y] is needed")
    out = [parse_vehicle(v) for v in items]
    ids = [v[0] for v in out]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise ArgumentError("--vehicle", f"duplicate id {sorted(dup)[0]!r}: give each vehicle its own MODEL:ID")
    return out


def _positive(text, arg):
    try:
        v = float(text)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise ArgumentError(arg, f"{text!r}: must be a finite number > 0")
    return v


def _settings(args):
    from .detect import DetectorSettings
    th = _positive(args.threshold, "--threshold")
    if th >= 255:
        raise ArgumentError("--threshold", f"{th:g}: must be below 255 grey levels")
    return DetectorSettings(threshold=th)


def _source(args, cal, realtime=False):
    from .video import VideoSource
    return VideoSource(args.video, args.device, realtime=realtime, size=cal.size)


# ---------------------------------------------------------------------- calibrate / plane
def _calibrate(args) -> int:
    from .calib import calibrate_images, parse_board
    board = parse_board(args.board)
    check_writable(args.out, "--out")
    cal = calibrate_images(args.images, board, args.square, max_rms=args.max_rms, min_views=args.min_views,
                           log=lambda m: print(m, file=sys.stderr))
    cal.save(args.out)
    fx, fy, cx, cy = cal.K[0, 0], cal.K[1, 1], cal.K[0, 2], cal.K[1, 2]
    print(f"calibrated from {len(cal.views_used)} views ({len(cal.views_skipped)} skipped): RMS reprojection "
          f"error {cal.rms_px:.3f} px (bound {args.max_rms:g} px)")
    print(f"fx={fx:.2f} fy={fy:.2f} cx={cx:.2f} cy={cy:.2f} px, k1 k2 p1 p2 = "
          + " ".join(f"{d:+.5f}" for d in cal.dist[:4]))
    print(f"wrote {args.out}")
    return 0


def _plane(args) -> int:
    from .calib import fit_plane, load_calibration, parse_board, plane_from_board, read_points
    cal = load_calibration(args.calib)
    out = args.out or args.calib
    check_writable(out, "--out")
    img = _cv().imread(str(args.image), _cv().IMREAD_GRAYSCALE) if Path(args.image).is_file() else None
    if img is None:
        raise ArgumentError("--image", f"{args.image}: missing or not an image")
    if (img.shape[1], img.shape[0]) != cal.size:
        raise ArgumentError("--image", f"{args.image}: {img.shape[1]}x{img.shape[0]}, the calibration is for "
                                       f"{cal.size[0]}x{cal.size[1]}")
    if (args.points is None) == (args.board is None):
        raise ArgumentError("--points", "give exactly one of --points FILE and --board COLSxROWS --square M")
    if args.points:
        px, world = read_points(args.points)
        cal.plane = fit_plane(cal, px, world, source=f"points {args.points}", max_px=args.max_error)
    else:
        if args.square is None:
            raise ArgumentError("--square", "needed with --board")
        cal.plane = plane_from_board(cal, img, parse_board(args.board), _positive(args.square, "--square"),
                                     max_px=args.max_error, source=f"board in {args.image}")
    cal.save(out)
    p = cal.plane
    print(f"plane from {p.n_points} points: RMS error {1000 * p.rms_m:.2f} mm on the plane (worst "
          f"{1000 * p.max_m:.2f} mm), {p.rms_px:.3f} px in the image (bound {args.max_error:g} px); camera "
          f"{p.camera_height:.3f} m above the plane, {1000 * cal.metres_per_pixel():.2f} mm per pixel at the centre")
    print(f"wrote {out}")
    return 0


# ---------------------------------------------------------------------- pose
def _pose(args) -> int:
    from .calib import load_calibration
    from .detect import detect_blobs
    from .pose import Tracker
    from .video import VideoOut, annotate

    vehicles = _vehicles(args.vehicle)
    settings = _settings(args)
    cal = load_calibration(args.calib)
    cal.require_plane()
    if args.max_frames < 1:
        raise ArgumentError("--max-frames", f"{args.max_frames}: must be at least 1")
    check_writable(args.json, "--json")
    tracker = Tracker(cal, vehicles)
    src = _source(args, cal)
    out = VideoOut(args.annotate, src.size, src.fps) if args.annotate else None
    lines, ms, counts = [], [], {}
    t_start = time.monotonic()
    try:
        k = 0
        while k < args.max_frames:
            if args.duration and time.monotonic() - t_start >= args.duration:
                break
            item = src.read()
            if item is None:
                break
            frame, t = item
            a = time.perf_counter()
            blobs = detect_blobs(frame, settings)
            res = tracker.update(blobs, t)
            ms.append(1000 * (time.perf_counter() - a))
            lines.append(json.dumps({"frame": k, "t": round(t, 6), "vehicles": [r.to_json() for r in res]},
                                    sort_keys=True, allow_nan=False))
            for r in res:
                counts.setdefault(r.id, {}).setdefault(r.status, 0)
                counts[r.id][r.status] += 1
            if out is not None:
                out.write(annotate(frame, res, blobs, t))
            k += 1
            if k % 200 == 0 and not args.quiet:
                print(f"  {k} frames", file=sys.stderr, flush=True)
    except KeyboardInterrupt:           # Ctrl-C ends a device run; what was measured is kept
        print(f"interrupted after {len(lines)} frames", file=sys.stderr)
    except BaseException:
        if out is not None:
            out.abort()
        raise
    finally:
        src.close()
    if out is not None:
        out.finish()
    atomic_write_text(args.json, "".join(line + "\n" for line in lines), "--json")
    print(f"{len(lines)} frames from {src.name}: pose and tracking {np.median(ms) if ms else math.nan:.2f} ms "
          "per frame (median)")
    for vid, c in counts.items():
        print(f"  {vid}: " + ", ".join(f"{s} {n}" for s, n in sorted(c.items())))
    print(f"wrote {args.json}" + (f" and {args.annotate}" if out is not None else ""))
    return 0


# ---------------------------------------------------------------------- synth
def _synth(args) -> int:
    """A synthetic data set through the real file formats: chessboard views, a plane image and its
    marked points, a video of vehicles with bad frames, and the truth."""
    from ..model.leds import load_leds
    from .synth import (BAD_KINDS, bad_frame, calibration_views, clean_frame, draw, plane_marks, pool_camera,
                        render_chessboard, trajectory_poses)
    from .video import VideoOut

    if not 1 <= args.frames <= 20000:
        raise ArgumentError("--frames", f"{args.frames}: must be between 1 and 20000")
    if args.bad_every < 0:
        raise ArgumentError("--bad-every", f"{args.bad_every}: must be >= 0")
    c = _cv()
    out = Path(args.out)
    check_writable(out / "truth.jsonl", "--out")
    rng = np.random.default_rng(args.seed)
    cam = pool_camera()
    layouts = [load_leds(args.vehicle)] * args.count
    board, square = (9, 6), 0.04
    imgs = {}
    for i, (rv, tv) in enumerate(calibration_views(cam, board, square, args.views, rng)):
        imgs[f"calib/view{i:02d}.png"] = render_chessboard(cam, board, square, rv, tv, rng)
    imgs["calib/blank.png"] = np.full((cam.size[1], cam.size[0]), 90, np.uint8)     # no board: listed, skipped
    px, world = plane_marks(cam, rng)
    marks = "u,v,X,Y\n" + "".join(f"{a:.3f},{b:.3f},{x:.4f},{y:.4f}\n" for (a, b), (x, y) in zip(px, world))
    imgs["plane.png"] = draw(cam, clean_frame(rng, cam, layouts, trajectory_poses(0.0, args.count)), rng)
    for rel, img in imgs.items():
        p = out / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        _, buf = c.imencode(".png", img)
        atomic_write_bytes(p, buf.tobytes(), "--out")
    atomic_write_text(out / "marks.csv", marks, "--out")
    fps = 20.0
    truth = []
    with VideoOut(out / "scene.avi", cam.size, fps, "--out") as vid:
        for k in range(args.frames):
            poses = trajectory_poses(k / fps, args.count)
            if args.bad_every and k % args.bad_every == args.bad_every - 1:
                kind = BAD_KINDS[(k // args.bad_every) % len(BAD_KINDS)]
                f = bad_frame(kind, rng, cam, layouts, poses)
            else:
                f = clean_frame(rng, cam, layouts, poses)
            vid.write(draw(cam, f, rng))
            truth.append(json.dumps({"frame": k, "t": k / fps, "kind": f.kind, "no_pose": sorted(f.no_pose),
                                     "poses": [list(p) for p in poses]}))
    atomic_write_text(out / "truth.jsonl", "".join(t + "\n" for t in truth), "--out")
    write_json(out / "camera.json", {"camera_matrix": cam.K.tolist(), "dist_coeffs": cam.dist.tolist(),
                                     "rvec": cam.rvec.tolist(), "tvec": cam.tvec.tolist(),
                                     "image_size": list(cam.size)}, "--out")
    print(f"wrote {out}: calib/ ({args.views} chessboard views and a blank image), plane.png, marks.csv, "
          f"scene.avi ({args.frames} frames, {args.count} x {layouts[0].model}), truth.jsonl, camera.json (the "
          "true camera)")
    return 0


# ---------------------------------------------------------------------- run
def _run(args) -> int:
    from ..nxt.link import Link, load_manifest
    from .calib import load_calibration
    from .loop import check_setpoint, run_loop
    from .pose import Tracker

    vehicles = _vehicles(args.vehicle or ["usv"])
    if len(vehicles) != 1:
        raise ArgumentError("--vehicle", "nhgen run drives one vehicle over one link")
    settings = _settings(args)
    setpoint = check_setpoint(args.setpoint)
    pose_timeout = _positive(args.pose_timeout, "--pose-timeout")
    duration = _positive(args.duration, "--duration")
    if not (math.isfinite(args.tau) and args.tau >= 0):
        raise ArgumentError("--tau", f"{args.tau!r}: must be a finite number of seconds >= 0")
    if args.json:
        check_writable(args.json, "--json")
    manifest = load_manifest(args.manifest or args.app)
    if not any(m["name"] == "pose" for m in manifest["modes"]):
        raise ArgumentError("--app", f"app {manifest['app']!r} has no pose mode (modes: "
                                     + ", ".join(m["name"] for m in manifest["modes"]) + ")")
    cal = load_calibration(args.calib)
    cal.require_plane()
    tracker = Tracker(cal, vehicles)
    src = _source(args, cal, realtime=True)
    link = Link(args.port, manifest)
    link.open()
    last = [time.monotonic()]

    def progress(frame, res, entry):
        now = time.monotonic()
        if now - last[0] >= 2.0 and not args.quiet:
            last[0] = now
            pose = (f"x={entry['x']:+.3f} y={entry['y']:+.3f} psi={entry['psi']:+.3f}"
                    if entry["status"] == "ok" else "no pose")
            print(f"  t={entry['loop_t']:7.2f} s {entry['status']:9s} {pose}"
                  + (" (stopped)" if entry["stopped"] else ""), file=sys.stderr, flush=True)

    try:
        rep = run_loop(src, tracker, vehicles[0][0], link, setpoint, pose_timeout=pose_timeout,
                       tau=args.tau, duration=duration, settings=settings, on_frame=progress)
    finally:
        link.close()
        src.close()
    s = rep.summary()
    print(f"{s['frames']} frames, {s['poses']} poses, {s['commands']} pose commands, {s['stops']} stops "
          f"({rep.ended}); telemetry frames {len(link.telemetry)}, gaps {link.gaps}, reconnects {rep.reconnects}")
    for stage, v in s["latency"].items():
        print(f"  {stage:8s} median {v['median_ms']:.2f} ms, p95 {v['p95_ms']:.2f} ms, max {v['max_ms']:.2f} ms")
    if args.json:
        write_json(args.json, {"summary": s, "frames": rep.log, "filter": "pose as measured; velocities by "
                               f"backward differences and a first-order low-pass, tau {args.tau:g} s"})
        print(f"wrote {args.json}")
    return 0


# ---------------------------------------------------------------------- registration
def _add_source(p):
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--video", metavar="FILE", help="a video file")
    g.add_argument("--device", type=int, metavar="N", help="a capture device number (/dev/videoN)")
    p.add_argument("--threshold", default=40.0, metavar="GREY",
                   help="LED threshold above the top-hat background, grey levels (default 40)")


def register(subparsers) -> None:
    cam = subparsers.add_parser("camera", help="overhead-camera calibration and LED pose (OpenCV)")
    sub = cam.add_subparsers(dest="camera_verb", metavar="ACTION", parser_class=type(cam))
    sub.required = True

    p = sub.add_parser("calibrate", help="intrinsics and distortion from chessboard images")
    p.add_argument("--images", required=True, metavar="DIR", help="folder of chessboard images")
    p.add_argument("--board", required=True, metavar="COLSxROWS", help="inner corners, e.g. 9x6")
    p.add_argument("--square", required=True, type=float, metavar="M", help="square size in m")
    p.add_argument("--out", required=True, metavar="FILE", help="calibration file (JSON)")
    p.add_argument("--max-rms", type=float, default=0.5, metavar="PX",
                   help="refuse a calibration whose RMS reprojection error is above this (default 0.5 px)")
    p.add_argument("--min-views", type=int, default=6, metavar="N", help="views with a found board needed (6)")
    p.set_defaults(func=_calibrate)

    p = sub.add_parser("plane", help="the floor or water plane: a homography from marked points or a board")
    p.add_argument("--image", required=True, metavar="FILE", help="an image of the plane from the camera")
    p.add_argument("--points", metavar="FILE", help="marked points: CSV u,v,X,Y or JSON [{pixel, plane}]")
    p.add_argument("--board", metavar="COLSxROWS", help="a chessboard lying on the plane (its frame is the plane's)")
    p.add_argument("--square", metavar="M", help="square size of --board in m")
    p.add_argument("--calib", required=True, metavar="FILE", help="calibration file from `camera calibrate`")
    p.add_argument("--out", metavar="FILE", help="where to write (default: update --calib)")
    p.add_argument("--max-error", type=float, default=1.0, metavar="PX",
                   help="refuse a plane whose RMS reprojection error is above this (default 1 px)")
    p.set_defaults(func=_plane)

    p = sub.add_parser("pose", help="each vehicle's pose and status, per frame, as JSON lines")
    p.add_argument("--calib", required=True, metavar="FILE", help="calibration file with a plane")
    _add_source(p)
    p.add_argument("--vehicle", action="append", metavar="MODEL[:ID][@X,Y]",
                   help="a tracked vehicle (repeat for several): model with [camera.leds], id, start position")
    p.add_argument("--json", required=True, metavar="FILE", help="output, one JSON object per frame")
    p.add_argument("--annotate", metavar="FILE", help="video of the detections (.mp4 or .avi)")
    p.add_argument("--max-frames", type=int, default=100000, metavar="N", help="stop after N frames (100000)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (devices)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_pose)

    p = sub.add_parser("synth", help="a synthetic data set: chessboard views, plane marks, a video and its truth")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--vehicle", default="usv", metavar="MODEL", help="model with [camera.leds] (default usv)")
    p.add_argument("--count", type=int, default=1, choices=(1, 2, 3), help="number of vehicles (default 1)")
    p.add_argument("--frames", type=int, default=200, metavar="N", help="video frames at 20 Hz (default 200)")
    p.add_argument("--views", type=int, default=14, metavar="N", help="chessboard views (default 14)")
    p.add_argument("--bad-every", type=int, default=10, metavar="N",
                   help="every Nth frame is a bad frame: missing, merged, reflection, distractor (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_synth)

    p = subparsers.add_parser("run", help="live loop: camera -> pose -> filter -> NXT app in pose mode")
    p.add_argument("--calib", required=True, metavar="FILE", help="calibration file with a plane")
    _add_source(p)
    p.add_argument("--vehicle", action="append", metavar="MODEL[:ID][@X,Y]", help="the vehicle (default usv)")
    p.add_argument("--port", required=True, metavar="URL", help="pyserial URL of the NXT link (/dev/rfcomm0)")
    p.add_argument("--app", default="usv", help="app with a pose mode (default usv)")
    p.add_argument("--manifest", default=None, help="nhgen_app.json of a deployed app (overrides --app)")
    p.add_argument("--setpoint", required=True, metavar="XS,YS,PSIS", help="setpoint (m, m, rad)")
    p.add_argument("--pose-timeout", default=0.2, metavar="S", help="STOP after S s without a pose (default 0.2)")
    p.add_argument("--tau", type=float, default=0.05, metavar="S", help="velocity low-pass time constant (0.05 s)")
    p.add_argument("--duration", default=60.0, metavar="S", help="stop after S seconds (default 60)")
    p.add_argument("--json", metavar="FILE", help="per-frame log and the latency summary")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_run, vehicle=None)
