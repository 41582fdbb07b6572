"""Overhead-camera pose (nhgen.vision, docs/camera.md): the LED layout loader, chessboard
calibration against the intrinsics that rendered the views, the plane homography against
the true projection, LED pose through real video files, every kind of bad frame, several
vehicles with identities, continuity, the marker layout, and one-line errors."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from conftest import require_tool
from nhgen.cli import main
from nhgen.errors import ArgumentError, ModelError
from nhgen.model.leds import load_leds
from nhgen.model.load import load_model
from nhgen.vision import CameraError, cv2
from nhgen.vision import synth
from nhgen.vision.calib import (Calibration, calibrate_images, fit_plane, load_calibration,
                                plane_from_board)
from nhgen.vision.detect import detect_blobs
from nhgen.vision.pose import Tracker, wrap
from nhgen.vision.video import VideoOut, VideoSource

ROOT = Path(__file__).resolve().parent.parent
BOARD, SQUARE = (9, 6), 0.04
WRONG_M, WRONG_RAD = 0.01, math.radians(2.0)     # a pose off by more than this is a wrong pose


@pytest.fixture(autouse=True, scope="module")
def _opencv():
    """OpenCV (the camera extra) is needed; with CI=true its absence fails instead of skipping."""
    require_tool("py:cv2")


def _err(res, truth):
    return math.dist(res.pose[:2], truth[:2]), abs(wrap(res.pose[2] - truth[2]))


def _one_line_error(capsys, argv, *needles):
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "\n" not in err and err.startswith("nhgen: error:") and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def _layout_file(tmp_path, leds: str) -> Path:
    text = (ROOT / "models" / "diffdrive.toml").read_text()
    text = re.sub(r"\[camera\.leds\].*", "[camera.leds]\n" + leds, text, flags=re.S)
    p = tmp_path / "bot.toml"
    p.write_text(text)
    return p


# ---------------------------------------------------------------------- the layout
def test_layouts_load_and_pose_inverts_the_led_positions():
    """pose_from(world_leds(pose)) is the pose, for the declared layouts and a marker layout."""
    rng = np.random.default_rng(0)
    for name in ("usv", "diffdrive"):
        lay = load_leds(name)
        load_model(name)                                  # the model loader lets [camera] through
        assert lay.by_size and lay.spacing > 0.1
        for _ in range(20):
            pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi))
            w = lay.world_leds(pose)
            got = lay.pose_from(w["bow"][:2], w["stern"][:2])
            assert np.allclose(got[:2], pose[:2], atol=1e-12) and abs(wrap(got[2] - pose[2])) < 1e-12


@pytest.mark.parametrize("leds, key, words", [
    ("bow = { x = 0.06, y = 0.0, radius = 0.01 }\nstern = { x = -0.06, y = 0.0, radius = 0.01 }\n",
     "camera.leds", "cannot be told apart"),
    ("bow = { x = 0.06, y = 0.0, radius = 0.01 }\nstern = { x = -0.06, y = 0.0, radius = 0.01 }\n"
     "marker = { x = 0.0, y = 0.01, radius = 0.01 }\n", "camera.leds.marker", "cannot tell bow from stern"),
    ("bow = { x = 0.06, y = 0.0, radius = 0.01 }\nstern = { x = -0.06, y = 0.0, radius = 0.01 }\n"
     "marker = { x = -0.06, y = 0.12, radius = 0.01 }\n", "camera.leds.marker", "would pair as bow and stern"),
    ("bow = { x = 0.06, y = 0.0 }\nstern = { x = -0.06, y = 0.0, radius = 0.006 }\n",
     "camera.leds.bow.radius", "missing"),
    ("bow = { x = 0.06, y = 0.0, radius = 0.012 }\nstern = { x = -0.06, y = 0.0, radius = 0.006 }\ncolour = 1\n",
     "camera.leds.colour", "unknown key"),
])
def test_bad_layouts_are_one_line_errors_naming_file_and_key(tmp_path, capsys, leds, key, words):
    p = _layout_file(tmp_path, leds)
    with pytest.raises(ModelError) as exc:
        load_leds(p)
    assert exc.value.key == key and words in str(exc.value)
    _one_line_error(capsys, ["camera", "pose", "--calib", str(p), "--video", str(p), "--vehicle", str(p),
                             "--json", str(tmp_path / "o.jsonl")], str(p), key)
    assert not (tmp_path / "o.jsonl").exists()


# ---------------------------------------------------------------------- calibration
@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """14 rendered chessboard views, a blank image and a corrupt file."""
    d = tmp_path_factory.mktemp("calib")
    cam = synth.pool_camera()
    rng = np.random.default_rng(1)
    for i, (rv, tv) in enumerate(synth.calibration_views(cam, BOARD, SQUARE, 14, rng)):
        cv2().imwrite(str(d / f"v{i:02d}.png"), synth.render_chessboard(cam, BOARD, SQUARE, rv, tv, rng))
    cv2().imwrite(str(d / "blank.png"), np.full((480, 640), 90, np.uint8))
    (d / "junk.png").write_bytes(b"not an image")
    return d, cam


@pytest.fixture(scope="module")
def chess_cal(views):
    d, cam = views
    return calibrate_images(d, BOARD, SQUARE, log=lambda m: None), cam


def test_calibration_recovers_the_rendering_intrinsics(chess_cal):
    """cv2.calibrateCamera on rendered views gives back the camera that rendered them:
    focal lengths within 0.5 %, principal point within 2 px, k1 within 0.01; the boardless
    and unreadable images are listed and skipped."""
    cal, cam = chess_cal
    assert cal.rms_px < 0.2
    assert abs(cal.K[0, 0] / cam.K[0, 0] - 1) < 0.005 and abs(cal.K[1, 1] / cam.K[1, 1] - 1) < 0.005
    assert np.abs(cal.K[:2, 2] - cam.K[:2, 2]).max() < 2.0
    assert abs(cal.dist[0] - cam.dist[0]) < 0.01
    assert {s["file"]: s["reason"] for s in cal.views_skipped} == {"blank.png": "no 9x6 board found",
                                                                 "junk.png": "unreadable"}
    assert len(cal.views_used) == 14


def test_calibration_refusals(views, tmp_path, capsys):
    d, _ = views
    with pytest.raises(CameraError, match="above --max-rms"):
        calibrate_images(d, BOARD, SQUARE, max_rms=0.01, log=lambda m: None)
    few = tmp_path / "few"
    few.mkdir()
    for f in sorted(d.glob("v0[0-2].png")):
        (few / f.name).write_bytes(f.read_bytes())
    out = tmp_path / "c.json"
    _one_line_error(capsys, ["camera", "calibrate", "--images", str(few), "--board", "9x6", "--square", "0.04",
                             "--out", str(out)], "--images", "found in 3 of 3 images, at least 6")
    _one_line_error(capsys, ["camera", "calibrate", "--images", str(few), "--board", "9by6", "--square", "0.04",
                             "--out", str(out)], "--board")
    assert not out.exists()


def test_plane_from_marks_and_from_a_board_match_the_true_projection(chess_cal):
    """With the chessboard calibration, the plane from 12 marked points (0.3 px marking
    error) and the plane from a board lying on the water map the true image of pool points
    back within 3 mm; for an LED 6 cm above the water the height-corrected plane does too,
    where the water plane would be off by centimetres at the pool's edge."""
    cal, cam = chess_cal
    rng = np.random.default_rng(2)
    grid = np.array([(x, y) for x in np.linspace(-1.4, 1.4, 8) for y in np.linspace(-0.9, 0.9, 6)])
    px, world = synth.plane_marks(cam, rng)
    marks = Calibration(cal.K, cal.dist, cal.size, plane=fit_plane(cal, px, world))
    # a 9x6 board of 0.1 m squares lying on the water, rotated 0.3 rad, seen by the pool camera
    R_cam = cv2().Rodrigues(cam.rvec)[0]
    c, s = math.cos(0.3), math.sin(0.3)
    R_b, t_b = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.array([-0.35, -0.3, 0.0])
    img = synth.render_chessboard(cam, BOARD, 0.1, cv2().Rodrigues(R_cam @ R_b)[0], R_cam @ t_b + cam.tvec, rng)
    board = Calibration(cal.K, cal.dist, cal.size, plane=plane_from_board(cal, img, BOARD, 0.1))
    assert board.plane.R[2, 2] < 0                            # the board's frame has z up, to the camera

    def residual(got, ref):
        """Distance after the best proper rigid motion of the plane (Procrustes, no reflection):
        the board's frame is its own, the marks' frame is the pool's (motion checked separately)."""
        a, b = got - got.mean(axis=0), ref - ref.mean(axis=0)
        u, _, vt = np.linalg.svd(a.T @ b)
        r = u @ np.diag([1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
        return np.linalg.norm(a @ r - b, axis=1)

    for name, got in (("marks", marks), ("board", board)):
        for h in (0.0, 0.06):
            mapped = got.to_plane(cam.project(np.c_[grid, np.full(len(grid), h)]), h)
            e = np.linalg.norm(mapped - grid, axis=1) if name == "marks" else residual(mapped, grid)
            assert e.max() < 0.003, (name, h, e.max())
        e0 = residual(got.to_plane(cam.project(np.c_[grid, np.full(len(grid), 0.06)]), 0.0), grid)
        assert e0.max() > 0.01, (name, e0.max())       # ignoring the LED height would be wrong
    # the board frame: the board's own corners (first one at the origin, x along its rows)
    R_frame = board.plane.R.T @ R_cam @ R_b
    assert abs(abs(R_frame[2, 2]) - 1) < 1e-3


def test_plane_bad_points(chess_cal, tmp_path):
    cal, cam = chess_cal
    line = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.5, 0.0], [-1.0, 0.0]])
    with pytest.raises(ArgumentError, match="one line"):
        fit_plane(cal, cam.project(np.c_[line, np.zeros(5)]), line)
    px, world = synth.plane_marks(cam, np.random.default_rng(3))
    px[0] += 25.0                                               # one badly marked point
    with pytest.raises(CameraError, match="plane refused"):
        fit_plane(cal, px, world)


