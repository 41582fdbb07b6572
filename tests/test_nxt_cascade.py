"""The Chapter 5 cascade with its inner law on the NXT: the host cascade against the USV app's
host build over a pty, in lock step (nhgen/nxt/cascade_link.py, nhgen/nxt/hostsim.py,
docs/nxt.md "Parameter updates from the cascade").

* The closed loop over the link is the pure simulation's (``nhgen.cascade.core.simulate`` with
  the same settings), each set used by the board from the control step after it arrived, and
  the true tracking error within 1e-6 m.  With the candidate search (``method="es"``, a discrete
  choice) the parameter sequence is the simulation's bit for bit; with Gauss-Newton (the
  default, a continuous map from the measured state to the parameters) the first update is, the
  later ones agree to 1e-2 in log space and their predicted costs to 1e-4 (docs/nxt.md).
* Every control step on board is the float32 mirror of the generated law with the parameters
  the host sent, bit for bit, and its integrals are the explicit Euler of the simulation.
* A corrupted, out-of-table, out-of-bounds, non-finite or malformed PARAM_SET is refused on
  board and reported; the last good parameters stay in use, and the law never stops (a frame
  that fails the CRC stops the motors as every corrupt frame does, and the law resumes with the
  next command).
"""
from __future__ import annotations

import math
import re
import struct

import numpy as np
import pytest

from nhgen.nxt import protocol as P
from nhgen.nxt.app import load_app
from nhgen.nxt.cascade_link import run_cascade_link
from nhgen.nxt.hostsim import HostSim, LockStepClock
from nhgen.nxt.link import Link, LinkError
from nhgen.runtime import load_bundle, load_mirror

DURATION = 3.0          # s of simulated time: 300 control steps, 6 outer updates
CANDIDATES = 16
#: Gauss-Newton steps at the first update of the default-method runs here: with the default
#: (FIRST_ITERATIONS) the line ITSE goes to the corner of the search box, where the transient at
#: 0.5 s drives the yaw rate to ~300 rad/s at the law's T_lim, a closed loop that amplifies the
#: float32 rounding of the board's law (docs/nxt.md); two steps keep the loop smooth
FIRST_ITERATIONS = 2
#: |log(p_link / p_sim)| bound of the Gauss-Newton parameters after the first update, and the
#: relative bound of their predicted horizon costs (measured 1.7e-5 and 3e-6; the cost is flat
#: along lambda2 at the last update, so the parameter moves more than the cost; over 20 s on
#: the circle a flat direction moves lambda1 by 0.53, docs/nxt.md)
GN_PARAM_LOG_BOUND = 1e-2
GN_COST_REL = 1e-4
#: |e_link - e_sim| bound, m (justified in docs/nxt.md): the board's law is float32, the
#: simulation's float64; float32 rounds the law's inputs (|x|, |y| < 2 m) to within 1.2e-7 m
#: and the stable closed loop does not grow such a perturbation over 3 s (measured: 1e-8 m)
E_BOUND = 1e-6


def _app():
    # the USV app with the scenario's 10 ms control period and telemetry after every step
    return load_app("usv", period_ms=10, telemetry_period_ms=5)


def _log_steps(log_path, app):
    """(time, params seq in use, stop reason, vars) of every control step, in log order."""
    names = app.manifest()["vars"]
    rows, in_use = [], 0
    for line in log_path.read_text().splitlines():
        parts = line.split()
        if parts[0] == "M":
            in_use = int(parts[2])
        elif parts[0] == "O":
            # O t pwm0 pwm1 pwm2 reason vars...
            bits = np.array([int(h, 16) for h in parts[6:]], dtype=np.uint32)
            assert len(bits) == len(names)
            rows.append((int(parts[1]), in_use, int(parts[5]), dict(zip(names, bits.view(np.float32)))))
    return rows


