"""The predictive cascade of Chapter 5 with its inner law on the NXT (Section 5.1).

The tracking sliding-mode law (3.33)-(3.56) runs on board, in the USV app's mode ``track``
(the generated C of ``usv/tracking_smc``; the integral states I1, I2 of (3.35), (3.44) live on
board).  The host:

* simulates the boat: the generated equations of motion (3.1)-(3.6), (3.8) of ``usv/dynamics``,
  one RK4 step per control period with the board's (f, T) of that step held (the zero-order
  hold of the pure simulation, ``nhgen simulate usv-cascade``);
* sends, every control period, the state and the target (position and its first three
  derivatives, (2.12)) as a ``track`` COMMAND;
* runs the outer layer, :meth:`nhgen.cascade.core.Cascade.update`, every outer period from the
  state and the board's integral states I1, I2 of the telemetry, and sends each new parameter set
  as one PARAM_SET.  The board checks it against its bounds and uses it whole from its next
  control step; a refusal is reported back and the board keeps the last good parameters.

Before the run the whole parameter block of the law is set to the scenario's values (the
board's defaults are the app's limits), so that the board runs the law the host predicts.

With :class:`nhgen.nxt.hostsim.LockStepClock` (the app's host build) the board runs exactly one
control step per host step, and the closed loop is the pure simulation's, with the law in
float32 on board (tests/test_nxt_cascade.py).  With :class:`nhgen.nxt.hostsim.RealTimeClock` (a
brick) the host steps in wall-clock time with the newest telemetry.
"""
from __future__ import annotations

import math
import struct
import time

import numpy as np

from ..errors import ArgumentError
from .link import LinkError, ParamRefused

TRACK_MODE = "track"
#: how long a brick has to confirm the parameter block before the run (s)
SYNC_WAIT_S = 1.0
#: an update neither used nor refused after this many control steps is sent again, as a new message
RESEND_STEPS = 5
MAX_SENDS = 3


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(v)))[0]


def law_block(manifest: dict, names) -> dict:
    """The manifest entries (by field name) of the app's parameter block that holds every
    parameter ``names`` of the law."""
    blocks: dict = {}
    for p in manifest["params"]:
        if p.get("block") is not None:
            blocks.setdefault(p["block"], {})[p.get("field")] = p
    for fields in blocks.values():
        if set(names) <= set(fields):
            return {n: fields[n] for n in names}
    raise ArgumentError("--app", f"app {manifest.get('app')!r} has no parameter block with the tracking law's "
                                 f"parameters ({', '.join(names)}): deploy an app with the usv/tracking_smc law")


class HostPlant:
    """The simulated boat on the host: the generated (3.1)-(3.6), (3.8) at nominal parameters,
    RK4 over one control period with the input held (the pure simulation's scheme)."""

    def __init__(self, x0, dt: float):
        from .. import runtime

        self.dyn = runtime.load_bundle("usv", "dynamics")
        nominal = self.dyn.params()
        self.p = [nominal[n] for n in self.dyn.param_names]
        self.x = np.asarray(x0, dtype=float).copy()
        self.dt = dt

    def _f(self, x, u):
        d, st = self.dyn.module.rhs(list(x), list(u), self.p)
        return np.asarray(d, dtype=float)

    def step(self, u) -> None:
        x, h = self.x, self.dt
        k1 = self._f(x, u)
        k2 = self._f(x + h / 2 * k1, u)
        k3 = self._f(x + h / 2 * k2, u)
        k4 = self._f(x + h * k3, u)
        self.x = x + h / 6 * (k1 + 2.0 * (k2 + k3) + k4)