# ---------------------------------------------------------------------- pose through video files
@pytest.fixture(scope="module")
def setup():
    cam = synth.pool_camera()
    cal = synth.calibration_from_truth(cam, np.random.default_rng(4))
    return cam, cal, load_leds("usv"), load_leds("diffdrive")


def _video_roundtrip(tmp_path, frames, name="v.avi"):
    path = tmp_path / name
    with VideoOut(path, (640, 480), 20.0) as out:
        for f in frames:
            out.write(f)
    src = VideoSource(str(path))
    got = []
    while (item := src.read()) is not None:
        got.append(item)
    src.close()
    return got


def test_usv_pose_through_a_video_file_within_3mm_and_03deg(setup, tmp_path):
    """A boat on a figure of eight with glare, glints and a distractor, written as MJPG AVI and
    read back: every frame gives the pose, within 3 mm and 0.3 deg of the truth."""
    cam, cal, usv, _ = setup
    rng = np.random.default_rng(5)
    truth = [synth.trajectory_poses(k / 20, 1) for k in range(30)]
    frames = [synth.draw(cam, synth.clean_frame(rng, cam, [usv], p), rng) for p in truth]
    got = _video_roundtrip(tmp_path, frames)
    assert len(got) == 30 and [round(t, 3) for _, t in got] == [round(k / 20, 3) for k in range(30)]
    tr = Tracker(cal, [("usv", usv, None)])
    errs = []
    for (frame, t), p in zip(got, truth):
        r = tr.update(detect_blobs(frame), t)[0]
        assert r.status == "ok", (t, r.status)
        errs.append(_err(r, p[0]))
    e = np.array(errs)
    assert e[:, 0].max() < 0.003 and math.degrees(e[:, 1].max()) < 0.3, e.max(axis=0)