def _check_law_steps(rows, params_of_seq, law_names, min_steps):
    """Each running track step: f, T, s1, s2, the integrands and the diagnostics equal the float32
    mirror of the generated law with the parameters of the set in use, bit for bit; I1, I2
    advance by the explicit Euler step I + T dI in float32 (the simulation's scheme)."""
    mirror = load_mirror("usv", "tracking_smc")
    st_names = ["x", "y", "psi", "vx", "vy", "omega"]
    tg_names = ["xt", "xt_d1", "xt_d2", "xt_d3", "yt", "yt_d1", "yt_d2", "yt_d3"]
    T = np.float32(0.01)
    prev_running, prev_I, checked = False, None, 0
    for t, seq, reason, v in rows:
        running = reason == 0
        if running:
            I_in = (np.array([v["I1_0"], v["I2_0"]], dtype=np.float32) if not prev_running else prev_I)
            p = np.asarray([params_of_seq[seq][n] for n in law_names], dtype=np.float32)
            out = mirror.tracking_law(np.array([[v[n] for n in st_names]], dtype=np.float32), I_in[None, :],
                                      np.array([[v[n] for n in tg_names]], dtype=np.float32), p)
            inp, surf, integ, diag = (np.asarray(o, dtype=np.float32)[0] for o in out[:4])
            got = {"input": [v["f"], v["T_z"]], "surfaces": [v["s1"], v["s2"]], "integrands": [v["dI1"], v["dI2"]],
                   "diagnostics": [v[n] for n in ("trk_b", "trk_k1", "trk_k2", "vrx", "vry")]}
            for key, want in (("input", inp), ("surfaces", surf), ("integrands", integ), ("diagnostics", diag)):
                assert (np.array(got[key], dtype=np.float32).view(np.uint32) == want.view(np.uint32)).all(), (t, key)
            I_out = np.array([v["I1"], v["I2"]], dtype=np.float32)
            assert (I_out.view(np.uint32) == (I_in + T * integ).view(np.uint32)).all(), t
            prev_I = I_out
            checked += 1
        prev_running = running
    assert checked >= min_steps


def _run_both(tmp, **settings):
    """The host cascade over the link (the app's host build in lock step) and the pure simulation,
    both with ``settings`` and the cascade's other defaults."""
    from nhgen.cascade.core import simulate

    app = _app()
    sim = HostSim(app, tmp, int(DURATION * 1000) + 500)
    link = Link(sim.url, app.manifest(), port_factory=sim.port_factory, hello_timeout=0.0)
    link.open()
    try:
        report, ser = run_cascade_link(link, LockStepClock(sim), target="line", objective="itse", duration=DURATION,
                                       **settings)
    finally:
        link.close()
        log = sim.finish()
    pure, pser = simulate(target="line", objective="itse", duration=DURATION, **settings)
    return {"app": app, "report": report, "ser": ser, "pure": pure, "pser": pser, "log": log, "link": link}


@pytest.fixture(scope="module")
def cascade(tmp_path_factory):
    """The default method (Gauss-Newton on the compiled prediction, compiled once: build/cascade)."""
    return _run_both(tmp_path_factory.mktemp("nxtcascade"), first_iterations=FIRST_ITERATIONS)


@pytest.fixture(scope="module")
def cascade_es(tmp_path_factory):
    """The candidate search."""
    return _run_both(tmp_path_factory.mktemp("nxtcascade_es"), method="es", candidates=CANDIDATES, seed=0)


def _check_updates_used(run):
    rep = run["report"]
    pe = rep["parameter_evolution"]
    assert rep["updates"] == run["pure"]["updates"] == 6
    assert pe["t"] == run["pure"]["parameter_evolution"]["t"]
    # each one used by the board from the control step after it arrived: the step of its update
    assert pe["outcome"] == ["applied"] * 6
    assert pe["applied_board_ms"] == [u["sent_board_ms"] for u in run["ser"]["updates"]]
    assert rep["refused_updates"] == [] and rep["steps_without_law"] == 0 and rep["failed_updates"] == 0
    assert rep["link"]["gaps"] == 0 and rep["link"]["bad_frames"] == 0


def test_cascade_over_the_link_chooses_the_pure_simulations_parameters_es(cascade_es):
    """The candidate search: the same discrete choice from states within float32 rounding."""
    rep, pure = cascade_es["report"], cascade_es["pure"]
    pe, ppe = rep["parameter_evolution"], pure["parameter_evolution"]
    assert rep["method"] == pure["method"] == "es"
    _check_updates_used(cascade_es)
    for n in rep["tuned"]:
        assert pe[n] == ppe[n], n                               # float64, bit for bit
    # the sets change: the test would notice a board that ignored them
    assert len({tuple(pe[n][i] for n in rep["tuned"]) for i in range(rep["updates"])}) == rep["updates"]