def prepare_cascade(man: dict, target: str = "line", objective: str = "itse", horizon: float = 3.0,
                    outer_period: float = 0.5, duration: float | None = None, candidates: int = 32, seed: int = 0,
                    bounds: dict | None = None, lockstep: bool = False, max_steps: int = 100000,
                    method: str = "gn", iterations: int = 2, first_iterations: int | None = None) -> dict:
    """Every check of a cascade run against an app manifest, before any port is opened: the app's
    mode ``track``, telemetry and control period, the cascade's settings (nhgen.cascade.core:
    ``method`` "gn" Gauss-Newton with ``iterations`` steps per update and ``first_iterations`` at
    the first, or "es" the candidate search with ``candidates`` sets) and its search box within
    the app's bounds.  Returns what :func:`run_cascade_link` needs (the compiled prediction of
    "gn" included, so that no port waits on the compiler)."""
    from .. import runtime
    from ..cascade.core import DEFAULT_TUNED, Cascade, setup

    mode = next((m for m in man["modes"] if m["name"] == TRACK_MODE), None)
    if mode is None:
        raise ArgumentError("--app", f"app {man.get('app')!r} has no {TRACK_MODE} mode (modes: "
                                     + ", ".join(m["name"] for m in man["modes"]) + ")")
    period_ms = int(man["period_ms"])
    B, x0, I0, eps = setup(target, rate=1000.0 / period_ms, duration=duration)
    if abs(B.dt * 1000.0 - period_ms) > 1e-9:
        raise ArgumentError("--app", f"the app's control period {period_ms} ms is not the scenario's")
    if B.nsteps > max_steps:
        raise ArgumentError("--duration", f"{B.nsteps} control steps exceed the limit of {max_steps}")
    C = Cascade(B, objective, eps, horizon, outer_period, DEFAULT_TUNED, bounds, candidates, seed, method=method,
                iterations=iterations, first_iterations=first_iterations)
    law_names = list(B.law_names)
    block = law_block(man, law_names)
    # the cascade's search box must lie within the board's bounds, or the board would refuse it
    for n, (lo, hi) in zip(C.tuned, C.bounds):
        b = block[n]
        if b.get("lo") is not None and not (b["lo"] <= _f32(lo) and _f32(hi) <= b["hi"]):
            raise ArgumentError("--bound", f"{n}: the search box [{lo:g}, {hi:g}] leaves the app's bounds "
                                           f"[{b['lo']:g}, {b['hi']:g}] ({b.get('bounds', 'manifest')})")
    law_fn = runtime.load_bundle(B.sc["model"], B.sc["controller"]).function("tracking_law")
    target_names = next(a["symbols"] for a in law_fn.spec["inputs"] if a["name"] == "target")
    state_names = list(B.P["states"])
    known = set(state_names) | set(target_names) | {"I1_0", "I2_0"}
    unknown = [n for n in mode["sets"] if n not in known]
    if unknown:
        raise ArgumentError("--app", f"mode {TRACK_MODE} sets {', '.join(unknown)}, which the host cannot send")
    for n in ("f", "T_z", "I1", "I2"):
        if n not in man["telemetry"]:
            raise ArgumentError("--app", f"the app's telemetry lacks {n!r} (needed by the host cascade)")
    if lockstep and int(man.get("telemetry_period_ms", 50)) > period_ms // 2:
        raise ArgumentError("--app", f"lock step needs telemetry after every control step: the app's telemetry "
                                     f"period {man.get('telemetry_period_ms')} ms is above half its control "
                                     f"period {period_ms} ms")
    return {"B": B, "x0": x0, "I0": I0, "eps": eps, "C": C, "law_names": law_names, "block": block, "mode": mode,
            "period_ms": period_ms, "target_names": target_names, "state_names": state_names,
            "target": target, "objective": objective, "seed": seed, "method": method}


