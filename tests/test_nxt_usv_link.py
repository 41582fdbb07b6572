"""The USV app (Chapter 3) over the host link: its control and protocol logic,
built for the host with the stub ECRobot layer, against the Python host over an
os.openpty() pair, with a simulated USV and the fault injection of the robot's
run (tests/nxt_harness.py, docs/nxt.md).

The plant is on the host side, where the thesis' camera measured the boat
(Sections 2.1, 3.4): the PWM the NXT reports in its telemetry goes back
through the inverse of the app's thrust table to the propeller forces, (3.7)
gives (f, T), and the generated equations of motion (3.1)-(3.6), (3.8) of
``generated/usv/numpy/dynamics.py`` are integrated in real time.  In mode
``force`` the host sends (f, T); in mode ``pose`` it sends the measured pose and
the setpoint, and the hybrid setpoint law runs on board: the generated
(3.20)-(3.28), replaced by its surge mode while |z5| < z5_switch, with the dwell
of the controller file (Section 3.3.4, nhgen/sim/usv_scenarios.py).  Every
control step the NXT logged is checked against the float32 mirror of the
generated C (bit for bit), against the float64 numpy law, and the boat moves
towards the setpoint.  The generated laws are required: without them these
tests fail (the fixture laws are exercised in tests/test_nxt_app.py)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from nhgen import project

GENERATED_DIR = project.current().generated
from nhgen.runtime import load_mirror, load_numpy
from nhgen.nxt.app import load_app
from nxt_harness import (TX_DROP_EVERY, SimRun, check_arm_replay_matches_host, check_bluetooth_reconnect, check_fault_outcomes,
                         check_link_loss_stop_and_resume, check_no_command_applied_twice,
                         check_stop_after_bad_frames, check_telemetry_reasons_and_gaps)

# the USV app's host build over a pty, fault injection, replays
pytestmark = pytest.mark.slow

FORCE_FAULTS = {4: "drop", 7: "corrupt", 10: "dup", 13: "swap", 16: "delay:0.3"}
POSE_FAULTS = {27: "drop", 30: "corrupt", 33: "dup", 36: "swap", 39: "delay:0.3"}
FAULTS = {**FORCE_FAULTS, **POSE_FAULTS}
FORCE_CMD = (0.6, 0.002)         # f (N), T (N m): both propellers forward, a slow turn (|z5| > z5_switch)
SETPOINT = (0.6, 0.25, 0.0)      # xs, ys, psis


def _usv_app():
    a = load_app("usv")
    missing = [f"{m}/c/{b}.c" for m, b in a.bundles if not (GENERATED_DIR / m / "c" / f"{b}.c").is_file()]
    assert not missing, f"generated laws missing: {missing}: run `nhgen derive usv`"
    return a


def _param_names(fn) -> list[str]:
    """The parameter order of a generated function: its bundle's one layout, from the manifest the
    module embeds."""
    import json
    return list(json.loads(fn.__globals__["MANIFEST_JSON"])["parameters"]["names"])


def _params(app, var: str) -> dict[str, float]:
    return dict(next(p for p in app.params if p["var"] == var)["fields"])


class UsvPlant:
    """The simulated USV: PWM -> thrust through the inverse of the app's table,
    (3.7), and the generated (3.1)-(3.6), (3.8) by RK4 in 1 ms steps."""

    def __init__(self, app):
        self.dyn = load_numpy("usv", "dynamics")
        p = _params(app, "P_dyn")
        self.p_rhs = [p[n] for n in _param_names(self.dyn.rhs)]
        self.p_b = [p[n] for n in _param_names(self.dyn.body_inputs)]
        self.tab_pwm = np.asarray(app.drive["table_pwm"], dtype=float)
        self.tab_thrust = np.asarray(app.drive["table_thrust"], dtype=float)
        self.state = [0.0] * 6
        self.t = None

    def _f(self, s, u):
        d, st = self.dyn.rhs(s, u, self.p_rhs)
        assert st == 0
        return d

    def advance(self, now: float, pwm) -> None:
        if self.t is None:
            self.t = now
        f12 = [float(np.interp(p, self.tab_pwm, self.tab_thrust)) for p in pwm[:2]]
        u, st = self.dyn.body_inputs(f12, self.p_b)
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


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One run of the USV app: force mode, then pose mode, each with every fault; a 0.5 s
    outage; a fresh host reconnects in pose mode."""
    app = _usv_app()
    run = SimRun(app, None, tmp_path_factory.mktemp("nxtusv"), 3800, TX_DROP_EVERY)
    plant = UsvPlant(app)
    modes: dict[int, str] = {}
    link1 = run.link(FAULTS)
    link1.open()
    t0 = time.monotonic()
    start_dist = math.dist(plant.state[:2], SETPOINT[:2])

    dist: dict[str, list[float]] = {"pose1": [], "pose2": []}

    def drive(link, mode, until, min_seq=0, phase=None):
        last = 0.0
        seq = 0
        while time.monotonic() - t0 < until or seq < min_seq:
            now = time.monotonic()
            plant.advance(now, link.telemetry[-1].pwm if link.telemetry else (0, 0))
            if phase:
                dist[phase].append(math.dist(plant.state[:2], SETPOINT[:2]))
            if now - last >= 0.04:
                vals = list(FORCE_CMD) if mode == "force" else [*plant.state, *SETPOINT]
                seq = link.command(mode, vals)
                modes[seq] = mode
                last = now
            link.poll()
            time.sleep(0.003)

    drive(link1, "force", 0.9, min_seq=max(FORCE_FAULTS) + 6)
    drive(link1, "pose", 2.0, min_seq=max(POSE_FAULTS) + 9, phase="pose1")   # the delayed frame is released before the outage
    link1.poll()
    link1.close()
    t_out = time.monotonic()
    run.disconnect()          # the radio link goes: ECRobot's status stays BT_STREAM
    time.sleep(0.7)           # longer than the app's reconnect_ms: it closes and re-inits the slave
    run.connect()
    plant.advance(time.monotonic(), (0, 0))    # the motors are stopped during the outage (checked below)
    link2 = run.link()
    link2.open()
    drive(link2, "pose", max(3.4, t_out - t0 + 1.2), phase="pose2")
    link2.close()
    ev = run.finish()
    return {"app": app, "run": run, "ev": ev, "links": (link1, link2), "modes": modes, "plant": plant,
            "start_dist": start_dist, "dist": dist}