def test_cascade_over_the_link_chooses_the_pure_simulations_parameters_gn(cascade):
    """Gauss-Newton: the first update (the same start) bit for bit; the later ones, from measured
    states that differ by the float32 rounding of the board's law, close in parameters and in
    predicted cost."""
    rep, pure = cascade["report"], cascade["pure"]
    pe, ppe = rep["parameter_evolution"], pure["parameter_evolution"]
    assert rep["method"] == pure["method"] == "gn" and rep["first_iterations"] == FIRST_ITERATIONS
    _check_updates_used(cascade)
    assert pe["iterations"] == ppe["iterations"]
    for n in rep["tuned"]:
        assert pe[n][0] == ppe[n][0], n                         # float64, bit for bit
        dev = np.abs(np.log(np.asarray(pe[n]) / np.asarray(ppe[n])))
        print(f"{n}: max |log(p_link / p_sim)| {dev.max():.3g}")
        assert dev.max() <= GN_PARAM_LOG_BOUND, n
    assert pe["predicted_cost"][0] == ppe["predicted_cost"][0]
    rel = np.abs(np.asarray(pe["predicted_cost"]) / np.asarray(ppe["predicted_cost"]) - 1.0)
    assert rel.max() <= GN_COST_REL, rel
    # the sets change: the test would notice a board that ignored them
    assert len({tuple(pe[n][i] for n in rep["tuned"]) for i in range(rep["updates"])}) >= 4


@pytest.mark.parametrize("run", ["cascade", "cascade_es"])
def test_cascade_over_the_link_tracks_as_the_pure_simulation(run, request):
    run = request.getfixturevalue(run)
    ser, pser = run["ser"], run["pser"]["cascade"]
    assert len(ser["e"]) == len(pser["e"]) == int(round(DURATION / 0.01))
    de = np.abs(ser["e"] - pser["e"])
    du = np.abs(ser["u"] - pser["u"]).max(axis=0) / np.abs(pser["u"]).max(axis=0)
    print(f"\n|e_link - e_sim| max {de.max():.3g} m; states max {np.abs(ser['x'] - pser['x']).max(axis=0)}; "
          f"inputs max relative to their peaks {du}")
    assert de.max() <= E_BOUND
    assert np.abs(ser["x"][:, :2] - pser["x"][:, :2]).max() <= E_BOUND
    assert (du <= 1e-3).all()          # measured 1.1e-4 (gn), 2.7e-5 (es)
    # the loop does track: the error falls by a factor of 5 over the run
    assert ser["e"][-1] < 0.2 * ser["e"][0]
    assert math.isclose(run["report"]["itse"], run["pure"]["cascade"]["cost"]["itse"], rel_tol=1e-5)


@pytest.mark.parametrize("run", ["cascade", "cascade_es"])
def test_board_runs_the_generated_law_with_the_parameters_sent(run, request):
    """Every step of the board's log = the float32 mirror with the set of the last M line (the
    sync of the law's block, then each update): the sets are applied whole, at one step."""
    cascade = request.getfixturevalue(run)
    rep, ser = cascade["report"], cascade["ser"]
    law = load_bundle("usv", "tracking_smc")
    names = list(law.param_names)
    from nhgen.cascade.core import setup
    B, *_ = setup("line", rate=100.0, duration=DURATION)
    base = dict(zip(B.law_names, map(float, B.P["law_params"])))
    params = {}
    rows = _log_steps(cascade["log"], cascade["app"])
    assert not any(r[2] == 0 for r in rows if r[1] == 0)        # no law step before the sync
    seqs = sorted({r[1] for r in rows} - {0})
    assert len(seqs) == 1 + rep["updates"]                      # the sync, then one per update
    params[seqs[0]] = base
    for u in ser["updates"]:
        params[u["seq"]] = dict(base, **{n: float(v) for n, v in zip(rep["tuned"], u["params"])})
    _check_law_steps([r for r in rows if r[1] in params], params, names, min_steps=290)