@pytest.mark.parametrize("kind", synth.BAD_KINDS)
def test_bad_frames_give_no_pose_never_a_wrong_one(setup, kind):
    """For the USV alone and for three robots: after a clean frame, a bad frame of each kind on
    vehicle 0.  Never a wrong pose for any vehicle; no pose for vehicle 0 in at least 9 of 10
    frames, and a pose it does give must be right;
    the other robots keep their poses."""
    cam, cal, usv, bot = setup
    rng = np.random.default_rng(100 + synth.BAD_KINDS.index(kind))
    for layouts in ([usv], [bot, bot, bot]):
        n, no_pose, others_ok, others = 10, 0, 0, 0
        for _ in range(n):
            poses = synth.random_poses(rng, layouts)
            tr = Tracker(cal, [(f"v{i}", lay, p[:2]) for i, (lay, p) in enumerate(zip(layouts, poses))])
            first = tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, layouts, poses), rng)), 0.0)
            assert all(r.status == "ok" for r in first)
            res = tr.update(detect_blobs(synth.draw(cam, synth.bad_frame(kind, rng, cam, layouts, poses), rng)), 0.05)
            for r, p in zip(res, poses):
                if r.pose is not None:
                    e = _err(r, p)
                    assert e[0] < WRONG_M and e[1] < WRONG_RAD, (kind, r, p)
            no_pose += res[0].pose is None
            others += len(res) - 1
            others_ok += sum(r.status == "ok" for r in res[1:])
        assert no_pose >= n - 1, (kind, layouts[0].model, no_pose)      # the bench: 99 to 100 %
        assert others_ok >= 0.9 * others