def run_cascade_link(link, clock, target: str = "line", objective: str = "itse", horizon: float = 3.0,
                     outer_period: float = 0.5, duration: float | None = None, candidates: int = 32, seed: int = 0,
                     bounds: dict | None = None, progress=None, prepared: dict | None = None, method: str = "gn",
                     iterations: int = 2, first_iterations: int | None = None):
    """The host cascade against the inner law on the NXT over ``link``; ``clock`` steps the board
    (nhgen.nxt.hostsim).  ``prepared``: the result of :func:`prepare_cascade` (else made here with
    these settings, as :func:`nhgen.cascade.core.simulate` takes them).
    Returns the report (JSON-ready) and the series."""
    man = link.manifest
    if prepared is None:
        prepared = prepare_cascade(man, target, objective, horizon, outer_period, duration, candidates, seed,
                                   bounds, clock.lockstep, method=method, iterations=iterations,
                                   first_iterations=first_iterations)
    g = prepared
    B, x0, I0, eps, C = g["B"], g["x0"], g["I0"], g["eps"], g["C"]
    law_names, block, mode, period_ms = g["law_names"], g["block"], g["mode"], g["period_ms"]
    target_names, state_names = g["target_names"], g["state_names"]
    target, objective, seed, method = g["target"], g["objective"], g["seed"], g["method"]
    path = B.P["path"]
    dt = B.dt
    plant = HostPlant(x0, dt)

    board_t0 = clock.start(link)
    link.hello()
    t_next = board_t0 + period_ms
    tel = clock.run_to(t_next - period_ms // 2 if clock.lockstep else t_next, link)
    if tel:
        link.seq = max(link.seq, tel[-1].last_rx_seq)

    pending: dict[int, dict] = {}           # seq -> record of a PARAM_SET awaiting its outcome
    refusals: list[dict] = []
    sync = {n: float(v) for n, v in zip(law_names, C.base)}
    seq_sync = link.send_params({block[n]["name"]: v for n, v in sync.items()})
    pending[seq_sync] = {"kind": "sync", "t": None, "seq": seq_sync}
    # heartbeats until the board confirms the sync: one control period in lock step, at most
    # SYNC_WAIT_S of a brick's time
    for _ in range(1 if clock.lockstep else max(1, int(SYNC_WAIT_S * 1000 / period_ms))):
        link.heartbeat()
        t_next += period_ms
        tel = clock.run_to(t_next - period_ms // 2 if clock.lockstep else t_next, link)
        _outcomes(link, tel, pending, refusals, None)
        if "outcome" in pending[seq_sync]:
            break
    if pending[seq_sync].get("outcome") != "applied":
        raise LinkError(f"the NXT did not take the law's parameter block (seq {seq_sync}): "
                        + (refusals[-1]["text"] if refusals else "no confirmation"))

    ts, xs, us, es, Is = [], [], [], [], []
    updates = []
    I = np.asarray(I0, dtype=float)
    stopped_steps = 0
    t_wall = time.perf_counter()
    for k in range(B.nsteps):
        t = k * dt
        board_t = t_next + k * period_ms        # the board's control step of this host step
        if k % C.o_steps == 0:
            rec = C.update(plant.x.copy(), I.copy(), t)
            names = {block[n]["name"]: float(v) for n, v in zip(C.tuned, rec["params"])}
            seq = link.send_params(names)
            rec = dict(rec, seq=seq, sent_board_ms=board_t)
            updates.append(rec)
            pending[seq] = {"kind": "update", "t": t, "seq": seq, "record": rec, "names": names,
                            "sent_ms": board_t, "sends": 1}
        for p in list(pending.values()):    # unconfirmed (lost or corrupted on the way): send again
            if p["kind"] == "update" and "outcome" not in p and not p.get("superseded") \
                    and p["record"] is updates[-1] \
                    and board_t - p["sent_ms"] >= RESEND_STEPS * period_ms and p["sends"] < MAX_SENDS:
                p["superseded"] = True
                rec = p["record"]
                seq = link.send_params(p["names"])
                rec.setdefault("resent_as", []).append(seq)
                pending[seq] = dict(p, seq=seq, sent_ms=board_t, sends=p["sends"] + 1, superseded=False)
        tgt = [float(v) for v in path(t)]
        # I1_0, I2_0: the integrals the board (re)starts the mode with, the newest the host has
        # (the surface start, then the board's own of the step before): after a stop (a corrupt
        # frame) the law resumes from where it was, not from the start
        vals = dict(zip(state_names, plant.x.tolist())) | dict(zip(target_names, tgt)) | \
            {"I1_0": float(I[0]), "I2_0": float(I[1])}
        link.command(TRACK_MODE, [vals[n] for n in mode["sets"]])
        tel = clock.run_to(board_t + (period_ms // 2 if clock.lockstep else 0), link)
        _outcomes(link, tel, pending, refusals, board_t)
        snap = _snapshot(link, tel, board_t, clock.lockstep)
        if snap is None or not snap.running or snap.mode != mode["id"]:
            stopped_steps += 1
            u = (0.0, 0.0)
        else:
            u = (snap.values["f"], snap.values["T_z"])
            I = np.array([snap.values["I1"], snap.values["I2"]], dtype=float)
        px, py = path.position(t)
        ts.append(t); xs.append(plant.x.copy()); us.append(u); Is.append(I.copy())
        es.append(math.hypot(plant.x[0] - px, plant.x[1] - py))
        plant.step(u)
        if progress is not None:
            progress(k + 1, B.nsteps)
    link.stop()
    clock.run_to(t_next + B.nsteps * period_ms + period_ms, link)
    wall = time.perf_counter() - t_wall
    for p in pending.values():              # the outcome of each update: its last send's
        if p["kind"] == "update" and (not p.get("superseded") or "outcome" in p):
            p["record"]["outcome"] = p.get("outcome", "unconfirmed")
            p["record"]["applied_board_ms"] = p.get("at_ms")

    ts, es, us = np.array(ts), np.array(es), np.array(us, dtype=float)
    hold = float(B.P["hold"])
    last = ts >= ts[-1] - hold
    solve = np.array([u["solve_time_s"] for u in updates])
    report = {
        "scenario": f"usv-cascade over the NXT link, {target} {objective}", "target": target, "objective": objective,
        "app": man.get("app"), "control_period_s": dt, "horizon_s": C.h_steps * dt, "outer_period_s": C.o_steps * dt,
        "duration_s": B.nsteps * dt, "method": method, "iterations": C.iterations if method == "gn" else None,
        "first_iterations": C.first_iterations if method == "gn" else None,
        "candidates": C.N if method == "es" else None, "seed": seed, "tuned": list(C.tuned),
        "bounds": {n: list(map(float, b)) for n, b in zip(C.tuned, C.bounds)},
        "lockstep": bool(clock.lockstep),
        "parameter_evolution": {
            "t": [u["t"] for u in updates], "seq": [u["seq"] for u in updates],
            "outcome": [u.get("outcome") for u in updates],
            "applied_board_ms": [u.get("applied_board_ms") for u in updates],
            "predicted_cost": [u["predicted_cost"] for u in updates],
            "iterations": [u["iterations"] for u in updates],
            "solve_time_ms": [1e3 * u["solve_time_s"] for u in updates],
            "failed": [u["failed"] for u in updates],
            **{n: [float(u["params"][j]) for u in updates] for j, n in enumerate(C.tuned)}},
        "updates": len(updates), "failed_updates": int(sum(u["failed"] for u in updates)),
        "refused_updates": refusals,
        "solve_time_ms": {"median": 1e3 * float(np.median(solve)), "p99": 1e3 * float(np.percentile(solve, 99)),
                          "max": 1e3 * float(np.max(solve))},
        "itse": float(np.sum(dt * ts * es * es)),
        "tracking_error_final_m": float(es[-1]), "tracking_error_max_hold_m": float(np.max(es[last])),
        "tracking_error_rms_m": float(np.sqrt(np.mean(es * es))), "tracking_tolerance_m": eps, "hold_s": hold,
        "converged": bool(np.all(es[last] <= eps)) and stopped_steps == 0,
        "steps_without_law": stopped_steps, "wall_time_s": wall,
        "link": {"telemetry_frames": len(link.telemetry), "gaps": link.gaps, "bad_frames": link.bad_frames,
                 "messages_sent": len(link.sent)},
    }
    series = {"t": ts, "x": np.array(xs), "u": us, "e": es, "I": np.array(Is), "updates": updates,
              "target": np.array([path.position(t) for t in ts]), "tuned": C.tuned, "eps": eps,
              "nominal": {n: float(v) for n, v in zip(C.tuned, C.nominal)}}
    return report, series


def _outcomes(link, tel, pending, refusals, board_t) -> None:
    """The outcome of every pending PARAM_SET that these telemetry frames decide."""
    for t in tel:
        for seq, p in pending.items():
            if "outcome" in p:
                continue
            res = link.param_outcome(seq, t)
            if isinstance(res, ParamRefused):
                p["outcome"] = "refused"
                refusals.append({"seq": seq, "t": p["t"], "reason": res.reason, "text": str(res)})
                link.refused.append((seq, res.reason, None))
            elif res == "applied":
                p["outcome"] = "applied"
                p["at_ms"] = t.control_ms
                link.confirmed.append((seq, {}))


def _snapshot(link, tel, board_t, lockstep):
    """The telemetry of the board's control step at ``board_t`` (lock step), or the newest."""
    if lockstep:
        for t in reversed(tel):
            if t.control_ms == board_t:
                return t
        return None
    return link.telemetry[-1] if link.telemetry else None