def test_corrupted_update_is_refused_resent_and_used(tmp_path):
    """The frame of the second update fails the CRC on board: counted, the motors stop for that
    step (reason 3, as for every corrupt frame), the law resumes at the next command from the
    integrals it had, and the host sends the update again as a new message, which the board
    uses from the step it arrives before; every law step is the mirror with the set in use."""
    import serial
    from nhgen.nxt.hostsim import CountingPort
    from nxt_harness import FaultyPort

    app = _app()
    sim = HostSim(app, tmp_path, 1600)
    second = 3 + 1 + 50             # seqs: sync 1, heartbeat 2, update 3, 50 commands, then the second update

    def factory(url):
        sim.port = CountingPort(FaultyPort(serial.serial_for_url(url, timeout=0), {second: "corrupt"}))
        return sim.port

    link = Link(sim.url, app.manifest(), port_factory=factory, hello_timeout=0.0)
    link.open()
    try:
        rep, ser = run_cascade_link(link, LockStepClock(sim), target="line", objective="itse", duration=1.0,
                                    method="es", candidates=8, seed=0)
    finally:
        link.close()
        log = sim.finish()
    pe, rec = rep["parameter_evolution"], ser["updates"][1]
    assert pe["seq"] == [3, second] and pe["outcome"] == ["applied", "applied"]
    assert len(rec["resent_as"]) == 1
    assert pe["applied_board_ms"][1] == rec["sent_board_ms"] + 50         # resent 5 steps later
    assert rep["steps_without_law"] == 1 and not rep["converged"]
    assert any(t.stop_reason == 3 for t in link.telemetry) and link.telemetry[-1].rx_corrupt == 1
    from nhgen.cascade.core import setup
    B, *_ = setup("line", rate=100.0, duration=1.0)
    base = dict(zip(B.law_names, map(float, B.P["law_params"])))
    params = {1: base}
    for u, seq in zip(ser["updates"], (3, rec["resent_as"][0])):
        params[seq] = dict(base, **{n: float(v) for n, v in zip(rep["tuned"], u["params"])})
    rows = _log_steps(log, app)
    assert {r[1] for r in rows} - {0} == set(params)
    running = [r for r in rows if r[2] == 0]
    _check_law_steps([r for r in rows if r[1] in params], params, list(load_bundle("usv", "tracking_smc").param_names),
                     min_steps=95)
    # after the stop the law resumed from the integrals it had, not from the surface start
    i = next(k for k, r in enumerate(rows) if r[2] == 3)
    assert rows[i + 1][2] == 0 and rows[i + 1][3]["I1_0"] == rows[i - 1][3]["I1"]
    assert len(running) == 100 - 1


# ------------------------------------------------------------------ refusals on board
class Board:
    """The USV app's host build in lock step, in track mode at a fixed state and target."""

    def __init__(self, tmp):
        self.app = _app()
        self.sim = HostSim(self.app, tmp, 3000)
        self.link = Link(self.sim.url, self.app.manifest(), port_factory=self.sim.port_factory, hello_timeout=0.0)
        self.link.open()
        self.clock = LockStepClock(self.sim)
        self.t = self.clock.start(self.link)
        self.link.hello()
        self.t += 10
        self.clock.run_to(self.t - 5, self.link)
        self.mode = next(m for m in self.app.manifest()["modes"] if m["name"] == "track")
        self.idx = {p["name"]: p["index"] for p in self.app.manifest()["params"]}
        self.frames = []

    def step(self):
        """One control step with a track command; the telemetry of that step."""
        vals = dict(x=0.4, y=0.5, psi=0.5, vx=0.1, vy=0.0, omega=0.0, xt=0.5, xt_d1=0.17, xt_d2=0.0, xt_d3=0.0,
                    yt=0.6, yt_d1=0.1, yt_d2=0.0, yt_d3=0.0, I1_0=0.3, I2_0=0.05)
        self.link.command("track", [vals[n] for n in self.mode["sets"]])
        tel = self.clock.run_to(self.t + 5, self.link)
        snap = next(t for t in reversed(tel) if t.control_ms == self.t)
        self.frames.append(snap)
        self.t += 10
        return snap

    def corrupt_param_set(self, updates):
        self.link.seq += 1
        pl = bytearray(P.encode_payload(P.PARAM_SET, self.link.seq, P.param_body(updates)))
        pl[8] ^= 0x5A                                           # a bit error in the body: the CRC fails
        self.link.port.write(P.frame(bytes(pl)))
        return self.link.seq