def test_three_robots_keep_their_identities(setup, tmp_path):
    """Three identical robots 120 deg apart on a circle (coordination, Section 2.4), through an
    MJPG video: each track follows its own robot, numbered by x on the first frame."""
    cam, cal, _, bot = setup
    rng = np.random.default_rng(6)
    truth = [synth.trajectory_poses(k / 20, 3) for k in range(30)]
    got = _video_roundtrip(tmp_path, [synth.draw(cam, synth.clean_frame(rng, cam, [bot] * 3, p), rng) for p in truth])
    tr = Tracker(cal, [(f"r{i}", bot, None) for i in range(3)])
    owner: dict[int, int] = {}
    ok = 0
    for (frame, t), p in zip(got, truth):
        res = tr.update(detect_blobs(frame), t)
        if not owner and all(r.status == "ok" for r in res):        # acquired: numbered by x
            owner = {k: int(i) for k, i in enumerate(np.argsort([q[0] for q in p]))}
        for k, r in enumerate(res):
            if r.status == "ok":
                ok += 1
                e = _err(r, p[owner[k]])
                assert e[0] < 0.004 and e[1] < math.radians(1.0), (t, k, e)
    assert ok >= 0.95 * 3 * len(truth)


def test_a_boat_and_two_robots_at_once(setup):
    """Two layouts in one pool: every pose right, at least 90 % of them given."""
    cam, cal, usv, bot = setup
    rng = np.random.default_rng(13)
    lays, ok = [usv, bot, bot], 0
    for _ in range(10):
        poses = synth.random_poses(rng, lays)
        tr = Tracker(cal, [(f"v{i}", lay, p[:2]) for i, (lay, p) in enumerate(zip(lays, poses))])
        for r, p in zip(tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, lays, poses), rng)), 0.0),
                        poses):
            if r.pose is not None:
                ok += 1
                e = _err(r, p)
                assert e[0] < 0.003 and e[1] < math.radians(1.0), (r, p)
    assert ok >= 27


def test_continuity_refuses_a_flip_and_a_jump(setup):
    """The same LEDs seen with bow and stern sizes swapped (the pose flipped end for end), or
    the boat 0.5 m away one frame later, give no pose: the gate of max_speed and max_yaw_rate."""
    cam, cal, usv, _ = setup
    rng = np.random.default_rng(7)
    pose = (0.2, -0.1, 0.4)
    tr = Tracker(cal, [("usv", usv, pose[:2])])
    assert tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, [usv], [pose]), rng)), 0.0)[0].pose
    flipped = (pose[0], pose[1], pose[2] + math.pi)
    r = tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, [usv], [flipped]), rng)), 0.05)[0]
    assert r.pose is None and r.status == "jump"
    far = (pose[0] + 0.5, pose[1], pose[2])
    r = tr.update(detect_blobs(synth.draw(cam, synth.clean_frame(rng, cam, [usv], [far]), rng)), 0.10)[0]
    assert r.pose is None and r.status == "missing"