def test_usv_no_command_applied_twice_and_host_never_resends(session):
    check_no_command_applied_twice(session["ev"], *session["links"])


def test_usv_each_fault_has_its_outcome_in_both_modes(session):
    check_fault_outcomes(session["ev"], session["run"].ports[0], FAULTS)
    assert {session["modes"][s] for s in FORCE_FAULTS if s in session["modes"]} == {"force"}
    assert {session["modes"][s] for s in POSE_FAULTS if s in session["modes"]} == {"pose"}


def test_usv_motors_stop_within_200ms_of_a_bad_frame(session):
    check_stop_after_bad_frames(session["ev"], 8)


def test_usv_motors_stop_within_200ms_of_link_loss_and_resume(session):
    check_link_loss_stop_and_resume(session["ev"])


def test_usv_bluetooth_loss_closes_and_reinits_the_slave(session):
    check_bluetooth_reconnect(session["ev"], session["run"].app)


def test_usv_telemetry_reports_stop_reasons_and_gaps(session):
    check_telemetry_reasons_and_gaps(session["ev"], *session["links"], n_reordered=6)


# ------------------------------------------------------------------ the laws of every logged control step
def _steps(session):
    """Per control step: time, PWM (A, B), stop reason, app variables (float32), mode of the
    last applied command."""
    ev, modes = session["ev"], session["modes"]
    names = session["app"].manifest()["vars"]
    applied = [(int(a[0]), int(a[1])) for a in ev["A"]]
    rows = []
    k, mode = 0, None
    for o in ev["O"]:
        t = int(o[0])
        while k < len(applied) and applied[k][0] <= t:
            mode = modes.get(applied[k][1], mode)
            k += 1
        bits = np.array([int(h, 16) for h in o[5:]], dtype=np.uint32)
        v = dict(zip(names, bits.view(np.float32)))
        rows.append((t, (int(o[1]), int(o[2])), int(o[4]), v, mode))
    return rows


def _lut_pwm(app, f):
    """nh_thrust_to_pwm and nh_to_pwm of nh_app.c, in float32."""
    tt = np.asarray(app.drive["table_thrust"], dtype=np.float32)
    tp = np.asarray(app.drive["table_pwm"], dtype=np.float32)
    f = np.float32(f)
    if f <= tt[0]:
        u = tp[0]
    else:
        u = tp[-1]
        for i in range(1, len(tt)):
            if f <= tt[i]:
                a = np.float32((f - tt[i - 1]) / (tt[i] - tt[i - 1]))
                u = np.float32(tp[i - 1] + np.float32(a * np.float32(tp[i] - tp[i - 1])))
                break
    u = min(max(u, np.float32(-100.0)), np.float32(100.0))
    return int(np.float32(u + np.float32(0.5))) if u >= 0 else -int(np.float32(np.float32(0.5) - u))