def _box(manifest):
    """(lo, hi) of each tuned gain in the app's manifest: the float32 ends of the cascade's search
    box (bounds = "cascade" in models/nxt/usv.toml), checked against nhgen.cascade.core."""
    from nhgen.cascade.core import DEFAULT_TUNED, search_bounds
    box = search_bounds(load_bundle("usv", "tracking_smc", "batch"), DEFAULT_TUNED)
    out = {}
    for p in manifest["params"]:
        if p.get("block") == "P_trk" and p["field"] in DEFAULT_TUNED:
            lo, hi = box[DEFAULT_TUNED.index(p["field"])]
            # the box's ends in float32 (nhgen.nxt.app.f32_bounds)
            assert np.float32(p["lo"]) == np.float32(lo) and np.float32(p["hi"]) == np.float32(hi), p
            assert p["bounds"] == "the cascade's search box of usv/tracking_smc"
            out[p["field"]] = (p["lo"], p["hi"])
    assert set(out) == set(DEFAULT_TUNED)
    return out


def test_app_bounds_are_the_cascades_search_box():
    from nhgen.cascade.core import BOX_FACTOR
    box = _box(_app().manifest())
    nominal = load_bundle("usv", "tracking_smc").params()
    for n, (lo, hi) in box.items():
        assert math.isclose(lo, nominal[n] / BOX_FACTOR, rel_tol=1e-7), n
        assert math.isclose(hi, nominal[n] * BOX_FACTOR, rel_tol=1e-7), n


@pytest.fixture(scope="module")
def refusals(tmp_path_factory):
    b = Board(tmp_path_factory.mktemp("nxtrefuse"))
    lam = b.idx["lambda1"]
    box = _box(b.app.manifest())
    lo1, hi1 = box["lambda1"]
    out = {"board": b, "cases": {}, "box": box}
    for _ in range(3):
        b.step()
    good = b.link.send_params({"lambda1": 2.0})
    out["good"] = (good, b.step())
    host_seq = b.link.seq
    with pytest.raises(LinkError, match=re.escape(f"--set lambda1: {2 * hi1:.9g} is outside its bounds "
                                                  f"[{lo1:.9g}, {hi1:.9g}]")):
        b.link.send_params({"lambda1": 2 * hi1})                # refused on the host: nothing sent
    out["host_check_sent_nothing"] = b.link.seq == host_seq
    nan = struct.pack("<f", math.nan)
    cases = {
        "corrupt": lambda: b.corrupt_param_set([(lam, 3.0)]),
        "index": lambda: b.link.send_raw(P.PARAM_SET, P.param_body([(lam, 3.0), (250, 1.0)])),
        "bounds": lambda: b.link.send_params({"kr": 1.0, "lambda1": 2 * hi1}, check=False),
        "nan": lambda: b.link.send_raw(P.PARAM_SET, struct.pack("<BB", 1, lam) + nan),
        "malformed": lambda: b.link.send_raw(P.PARAM_SET, struct.pack("<BB", 2, lam) + struct.pack("<f", 3.0)),
        # one float32 above the box's upper end of Phi1 (the end itself is accepted below)
        "above": lambda: b.link.send_raw(P.PARAM_SET, struct.pack("<BBf", 1, b.idx["Phi1"], np.nextafter(
            np.float32(box["Phi1"][1]), np.float32(np.inf)))),
        # one float32 below the box's lower end of Phi2
        "below": lambda: b.link.send_raw(P.PARAM_SET, struct.pack("<BBf", 1, b.idx["Phi2"], np.nextafter(
            np.float32(box["Phi2"][0]), np.float32(0)))),
    }
    for name, send in cases.items():
        before = b.frames[-1]
        seq = send()
        snaps = [b.step() for _ in range(3)]
        out["cases"][name] = (seq, before, snaps)
    last = b.link.send_params({"lambda1": hi1, "Phi1": box["Phi1"][1]})      # both at the box's upper ends
    out["last"] = (last, b.step())
    for _ in range(2):
        b.step()
    b.link.close()
    out["log"] = b.sim.finish()
    return out


REFUSAL = {"index": (2, 1), "bounds": (4, 1), "nan": (3, 0), "malformed": (1, 0), "above": (4, 0),
           "below": (4, 0)}   # reason, entry