def test_marker_layout_tells_bow_from_stern(setup, tmp_path):
    """Equal LEDs and a third LED off the centre line: the pose is right in every orientation,
    and with the marker occluded there is no pose."""
    cam, cal, _, _ = setup
    lay = load_leds(_layout_file(tmp_path, "bow = { x = 0.06, y = 0.0, z = 0.12, radius = 0.01 }\n"
                                           "stern = { x = -0.06, y = 0.0, z = 0.12, radius = 0.01 }\n"
                                           "marker = { x = 0.0, y = 0.05, z = 0.12, radius = 0.01 }\n"))
    assert lay.by_marker and not lay.by_size
    rng = np.random.default_rng(8)
    for k in range(12):
        pose = (rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), -math.pi + k * math.pi / 6)
        frame = synth.clean_frame(rng, cam, [lay], [pose])
        r = Tracker(cal, [("b", lay, None)]).update(detect_blobs(synth.draw(cam, frame, rng)), 0.0)[0]
        assert r.status == "ok", r
        e = _err(r, pose)
        assert e[0] < 0.003 and e[1] < math.radians(1.0)
        frame.lights = frame.lights[:2] + frame.lights[3:]          # the marker occluded
        r = Tracker(cal, [("b", lay, pose[:2])]).update(detect_blobs(synth.draw(cam, frame, rng)), 0.0)[0]
        assert r.pose is None


