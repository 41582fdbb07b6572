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
the setpoint, and the generated setpoint law (3.20)-(3.28) runs on board.  Every
control step the NXT logged is checked against the float32 mirror of the
generated C (bit for bit) and against the float64 numpy law."""
from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest

from nhgen import GENERATED_DIR
from nhgen.codegen import load_mirror, load_numpy
from nhgen.nxt.app import load_app
from nxt_harness import (TX_DROP_EVERY, SimRun, check_arm_replay_matches_host, check_fault_outcomes,
                         check_link_loss_stop_and_resume, check_no_command_applied_twice,
                         check_stop_after_bad_frames, check_telemetry_reasons_and_gaps)

FORCE_FAULTS = {4: "drop", 7: "corrupt", 10: "dup", 13: "swap", 16: "delay:0.3"}
POSE_FAULTS = {27: "drop", 30: "corrupt", 33: "dup", 36: "swap", 39: "delay:0.3"}
FAULTS = {**FORCE_FAULTS, **POSE_FAULTS}
FORCE_CMD = (0.6, 0.01)          # f (N), T (N m): both propellers forward
SETPOINT = (0.6, 0.25, 0.0)      # xs, ys, psis


def _usv_app():
    a = load_app("usv")
    if not all((GENERATED_DIR / m / "c" / f"{b}.c").is_file() for m, b in a.bundles):
        pytest.skip("generated usv laws not derived")
    return a


def _param_names(fn) -> list[str]:
    """The parameter order of a generated function, from its docstring."""
    m = re.search(r"params: \(([^)]*)\)", fn.__doc__)
    return [s.strip() for s in m.group(1).split(",") if s.strip()]


def _params(app, var: str) -> dict[str, float]:
    return dict(next(p for p in app.params if p["var"] == var)["fields"])


class UsvPlant:
    """The simulated USV: PWM -> thrust through the inverse of the app's table,
    (3.7), and the generated (3.1)-(3.6), (3.8) by RK4 in 1 ms steps."""

    def __init__(self, app):
        self.dyn = load_numpy("usv", "dynamics")
        p = _params(app, "P_dyn")
        self.p_rhs = [p[n] for n in _param_names(self.dyn.rhs)]
        self.p_b = [p["B"]]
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

    def drive(link, mode, until, min_seq=0):
        last = 0.0
        seq = 0
        while time.monotonic() - t0 < until or seq < min_seq:
            now = time.monotonic()
            plant.advance(now, link.telemetry[-1].pwm if link.telemetry else (0, 0))
            if now - last >= 0.04:
                vals = list(FORCE_CMD) if mode == "force" else [*plant.state, *SETPOINT]
                seq = link.command(mode, vals)
                modes[seq] = mode
                last = now
            link.poll()
            time.sleep(0.003)

    drive(link1, "force", 0.9, min_seq=max(FORCE_FAULTS) + 6)
    drive(link1, "pose", 2.0, min_seq=max(POSE_FAULTS) + 9)   # the delayed frame is released before the outage
    link1.poll()
    link1.close()
    t_out = time.monotonic()
    time.sleep(0.5)
    plant.advance(time.monotonic(), (0, 0))    # the motors are stopped during the outage (checked below)
    link2 = run.link()
    link2.open()
    drive(link2, "pose", max(3.4, t_out - t0 + 1.2))
    link2.close()
    ev = run.finish()
    return {"app": app, "run": run, "ev": ev, "links": (link1, link2), "modes": modes, "plant": plant,
            "start_dist": start_dist}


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
    b = np.float32(_params(app, "P_dyn")["B"])
    fT = np.array([[r[3]["f"], r[3]["T_z"]] for r in rows], dtype=np.float32)
    f12, st = mdyn.propeller_forces(fT, np.array([b], dtype=np.float32))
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


def _pose_law(session):
    """The running pose-mode steps, their law inputs (float32), the P_smc values, the
    parameter vector, and the mirror's outputs for those inputs."""
    rows = [r for r in _steps(session) if r[4] == "pose" and r[2] == 0]
    msmc, nsmc = load_mirror("usv", "setpoint_smc"), load_numpy("usv", "setpoint_smc")
    p = _params(session["app"], "P_smc")
    pvec = [p[n] for n in _param_names(nsmc.setpoint_law)]
    state = np.array([[r[3][n] for n in ("x", "y", "psi", "vx", "vy", "omega")] for r in rows], dtype=np.float32)
    sp = np.array([[r[3][n] for n in ("xs", "ys", "psis")] for r in rows], dtype=np.float32)
    return rows, state, sp, p, pvec, msmc.setpoint_law(state, sp, np.asarray(pvec, dtype=np.float32))