@pytest.mark.parametrize("case", sorted(REFUSAL))
def test_bad_param_set_is_refused_reported_and_the_law_runs_on(refusals, case):
    seq, before, snaps = refusals["cases"][case]
    good_seq = refusals["good"][0]
    reason, entry = REFUSAL[case]
    t = snaps[0]
    assert (t.refused_seq, t.refusal, t.refused_entry) == (seq, reason, entry)
    assert t.refusals == before.refusals + 1
    assert all(s.param_seq == good_seq for s in snaps)         # the last good parameters stay in use
    assert all(s.running and s.stop_reason == 0 and s.mode == 4 for s in snaps)    # never stopped
    assert t.rx_corrupt == before.rx_corrupt


def test_corrupt_param_set_is_refused_and_control_continues(refusals):
    seq, before, snaps = refusals["cases"]["corrupt"]
    good_seq = refusals["good"][0]
    assert snaps[0].rx_corrupt == before.rx_corrupt + 1        # counted as corrupt ...
    assert snaps[0].stop_reason == 3 and not snaps[0].running  # ... and stops that step, as every corrupt frame
    assert snaps[0].refused_seq != seq
    assert all(s.param_seq == good_seq for s in snaps)         # nothing of it applied
    assert snaps[-1].running and snaps[-1].stop_reason == 0    # the next commands run the law again


def test_host_checks_bounds_before_sending(refusals):
    assert refusals["host_check_sent_nothing"]


def test_refusals_keep_the_last_good_parameters_in_every_law_step(refusals):
    """Bit for bit, every running step before the last update ran lambda1 = 2.0 (the good set),
    none the values of the refused sets (3.0, twice the box's upper end, kr = 1.0, Phi1 just above
    its box, Phi2 just below), and the last update (lambda1 and Phi1 at the box's upper ends) is
    used from its step on: the refused sets changed nothing, not even their valid entries."""
    b = refusals["board"]
    good, last = refusals["good"][0], refusals["last"][0]
    assert refusals["good"][1].param_seq == good and refusals["last"][1].param_seq == last
    law_names = list(load_bundle("usv", "tracking_smc").param_names)
    p_trk = dict(next(p for p in b.app.params if p["var"] == "P_trk")["fields"])
    box = refusals["box"]
    params = {0: p_trk, good: dict(p_trk, lambda1=2.0), last: dict(p_trk, lambda1=box["lambda1"][1], Phi1=box["Phi1"][1])}
    rows = _log_steps(refusals["log"], b.app)
    assert {r[1] for r in rows} == {0, good, last}
    ev = [line.split() for line in refusals["log"].read_text().splitlines() if line[0] == "F"]
    assert sorted(int(f[3]) for f in ev) == [1, 2, 3, 4, 4, 4]   # each refusal traced
    _check_law_steps(rows, params, law_names, min_steps=15)


def test_f32_key_orders_floats_as_the_reals():
    """The keys of the NXT's bounds check (nh_f32_key) order float32 values as numpy does."""
    from nhgen.nxt.app import f32_key
    rng = np.random.default_rng(1)
    a = (rng.standard_normal(3000) * 10.0 ** rng.integers(-40, 38, 3000)).astype(np.float32)
    a = np.concatenate([a[np.isfinite(a)], np.float32([0.0, -0.0, 1e-45, -1e-45, 3.4028235e38, -3.4028235e38])])
    keys = np.array([f32_key(float(v)) for v in a], dtype=np.uint64)
    i, j = rng.integers(0, len(a), (2, 20000))
    assert ((keys[i] < keys[j]) == (a[i] < a[j])).all() and ((keys[i] == keys[j]) == (a[i] == a[j])).all()


