"""`nhgen run` end to end: synthetic camera frames of a simulated USV -> LED pose ->
filter -> the USV app's pose mode over the link -> the NXT app's host build
(templates/nxt/host/ecrobot_sim.c over an os.openpty() pair, tests/nxt_harness.py)
-> PWM -> the simulated boat (generated (3.1)-(3.8), tests/test_nxt_usv_link.py)
-> the next frame.  The boat closes on the setpoint with poses from images only,
and the host stops it when the poses stop (the camera goes dark)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from conftest import require_tool
from nhgen.model.leds import load_leds
from nhgen.vision import cv2
from nhgen.vision.loop import run_loop
from nhgen.vision.pose import Tracker, wrap
from nhgen.vision.synth import calibration_from_truth, clutter, pool_camera, render_frame, vehicle_lights
from nhgen.nxt.app import load_app
from nhgen.runtime import load_bundle
from nxt_harness import SimRun

# end to end: synthetic video, the NXT app's host build and the plant over a pty
pytestmark = pytest.mark.slow

START = (-0.45, -0.25, 0.5)          # x, y (m), psi (rad): at rest, pointing roughly at the setpoint
SETPOINT = (0.25, 0.1, 0.0)
DARK_AT = 2.6                         # s: the camera stops seeing the boat
DURATION = 3.4
POSE_TIMEOUT = 0.2


@pytest.fixture(autouse=True, scope="module")
def _opencv():
    """OpenCV (the camera extra) is needed; with CI=true its absence fails instead of skipping."""
    require_tool("py:cv2")


class UsvPlant:
    """The boat: the PWM in the NXT's telemetry through the inverse of the app's thrust table,
    (3.7), and the generated equations of motion (3.1)-(3.6) with the drag (3.8), by RK4 in
    1 ms steps of real time (as in tests/test_nxt_usv_link.py)."""

    def __init__(self, app, state):
        dyn = load_bundle("usv", "dynamics")
        self.p = dyn.param_vector()
        self.rhs, self.body_inputs = dyn.function("rhs").raw, dyn.function("body_inputs").raw
        self.tab_pwm = np.asarray(app.drive["table_pwm"], dtype=float)
        self.tab_thrust = np.asarray(app.drive["table_thrust"], dtype=float)
        self.state = list(state)
        self.t = None

    def _f(self, s, u):
        d, st = self.rhs(s, u, self.p)
        assert st == 0
        return d

    def advance(self, now: float, pwm) -> None:
        if self.t is None:
            self.t = now
        f12 = [float(np.interp(p, self.tab_pwm, self.tab_thrust)) for p in pwm[:2]]
        u, st = self.body_inputs(f12, self.p)
        assert st == 0
        h = 0.001
        while self.t + h <= now:
            s = self.state
            k1 = self._f(s, u)
            k2 = self._f([a + h / 2 * b for a, b in zip(s, k1)], u)
            k3 = self._f([a + h / 2 * b for a, b in zip(s, k2)], u)
            k4 = self._f([a + h * b for a, b in zip(s, k3)], u)
            self.state = [a + h / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(s, k1, k2, k3, k4)]
            self.t += h


class SyntheticCamera:
    """A 20 Hz camera over the pool: renders the plant's true pose (cv2.projectPoints with
    distortion, blur, noise, glare and glints), then JPEG-encodes and decodes each frame as a
    Motion-JPEG camera does.  While waiting for the next frame it runs ``idle`` (the plant and
    the link)."""

    def __init__(self, cam, layout, plant, idle, rng, period=0.05, dark_at=math.inf):
        self.cam, self.layout, self.plant, self.idle, self.rng = cam, layout, plant, idle, rng
        self.period, self.dark_at = period, dark_at
        self.t0 = time.monotonic()
        self.next = self.t0
        self.truth: list[tuple[float, tuple[float, float, float]]] = []
        self.glare, self.glints, extra = clutter(rng, cam, [START, SETPOINT], n_distractors=1, keep_clear=0.9)
        self.extra = extra

    def wait(self):
        while time.monotonic() < self.next:
            self.idle()
            time.sleep(0.002)
        self.next += self.period

    def read(self):
        self.idle()
        now = time.monotonic()
        pose = tuple(self.plant.state[:3])
        lights = [] if now - self.t0 >= self.dark_at else vehicle_lights(self.layout, pose)
        img = render_frame(self.cam, lights + self.extra, self.rng, glare=self.glare, glints=self.glints)
        ok, buf = cv2().imencode(".jpg", img, [cv2().IMWRITE_JPEG_QUALITY, 95])
        frame = cv2().imdecode(buf, cv2().IMREAD_GRAYSCALE)
        self.truth.append((now, pose))
        return frame, now


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    app = load_app("usv")
    run = SimRun(app, None, tmp_path_factory.mktemp("vision_run"), int(DURATION * 1000) + 900)
    plant = UsvPlant(app, [*START, 0.0, 0.0, 0.0])
    link = run.link()
    link.open()
    t_start = time.monotonic()

    def idle():
        link.poll()
        plant.advance(time.monotonic(), link.telemetry[-1].pwm if link.telemetry else (0, 0))

    rng = np.random.default_rng(11)
    cam = pool_camera()
    cal = calibration_from_truth(cam, rng)
    layout = load_leds("usv")
    src = SyntheticCamera(cam, layout, plant, idle, rng, dark_at=DARK_AT)
    tracker = Tracker(cal, [("usv", layout, START[:2])])
    rep = run_loop(src, tracker, "usv", link, SETPOINT, pose_timeout=POSE_TIMEOUT, duration=DURATION)
    t_end = time.monotonic()
    while time.monotonic() - t_end < 0.3:        # the boat coasts with the motors stopped
        idle()
        time.sleep(0.003)
    link.close()
    ev = run.finish()
    return {"rep": rep, "src": src, "ev": ev, "plant": plant, "link": link, "t_start": t_start}


def test_run_poses_from_images_match_the_plant(live):
    """Every pose the loop sent is the boat's true pose within 5 mm and 1 deg; in the light,
    at least 90 % of the frames give a pose."""
    rep, src = live["rep"], live["src"]
    truth = dict(src.truth)
    lit = [e for e in rep.log if e["t"] - src.t0 < DARK_AT - 0.01]
    ok = [e for e in lit if e["status"] == "ok"]
    assert len(lit) > 35 and len(ok) >= 0.9 * len(lit), (len(ok), len(lit))
    err = [math.dist((e["x"], e["y"]), truth[e["t"]][:2]) for e in ok]
    herr = [abs(wrap(e["psi"] - truth[e["t"]][2])) for e in ok]
    print(f"\npose from images: {len(ok)} of {len(lit)} lit frames, RMS {1000 * np.sqrt(np.mean(np.square(err))):.2f} "
          f"mm, worst {1000 * max(err):.2f} mm, heading worst {math.degrees(max(herr)):.3f} deg")
    assert max(err) < 0.005 and math.degrees(max(herr)) < 1.0
    assert all(e["status"] != "ok" for e in rep.log if e["t"] - src.t0 >= DARK_AT + 0.01)


def test_run_boat_closes_on_the_setpoint(live):
    """Under the NXT's on-board law fed with camera poses, the simulated boat gets closer to the
    setpoint: at least 0.15 m closer when the camera goes dark."""
    src = live["src"]
    d = [math.dist(p[:2], SETPOINT[:2]) for t, p in src.truth if t - src.t0 < DARK_AT]
    print(f"\ndistance to the setpoint: {d[0]:.3f} m -> {d[-1]:.3f} m over {len(d)} frames")
    assert d[-1] < d[0] - 0.15
    assert all(b <= a + 0.003 for a, b in zip(d[::5], d[5::5]))      # approaching, within 3 mm


def test_run_stops_the_boat_when_poses_stop(live):
    """After the last pose the host sends STOP within the pose timeout plus a frame; the NXT
    applies it (reason 5, host stop) with no link-timeout stop first, and the PWM stays 0."""
    rep, ev, src = live["rep"], live["ev"], live["src"]
    dark = [e["loop_t"] for e in rep.log if e["status"] != "ok" and e["t"] - src.t0 >= DARK_AT]
    assert dark and rep.stops
    last_ok = max(e["loop_t"] for e in rep.log if e["status"] == "ok")
    first_stop = min(s for s in rep.stops if s > last_ok)
    assert first_stop - last_ok <= POSE_TIMEOUT + 0.05 + 0.03, (last_ok, first_stop)
    applied = [int(a[0]) for a in ev["A"]]
    stops = [(int(s[0]), int(s[1])) for s in ev["S"]]
    t_last_cmd = max(applied)
    after = [(t, r) for t, r in stops if t >= t_last_cmd]
    assert after and after[0][1] == 5, after                  # host stop, not a link timeout
    assert after[0][0] - t_last_cmd <= 1000 * (POSE_TIMEOUT + 0.05) + 60
    outs = [(int(o[0]), int(o[1]), int(o[2])) for o in ev["O"] if int(o[0]) > after[0][0]]
    assert outs and all(a == 0 and b == 0 for _, a, b in outs)
    running = [(int(o[1]), int(o[2])) for o in ev["O"] if int(o[0]) < t_last_cmd and int(o[4]) == 0]
    assert any(a > 0 or b > 0 for a, b in running)           # the propellers did run before


def test_run_latency_is_measured_per_stage(live):
    s = live["rep"].summary()
    for stage in ("capture", "pose", "filter", "send", "total"):
        assert s["latency"][stage]["n"] > 30
    lat = s["latency"]
    print("\nlatency (median ms): " + ", ".join(f"{k} {v['median_ms']:.2f}" for k, v in lat.items()))
    assert lat["total"]["median_ms"] < 50.0                   # within the 20 Hz frame period