def test_usv_pose_mode_runs_the_generated_setpoint_law(session):
    app = session["app"]
    nsmc = load_numpy("usv", "setpoint_smc")
    rows, state, sp, p, pvec, (inp, surf, piv, _) = _pose_law(session)
    assert len(rows) > 50
    assert (sp == np.float32(SETPOINT)).all()
    got_in = np.array([[r[3]["f"], r[3]["T_z"]] for r in rows], dtype=np.float32)
    got_s = np.array([[r[3][n] for n in ("s1", "s2", "s3", "s4")] for r in rows], dtype=np.float32)
    got_z = np.array([[r[3]["z5"]] for r in rows], dtype=np.float32)
    # on board = the float32 mirror of the generated C, bit for bit
    assert (got_in.view(np.uint32) == inp.view(np.uint32)).all()
    assert (got_s.view(np.uint32) == surf.view(np.uint32)).all()
    assert (got_z.view(np.uint32) == piv.view(np.uint32)).all()
    # finite and within the limits of Section 3.4
    assert np.isfinite(got_in).all()
    assert (np.abs(got_in[:, 0]) <= np.float32(p["f_lim"])).all()
    assert (np.abs(got_in[:, 1]) <= np.float32(p["T_lim"])).all()
    # the float64 numpy law on the same (float32) inputs, within float32 tolerance
    ref = np.array([nsmc.setpoint_law(s.astype(float), q.astype(float), pvec)[0] for s, q in zip(state, sp)])
    tol = 1e-4 * np.array([p["f_lim"], p["T_lim"]])
    assert (np.abs(got_in - ref) <= tol).all(), np.abs(got_in - ref).max(axis=0)
    assert np.abs(got_in).max(axis=0)[0] > 0.05           # the law is not idle
    _check_allocation_and_pwm(app, rows)


def test_usv_motors_are_zero_whenever_stopped(session):
    stopped = [r for r in _steps(session) if r[2] != 0]
    assert stopped and {r[2] for r in stopped} >= {2, 3, 4}
    assert all(r[1] == (0, 0) for r in stopped)


def test_usv_plant_follows_the_reported_pwm_and_guard_is_reported(session):
    """The plant moved under the NXT's thrust.  At rest omega = z5 = 0, so the surge solve's
    guard |omega| >= eps_z5 fires (status 1, reported in the telemetry's law status): the app
    runs nh_usv_setpoint_law alone, not the surge mode of the hybrid law (Section 3.3)."""
    plant = session["plant"]
    assert all(math.isfinite(v) for v in plant.state)
    assert math.dist(plant.state[:2], (0.0, 0.0)) > 0.02, plant.state
    _, state, _, p, _, (_, _, _, status) = _pose_law(session)
    guarded = (np.abs(state[:, 5]) < np.float32(p["eps_z5"]))
    assert ((status & 1) != 0).tolist() == guarded.tolist()
    tel = [t for link in session["links"] for t in link.telemetry if t.mode == 2 and t.running]
    assert tel and {t.law_status for t in tel} <= {0, 1}
    assert any(t.law_status == 1 for t in tel) == bool(guarded.any())


@pytest.mark.arm
def test_usv_emulated_armv4t_replay_matches_host_bit_for_bit(session):
    check_arm_replay_matches_host(session["run"], session["ev"], 100)