# ---------------------------------------------------------------------- the CLI on files
def test_cli_synth_calibrate_plane_pose_on_video_files(tmp_path, capsys):
    """The whole CLI path on real files: synth, calibrate (the blank view listed and skipped),
    plane from marked points, pose on the MJPG video with an annotated MP4; every pose is
    within 5 mm and 1 deg of the truth, and the bad frames give no pose."""
    import json
    d = tmp_path / "set"
    assert main(["camera", "synth", "--out", str(d), "--frames", "30", "--views", "8", "--bad-every", "5"]) == 0
    cal = d / "calib.json"
    assert main(["camera", "calibrate", "--images", str(d / "calib"), "--board", "9x6", "--square", "0.04",
                 "--out", str(cal)]) == 0
    assert "skipped blank.png: no 9x6 board found" in capsys.readouterr().err
    assert main(["camera", "plane", "--image", str(d / "plane.png"), "--points", str(d / "marks.csv"),
                 "--calib", str(cal)]) == 0
    assert load_calibration(cal).plane.rms_px < 1.0
    out, ann = tmp_path / "pose.jsonl", tmp_path / "ann.mp4"
    assert main(["camera", "pose", "--calib", str(cal), "--video", str(d / "scene.avi"), "--vehicle", "usv",
                 "--json", str(out), "--annotate", str(ann), "--quiet"]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    truth = [json.loads(line) for line in (d / "truth.jsonl").read_text().splitlines()]
    assert len(rows) == len(truth) == 30
    ok = 0
    for row, tr in zip(rows, truth):
        v = row["vehicles"][0]
        if tr["no_pose"]:
            assert v["status"] != "ok" or tr["kind"] in ("merged", "reflection"), (row, tr)
        if v["status"] == "ok":
            ok += 1
            p = tr["poses"][0]
            assert math.dist((v["x"], v["y"]), p[:2]) < 0.005 and abs(wrap(v["psi"] - p[2])) < math.radians(1)
    assert ok >= 22
    src = VideoSource(str(ann))
    assert src.size == (640, 480)
    src.close()


def test_cli_bad_video_device_and_calibration(tmp_path, capsys, chess_cal):
    cal, _ = chess_cal
    good = tmp_path / "c.json"
    _one_line_error(capsys, ["camera", "pose", "--calib", str(tmp_path / "none.json"), "--video", "x.avi",
                             "--vehicle", "usv", "--json", str(tmp_path / "o.jsonl")], "--calib", "no such")
    cal.save(good)
    _one_line_error(capsys, ["camera", "pose", "--calib", str(good), "--video", "x.avi", "--vehicle", "usv",
                             "--json", str(tmp_path / "o.jsonl")], str(good), "plane")
    broken = tmp_path / "b.json"
    broken.write_text('{"image_size": [640, 480], "camera_matrix": [[1, 0], [0, 1]], "dist_coeffs": [0, 0, 0, 0]}')
    _one_line_error(capsys, ["camera", "pose", "--calib", str(broken), "--video", "x.avi", "--vehicle", "usv",
                             "--json", str(tmp_path / "o.jsonl")], str(broken), "camera_matrix")
    with_plane = synth.calibration_from_truth(synth.pool_camera(), np.random.default_rng(9))
    with_plane.save(good)
    text = tmp_path / "notvideo.avi"
    text.write_text("hello\n")
    for argv, needles in ((["--video", str(tmp_path / "missing.avi")], ("--video", "no such file")),
                          (["--video", str(tmp_path)], ("--video", "not a file")),
                          (["--video", str(text)], ("--video", str(text))),
                          (["--device", "57"], ("--device", "57"))):
        _one_line_error(capsys, ["camera", "pose", "--calib", str(good), *argv, "--vehicle", "usv",
                                 "--json", str(tmp_path / "o.jsonl")], *needles)
    _one_line_error(capsys, ["camera", "pose", "--calib", str(good), "--video", str(text), "--vehicle", "nosuch",
                             "--json", str(tmp_path / "o.jsonl")], "--vehicle", "nosuch")
    assert not (tmp_path / "o.jsonl").exists()


def test_cli_run_on_a_video_file(setup, tmp_path, capsys):
    """`nhgen run` from a video file played in real time, over a pyserial loop:// port (no
    NXT: the end-to-end run with the NXT app is tests/test_vision_loop.py): a pose command per
    frame with a pose, STOP at the end, per-stage latency in the JSON; bad options are one-line
    errors."""
    import json
    cam, cal, usv, _ = setup
    rng = np.random.default_rng(12)
    calib, video, out = tmp_path / "c.json", tmp_path / "v.avi", tmp_path / "run.json"
    cal.save(calib)
    with VideoOut(video, (640, 480), 20.0) as vo:
        for k in range(12):
            vo.write(synth.draw(cam, synth.clean_frame(rng, cam, [usv], synth.trajectory_poses(k / 20, 1)), rng))
    base = ["run", "--calib", str(calib), "--video", str(video), "--port", "loop://", "--setpoint", "0.3,0.1,0"]
    assert main([*base, "--json", str(out)]) == 0
    s = json.loads(out.read_text())["summary"]
    assert s["frames"] == 12 and s["poses"] == s["commands"] == 12 and s["ended"] == "end of video"
    assert set(s["latency"]) == {"capture", "pose", "filter", "send", "total"}
    _one_line_error(capsys, [*base[:-1], "0.3,nan,0"], "--setpoint")
    _one_line_error(capsys, [*base, "--app", "robot"], "--app", "no pose mode")
    _one_line_error(capsys, [*base, "--pose-timeout", "0"], "--pose-timeout")
    _one_line_error(capsys, [*base, "--vehicle", "usv:a", "--vehicle", "usv:b"], "--vehicle", "one vehicle")


def test_without_opencv_the_camera_verbs_say_what_to_install(setup, tmp_path, capsys, monkeypatch):
    import sys
    _, cal, _, _ = setup
    calib = tmp_path / "c.json"
    cal.save(calib)
    monkeypatch.setitem(sys.modules, "cv2", None)          # import cv2 now raises ImportError
    _one_line_error(capsys, ["camera", "pose", "--calib", str(calib), "--video", "x.avi", "--vehicle", "usv",
                             "--json", str(tmp_path / "o.jsonl")], "pip install 'nhgen[camera]'")
    assert not (tmp_path / "o.jsonl").exists()