def _check_allocation_and_pwm(app, rows):
    mdyn = load_mirror("usv", "dynamics")
    p = _params(app, "P_dyn")
    pvec = np.array([p[n] for n in _param_names(load_numpy("usv", "dynamics").propeller_forces)], dtype=np.float32)
    fT = np.array([[r[3]["f"], r[3]["T_z"]] for r in rows], dtype=np.float32)
    f12, st = mdyn.propeller_forces(fT, pvec)
    assert (st == 0).all()
    got = np.array([[r[3]["f1"], r[3]["f2"]] for r in rows], dtype=np.float32)
    assert (got.view(np.uint32) == f12.view(np.uint32)).all()       # (3.29), bit for bit
    for r, (f1, f2) in zip(rows, f12):
        assert r[1] == (_lut_pwm(app, f1), _lut_pwm(app, f2)), r[:3]


def test_usv_force_mode_allocation_and_thrust_table(session):
    app = session["app"]
    rows = [r for r in _steps(session) if r[4] == "force" and r[2] == 0]
    assert len(rows) > 20
    for r in rows:
        assert (r[3]["f"], r[3]["T_z"]) == tuple(np.float32(FORCE_CMD))
        assert r[1][0] > 0 and r[1][1] > 0
    _check_allocation_and_pwm(app, rows)


def _hybrid_modes(session):
    """The hybrid law's mode at every running pose-mode step, re-derived from the logged inputs:
    the mirror of nh_usv_setpoint_law gives z5, and the generated float32 mirror of the mode
    switch (hybrid_step, from [hybrid.switch], the code the simulation runs) gives the mode; a
    fresh controller (surge mode, free to leave) whenever pose mode (re)starts.  z5_switch and
    the dwell come from the controller file.  The app's C runs nh_usv_setpoint_smc_hybrid_step,
    so this checks the board against the simulation's switch, step for step."""
    from nhgen.symbolic.smc import load_controller
    app = session["app"]
    ctl = load_controller("usv_setpoint")
    switch = np.float32(ctl.gains["z5_switch"].value)
    dwell_steps = math.ceil(ctl.hybrid["dwell"] / (app.period_ms / 1000.0) - 1e-9)
    msmc, nsmc = load_mirror("usv", "setpoint_smc"), load_numpy("usv", "setpoint_smc")
    p = _params(app, "P_smc")
    pvec = np.asarray([p[n] for n in _param_names(nsmc.setpoint_law)], dtype=np.float32)
    all_rows = _steps(session)
    expect, prev = [], False
    surge = steps = None
    for r in all_rows:
        running = r[2] == 0 and r[4] == "pose"
        if running:
            if not prev:
                surge, steps = True, dwell_steps
            st = np.array([[r[3][n] for n in ("x", "y", "psi", "vx", "vy", "omega")]], dtype=np.float32)
            sp = np.array([[r[3][n] for n in ("xs", "ys", "psis")]], dtype=np.float32)
            z5 = msmc.setpoint_law(st, sp, pvec)[2][0, 0]
            mode, steps = msmc.hybrid_step(0 if surge else 1, steps, z5, switch, dwell_steps)
            surge = mode == 0
            expect.append((r, surge))
        prev = running
    return expect


def _pose_law(session):
    """The running pose-mode steps, the mode of the hybrid law, their law inputs (float32), the
    P_smc values, the parameter vector, and the mirror's outputs of the law of each step's mode."""
    hy = _hybrid_modes(session)
    rows = [r for r, _ in hy]
    surge = np.array([m for _, m in hy])
    msmc, nsmc = load_mirror("usv", "setpoint_smc"), load_numpy("usv", "setpoint_smc")
    p = _params(session["app"], "P_smc")
    pvec = [p[n] for n in _param_names(nsmc.setpoint_law)]
    pvec_surge = [p[n] for n in _param_names(nsmc.surge_law)]
    state = np.array([[r[3][n] for n in ("x", "y", "psi", "vx", "vy", "omega")] for r in rows], dtype=np.float32)
    sp = np.array([[r[3][n] for n in ("xs", "ys", "psis")] for r in rows], dtype=np.float32)
    main = msmc.setpoint_law(state, sp, np.asarray(pvec, dtype=np.float32))
    surge_out = msmc.surge_law(state, sp, np.asarray(pvec_surge, dtype=np.float32))
    out = tuple(np.where(surge.reshape((-1,) + (1,) * (a.ndim - 1)), b, a) for a, b in zip(main, surge_out))
    return rows, surge, state, sp, p, pvec, out