# ------------------------------------------------------------------ bad input, one line, exit code 2
def _bad_input(case):
    """(argv, expected error text) of each bad-input case; the bounds from the app's manifest."""
    box = _box(_app().manifest())
    (l1lo, l1hi), (krlo, krhi) = box["lambda1"], box["kr"]
    kr_nominal = load_bundle("usv", "tracking_smc").params()["kr"]
    return {
        "set_above_box": (["link", "--port", "loop://", "--app", "usv", "--set", f"lambda1={2 * l1hi:.9g}"],
                          (f"--set lambda1: {2 * l1hi:.9g} is outside its bounds [{l1lo:.9g}, {l1hi:.9g}] "
                           "(the cascade's search box of usv/tracking_smc)")),
        "set_gamma": (["link", "--port", "loop://", "--app", "usv", "--set", "gamma1=1"],
                      "--set gamma1: 1 is outside its bounds"),
        "objective": (["run", "usv-cascade", "--host-sim", "--objective", "fastest"],
                      "--objective: unknown objective 'fastest'"),
        "target": (["run", "usv-cascade", "--host-sim", "--target", "spiral"], "--target: unknown target 'spiral'"),
        "period": (["run", "usv-cascade", "--host-sim", "--outer-period", "0"],
                   "--outer-period: must be a positive number"),
        "method": (["run", "usv-cascade", "--host-sim", "--method", "sqp"], "--method: unknown method 'sqp'"),
        "iterations": (["run", "usv-cascade", "--host-sim", "--iterations", "0"], "--iterations: must be >= 1"),
        "first_iterations": (["run", "usv-cascade", "--host-sim", "--first-iterations", "51"],
                             "--first-iterations: must be an integer in [1, 50], got 51"),
        "no_port": (["run", "usv-cascade"], "--port: give --port URL (a brick) or --host-sim"),
        # a box that holds the nominal value and lies in the declared interval, but leaves the app's
        "bound_app": (["run", "usv-cascade", "--host-sim", "--bound", f"kr={krlo / 2:g},{kr_nominal:g}"],
                      (f"--bound: kr: the search box [{krlo / 2:g}, {kr_nominal:g}] leaves the app's bounds "
                       f"[{krlo:g}, {krhi:g}]")),
        "bound_nominal": (["run", "usv-cascade", "--host-sim", "--bound", f"kr={kr_nominal * 1.25:g},{krhi:g}"],
                          f"--bound: kr: [{kr_nominal * 1.25:g}, {krhi:g}] excludes the nominal value {kr_nominal:g}"),
    }[case]


@pytest.mark.parametrize("case", ["set_above_box", "set_gamma", "objective", "target", "period", "method",
                                  "iterations", "first_iterations", "no_port", "bound_app", "bound_nominal"])
def test_bad_input_is_one_line_exit_2(capsys, tmp_path, case):
    from nhgen.cli import main
    argv, text = _bad_input(case)
    out_json = tmp_path / "r.json"
    code = main(argv + (["--json", str(out_json)] if argv[0] == "run" else []))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and text in err, err
    assert not out_json.exists()


@pytest.mark.arm
def test_cascade_run_replays_bit_for_bit_on_emulated_armv4t(cascade, tmp_path):
    """The recorded inputs of the cascade run, replayed by the host build and by the ARMv4T build
    under qemu-arm: every control step (PWM, stop reason, the bits of every app variable, the
    tracking law's included) equal, and equal to the live run."""
    from types import SimpleNamespace
    from nxt_harness import check_arm_replay_matches_host, parse_log
    run = SimpleNamespace(dir=cascade["log"].parent / "app", tmp=tmp_path, log=cascade["log"])
    check_arm_replay_matches_host(run, parse_log(cascade["log"]), 300)


@pytest.mark.parametrize("method", ["gn", "es"])
def test_run_usv_cascade_host_sim_writes_json_and_plot(tmp_path, capsys, method):
    """`nhgen run usv-cascade --host-sim`: the app's host build in lock step, the JSON and the plot."""
    import json
    from nhgen.cli import main
    js, png = tmp_path / "run.json", tmp_path / "run.png"
    opts = ["--first-iterations", str(FIRST_ITERATIONS)] if method == "gn" else ["--candidates", "8"]
    code = main(["run", "usv-cascade", "--host-sim", "--duration", "0.6", "--method", method, *opts,
                 "--json", str(js), "--plot", str(png), "--quiet"])
    out = capsys.readouterr().out
    assert code == 1 and "NOT converged" in out                 # 0.6 s is too short to reach the tube
    rep = json.loads(js.read_text())
    pe = rep["parameter_evolution"]
    assert rep["lockstep"] and rep["updates"] == 2 and pe["outcome"] == ["applied", "applied"]
    assert rep["method"] == method and rep["horizon_s"] == 3.0
    assert (rep["first_iterations"], rep["candidates"]) == ((FIRST_ITERATIONS, None) if method == "gn" else (None, 8))
    assert pe["applied_board_ms"][1] - pe["applied_board_ms"][0] == 500
    assert rep["steps_without_law"] == 0 and rep["link"]["bad_frames"] == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