def test_usv_pose_mode_runs_the_hybrid_setpoint_law(session):
    """On board: (3.20)-(3.28), or its surge mode while |z5| < z5_switch (Section 3.3.4), the
    mode switched as in nhgen/sim/usv_scenarios.py, each step equal to the mirror of the
    generated C of that mode's law, bit for bit."""
    app = session["app"]
    nsmc = load_numpy("usv", "setpoint_smc")
    rows, surge, state, sp, p, pvec, (inp, surf, piv, status) = _pose_law(session)
    assert len(rows) > 50
    assert (sp == np.float32(SETPOINT)).all()
    got_mode = np.array([r[3]["law_mode"] for r in rows])
    assert (got_mode == np.where(surge, 0.0, 1.0)).all()   # the on-board switch = the simulation's rule
    # the force phase leaves a slow turn (|z5| > z5_switch): the law (3.26) runs first, then surge
    # mode once the turn has decayed; both laws are checked below
    print(f"\nhybrid law: {int((~surge).sum())} steps of (3.26), {int(surge.sum())} in surge mode")
    assert (~surge).sum() > 5 and surge.sum() > 5
    assert not surge[0]
    got_in = np.array([[r[3]["f"], r[3]["T_z"]] for r in rows], dtype=np.float32)
    got_s = np.array([[r[3][n] for n in ("s1", "s2", "s3", "s4")] for r in rows], dtype=np.float32)
    got_z = np.array([[r[3]["z5"]] for r in rows], dtype=np.float32)
    # on board = the float32 mirror of the generated C, bit for bit
    assert (got_in.view(np.uint32) == inp.view(np.uint32)).all()
    assert (got_s.view(np.uint32) == surf.view(np.uint32)).all()
    assert (got_z.view(np.uint32) == piv.view(np.uint32)).all()
    # finite and within the on-board limits (f_lim from the thrust table, T_lim = T_max)
    assert np.isfinite(got_in).all()
    assert (np.abs(got_in[:, 0]) <= np.float32(p["f_lim"])).all()
    assert (np.abs(got_in[:, 1]) <= np.float32(p["T_lim"])).all()
    # the float64 numpy laws on the same (float32) inputs, within float32 tolerance
    names = {True: _param_names(nsmc.surge_law), False: _param_names(nsmc.setpoint_law)}
    ref = np.array([(nsmc.surge_law if m else nsmc.setpoint_law)(s.astype(float), q.astype(float),
                                                                 [p[n] for n in names[bool(m)]])[0]
                    for s, q, m in zip(state, sp, surge)])
    tol = 1e-4 * np.array([p["f_lim"], p["T_lim"]])
    assert (np.abs(got_in - ref) <= tol).all(), np.abs(got_in - ref).max(axis=0)
    assert got_in[:, 0].max() > 0.05           # from rest the law pushes forward, not back
    _check_allocation_and_pwm(app, rows)


def test_usv_motors_are_zero_whenever_stopped(session):
    stopped = [r for r in _steps(session) if r[2] != 0]
    assert stopped and {r[2] for r in stopped} >= {2, 3, 4}
    assert all(r[1] == (0, 0) for r in stopped)


def test_usv_boat_moves_towards_the_setpoint_in_pose_mode(session):
    """In the host's plant the boat, under the NXT's thrust, gets closer to the setpoint over
    each pose phase; from rest the propellers push forward (not both at -100 %)."""
    plant = session["plant"]
    assert all(math.isfinite(v) for v in plant.state)
    for phase in ("pose1", "pose2"):
        d = session["dist"][phase]
        assert len(d) > 50, phase
        assert d[-1] < d[0] - 0.03, (phase, d[0], d[-1])
        # decreasing over the phase: every 10th sample no farther than the one before, within 2 mm
        assert all(b <= a + 0.002 for a, b in zip(d[::10], d[10::10])), phase
    assert session["dist"]["pose2"][-1] < session["start_dist"] - 0.1
    print("\ndistance to the setpoint: start %.3f m, pose 1 %.3f -> %.3f m, pose 2 %.3f -> %.3f m" % (
        session["start_dist"], d1[0], d1[-1], session["dist"]["pose2"][0], session["dist"]["pose2"][-1])
          if (d1 := session["dist"]["pose1"]) else "")
    rows = [r for r in _steps(session) if r[4] == "pose" and r[2] == 0]
    assert max(min(r[1]) for r in rows) > 0                 # both propellers forward at some step
    _, surge, _, _, _, _, (_, _, _, status) = _pose_law(session)
    tel = [t for link in session["links"] for t in link.telemetry if t.mode == 2 and t.running]
    assert tel and {t.law_status for t in tel} <= {0, 1}
    assert ((status & 2) == 0).all()


@pytest.mark.arm
def test_usv_emulated_armv4t_replay_matches_host_bit_for_bit(session):
    check_arm_replay_matches_host(session["run"], session["ev"], 100)
