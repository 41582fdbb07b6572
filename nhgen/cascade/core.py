"""Predictive sliding-mode cascade (thesis Chapter 5, Section 5.1): an outer receding-horizon layer
that chooses parameters of the inner tracking SMC law (3.33)-(3.56).

Inner loop: the generated ``usv/tracking_smc`` law (batched backend), unchanged, at the control
rate of the scenario (zero-order hold, one RK4 step of the generated ``usv/dynamics`` rhs per
control period, integral states I1, I2 of (3.35), (3.44) advanced with their integrands held):
the discretisation of :class:`nhgen.study.engine.Batch`, whose bundle loading and law calls are
reused here.

Outer loop: every ``outer_period`` seconds, from the current state, integral states and time,
``N`` candidate parameter sets (lambda1, lambda2, Phi1, Phi2, kr by default) are stepped at once
over ``horizon`` seconds by :func:`rollout` (the prediction model *is* the closed loop: the same
generated law and plant, one row per candidate) and scored with the chosen objective; the best
set is applied until the next update.  Candidates: a (1+lambda) evolution strategy in log space,
warm-started from the previous choice (always candidate 0, so an update never does worse than
keeping the parameters on the prediction), the nominal gains (candidate 1), a coordinate pattern
(each parameter times/divided by exp(sigma)) and seeded Gaussian samples; sigma grows after an
improving update and shrinks otherwise.

Objectives over the horizon, e the distance from (x, y) to the target in m, left Riemann sums
at the control instants:

* ``itse``: ITSE, int t e^2 dt (t the absolute time, so the receding sums add up to the run's);
* ``time``: time outside the tube e <= eps (the scenario's tracking tolerance), smoothed with a
  logistic of width eps/4, plus 1 % of the smoothed distance outside the tube in tube widths
  (softplus), so that candidates that all stay outside over the horizon are still ranked;
* ``energy``: int (f^2 + T^2) dt subject to the predicted error at the horizon end being no larger
  than max(eps, that of the nominal gains from the same state) (infeasible candidates lose).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..errors import ArgumentError

OBJECTIVES = ("itse", "time", "energy")
TARGETS = ("line", "circle")
#: default decision variables: surface bandwidths, boundary layers, reference gain
DEFAULT_TUNED = ("lambda1", "lambda2", "Phi1", "Phi2", "kr")
#: default search box around the nominal value, as factors (within the declared interval)
BOX_FACTOR = 10.0
MAX_HORIZON_S = 10.0
#: Gauss-Newton steps at the first outer update (later updates take `iterations`)
FIRST_ITERATIONS = 10
MAX_CANDIDATES = 512
TIME_PULL = 0.01          # weight of the distance-outside term of the minimum-time objective
#: minimum energy: the predicted end error may be at most max(this fraction of the tube, the nominal gains')
ENERGY_END_FRACTION = 0.5


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def time_indicator(e, eps, pull=TIME_PULL):
    """Smoothed indicator of e > eps (logistic of width eps/4) plus ``pull`` times the softplus-smoothed
    distance outside the tube in tube widths: the integrand of the minimum-time objective."""
    w = eps / 4.0
    z = (e - eps) / w
    return _sigmoid(z) + pull * w / eps * np.logaddexp(0.0, z)


def declared_interval(law_b, name):
    """(lo, hi, lo_closed, hi_closed) of a gain from the manifest's symbols (the controller file)."""
    sym = law_b.symbols.get(name)
    if sym is None or sym.get("kind") != "gain":
        gains = [n for n in law_b.param_names if law_b.symbols.get(n, {}).get("kind") == "gain"]
        raise ArgumentError("--tune", f"{name!r} is not a gain of {law_b.name} (gains: {', '.join(gains)})")
    lo, hi, lc, hc = sym["interval"]
    return (-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi), bool(lc), bool(hc))


def _inside(v, iv):
    lo, hi, lc, hc = iv
    return (v >= lo if lc else v > lo) and (v <= hi if hc else v < hi)


def search_bounds(law_b, tuned, overrides=None):
    """Search box of each tuned gain: the override ``(lo, hi)`` or [nominal/10, 10 nominal], checked
    to lie inside the gain's declared interval and to contain its nominal value."""
    overrides = dict(overrides or {})
    for k in overrides:
        if k not in tuned:
            raise ArgumentError("--bound", f"{k} is not a tuned parameter (tuned: {', '.join(tuned)})")
    nominal = law_b.params()
    out = []
    for n in tuned:
        iv = declared_interval(law_b, n)
        v = nominal[n]
        lo, hi = overrides.get(n, (v / BOX_FACTOR, v * BOX_FACTOR))
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ArgumentError("--bound", f"{n}: expected finite LO < HI, got {lo:g},{hi:g}")
        if not (_inside(lo, iv) and _inside(hi, iv)):
            raise ArgumentError("--bound", f"{n}: [{lo:g}, {hi:g}] leaves the declared interval of {n} "
                                           f"({iv[0]:g}, {iv[1]:g})")
        if lo <= 0:        # the search is in log space
            raise ArgumentError("--bound", f"{n}: the search needs LO > 0, got {lo:g}")
        if not lo <= v <= hi:
            raise ArgumentError("--bound", f"{n}: [{lo:g}, {hi:g}] excludes the nominal value {v:g}")
        out.append((lo, hi))
    return np.array(out)


def rollout(B, x, I, t0, lp, nsteps, eps, want=False, dt=None):
    """Step ``len(lp)`` closed loops of the generated law and plant from (x, I) at time t0 for
    ``nsteps`` control periods (scheme of :class:`nhgen.study.engine.Batch`) and accumulate the
    objectives.  ``lp`` (N, q) law parameter vectors; x (n,) or (N, n); I (n_int,) or (N, n_int).
    ``dt`` the step (default the control period; a coarser step is a cheaper, approximate prediction).
    Returns a dict of per-row costs, final states, and with ``want`` the sampled series."""
    from ..sim.generic import windup

    P = B.P
    dt = B.dt if dt is None else dt
    N = lp.shape[0]
    x = np.array(np.broadcast_to(x, (N, B.n)), dtype=float)
    I = np.array(np.broadcast_to(I, (N, P["n_int"])), dtype=float)
    lim = P["limits"]
    fx, fy = P["follows"]
    itse = np.zeros(N); tout = np.zeros(N); energy = np.zeros(N); emax = np.zeros(N)
    ok = np.ones(N, dtype=bool)
    h2, h6 = dt / 2.0, dt / 6.0
    series = {"t": [], "x": [], "u": [], "e": [], "s": []} if want else None
    for k in range(nsteps):
        t = t0 + k * dt
        out = B._law(x, I, B.target(t), lp)
        u, s, status = out[B.i_input], out[B.i_surf], out[-1]
        integrand = out[B.i_int]
        if lim is not None:     # propeller limits on the plant, integrals held in windup (as nhgen.sim.generic)
            integrand = np.where(windup(u, s, integrand, lim), 0.0, integrand)
            u = np.clip(u, -lim, lim)
        px, py = P["path"].position(t)
        e = np.hypot(x[:, fx] - px, x[:, fy] - py)
        with np.errstate(all="ignore"):
            ok &= (status != 2) & np.isfinite(u).all(axis=1) & np.isfinite(e)
            itse += dt * t * e * e                                        # ITSE
            tout += dt * time_indicator(e, eps)                          # smoothed time outside
            energy += dt * np.sum(u * u, axis=1)                          # int f^2 + T^2 dt
            np.maximum(emax, e, out=emax)
        if want:
            series["t"].append(t); series["x"].append(x.copy()); series["u"].append(u.copy())
            series["e"].append(e.copy()); series["s"].append(np.array(s, dtype=float))
        with np.errstate(all="ignore"):        # RK4 over one control period, input held (zero-order hold)
            k1 = B._f(x, u, P["pvec_arr"])
            k2 = B._f(x + h2 * k1, u, P["pvec_arr"])
            k3 = B._f(x + h2 * k2, u, P["pvec_arr"])
            k4 = B._f(x + dt * k3, u, P["pvec_arr"])
            x = x + h6 * (k1 + 2.0 * (k2 + k3) + k4)
            I = I + dt * integrand
            ok &= np.isfinite(x).all(axis=1) & (np.abs(x).max(axis=1) < 1e6)
    t_end = t0 + nsteps * dt
    px, py = P["path"].position(t_end)
    e_end = np.hypot(x[:, fx] - px, x[:, fy] - py)
    bad = ~ok | ~np.isfinite(e_end)
    res = {"itse": np.where(bad, np.inf, itse), "time": np.where(bad, np.inf, tout),
           "energy": np.where(bad, np.inf, energy), "e_end": np.where(bad, np.inf, e_end),
           "e_max": np.where(bad, np.inf, emax), "x": x, "I": I, "ok": ~bad}
    if want:
        res["series"] = {k: np.array(v) for k, v in series.items()}
    return res


def setup(target, rate=None, duration=None, root=None, saturate=False):
    """The Chapter 3 tracking scenario of ``target`` (models/scenarios/usv_track_<target>.toml)
    prepared for the batched backend: (Batch, initial state, initial integrals, tolerance).  With
    ``saturate``, usv_track_<target>_saturated.toml: the propeller limits on the plant and in the law."""
    from .. import project
    from ..sim.generic import load_scenario, prepare, surface_integrals
    from ..study.engine import Batch

    if target not in TARGETS:
        raise ArgumentError("--target", f"unknown target {target!r} (known: {', '.join(TARGETS)})")
    file = project.current().scenarios / f"usv_track_{target}{'_saturated' if saturate else ''}.toml"
    sc = load_scenario(file)
    if duration is not None:
        sc["duration"] = float(duration)
    if rate is not None:
        sc["rate"] = float(rate)
    P = prepare(sc)
    P["pvec_arr"] = np.asarray(P["pvec"], dtype=float)
    B = Batch(sc, P, root=root)
    x0 = np.asarray(P["x0"], dtype=float)
    I0 = np.zeros(P["n_int"])
    if P["integrals_start"] == "surface":     # s1 = s2 = 0 at the start, (3.35), (3.44), nominal gains
        fixed = dict(P["fixed"], target=tuple(P["path"](0.0)))
        I0 = surface_integrals(lambda I: P["law"](**dict(fixed, state=tuple(x0), integrals=tuple(I),
                                                         params=P["law_params"]))["surfaces"],
                               P["law"], P["n_int"], sc["file"])
    return B, x0, I0, float(P["tracking_tolerance"])


def _steps(value, dt, arg):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ArgumentError(arg, f"must be a positive number of seconds, got {value!r}")
    n = value / dt
    if abs(n - round(n)) > 1e-9 * max(1.0, n) or round(n) < 1:
        raise ArgumentError(arg, f"{value:g} s is not a whole multiple of the control period {dt:g} s")
    return int(round(n))


#: the objectives of each target, as the sections of Chapter 5 list them: (objective, constrained)
CATALOGUE = {"circle": (("itse", False), ("time", False), ("energy", False)),       # Section 5.2
             "line": (("itse", False), ("itse", True), ("time", False))}            # Section 5.3
METHODS = ("gn", "es")
MAX_BLOCKS = 20


def catalogue_text(target):
    return ", ".join(o + (" --constrained" if c else "") for o, c in CATALOGUE[target])


def check_objective(target, objective, constrained=False, saturate=False):
    """One-line error for an objective unknown for the target (the thesis sections' catalogue)."""
    if target not in TARGETS:
        raise ArgumentError("--target", f"unknown target {target!r} (known: {', '.join(TARGETS)})")
    if objective not in OBJECTIVES:
        raise ArgumentError("--objective", f"unknown objective {objective!r} for the {target} target "
                                           f"(known: {catalogue_text(target)})")
    if (objective, bool(constrained)) not in CATALOGUE[target]:
        raise ArgumentError("--objective", f"{objective}{' --constrained' if constrained else ''} is not an "
                                           f"objective of the {target} target (known: {catalogue_text(target)})")
    if constrained and saturate:
        raise ArgumentError("--constrained", "the input limits are constraints of the outer problem here; "
                                             "--saturate would clip them inside the law already")


class Cascade:
    """The outer predictive layer around the tracking law of a prepared scenario.

    ``method`` "gn": Gauss-Newton steps on the compiled CasADi closed loop (:mod:`.predict`,
    :mod:`.solve`), ``iterations`` per update, the parameters following ``blocks`` blocks over the
    horizon; "es": the batched-numpy candidate search (``candidates`` sets per update).
    ``constrained``: the model's input limits as path constraints of the outer problem."""

    def __init__(self, B, objective, eps, horizon=3.0, outer_period=0.5, tuned=DEFAULT_TUNED, bounds=None,
                 candidates=32, seed=0, predict_period=None, method="gn", blocks=1, iterations=2,
                 constrained=False, compile=True, try_nominal=True, max_horizon=MAX_HORIZON_S,
                 first_iterations=None):
        # first_iterations=None: FIRST_ITERATIONS Gauss-Newton steps at the first update (the
        # same default for simulate(), the host loop over the NXT link and the bench)
        target = B.P["path"].kind
        check_objective(target, objective, constrained, B.P["limits"] is not None)
        if method not in METHODS:
            raise ArgumentError("--method", f"unknown method {method!r} (known: {', '.join(METHODS)})")
        if not (isinstance(horizon, (int, float)) and 0 < horizon <= max_horizon * (1 + 1e-12)):
            raise ArgumentError("--horizon", f"must be in (0, {max_horizon:g}] s, got {horizon!r}")
        self.h_steps = _steps(horizon, B.dt, "--horizon")
        self.o_steps = _steps(outer_period, B.dt, "--outer-period")
        if predict_period is not None:
            _steps(predict_period, B.dt, "--predict-period")
        self.p_dt = B.dt if predict_period is None else predict_period
        self.p_steps = _steps(horizon, self.p_dt, "--horizon")   # whole prediction steps
        self.p_ratio = int(round(self.p_dt / B.dt))
        if not 8 <= candidates <= MAX_CANDIDATES:
            raise ArgumentError("--candidates", f"must be in [8, {MAX_CANDIDATES}], got {candidates}")
        if not (isinstance(blocks, int) and 1 <= blocks <= MAX_BLOCKS and self.p_steps % blocks == 0):
            raise ArgumentError("--blocks", f"must be an integer in [1, {MAX_BLOCKS}] dividing the "
                                            f"{self.p_steps} prediction steps, got {blocks!r}")
        if not (isinstance(iterations, int) and 1 <= iterations <= 50):
            raise ArgumentError("--iterations", f"must be an integer in [1, 50], got {iterations!r}")
        if first_iterations is not None and not (isinstance(first_iterations, int) and 1 <= first_iterations <= 50):
            raise ArgumentError("--first-iterations", f"must be an integer in [1, 50], got {first_iterations!r}")
        if method == "es" and (blocks != 1 or constrained):
            raise ArgumentError("--method", "the candidate search (es) holds one set over the horizon, "
                                            "without constraints")
        self.B, self.objective, self.eps = B, objective, eps
        self.method, self.nb, self.iterations = method, blocks, iterations
        # the first update (the boat at rest before the run) may iterate longer, like a cold-start solve
        self.first_iterations = FIRST_ITERATIONS if first_iterations is None else int(first_iterations)
        self.n_updates = 0
        self.constrained, self.try_nominal = bool(constrained), bool(try_nominal)
        law_b_names = B.law_names
        self.tuned = tuple(tuned)
        self.idx = [law_b_names.index(n) for n in self.tuned]
        from .. import runtime
        law_b = runtime.load_bundle(B.sc["model"], B.sc["controller"], "batch")
        self.bounds = search_bounds(law_b, self.tuned, bounds)
        self.base = np.asarray(B.P["law_params"], dtype=float)
        self.nominal = self.base[self.idx].copy()
        self.current = self.nominal.copy()
        self.N = int(candidates)
        self.rng = np.random.default_rng(seed)
        self.sigma = 0.3
        self.log_lo, self.log_hi = np.log(self.bounds[:, 0]), np.log(self.bounds[:, 1])
        declared = law_b.data.get("limits") or {}
        self.input_limits = np.array([float(declared[f"{n}_max"]) for n in B.P["inputs"]]) \
            if all(f"{n}_max" in declared for n in B.P["inputs"]) else None
        if constrained and self.input_limits is None:
            raise ArgumentError("--constrained", "the model declares no input limits <input>_max")
        self.block_s = self.p_steps * self.p_dt / self.nb
        self.schedule = [(0.0, self.current.copy())]
        self._jets = {}
        self.pred = None
        if method == "gn":
            from .predict import ClosedLoopPrediction
            from .solve import GaussNewton, Objective
            self.pred = ClosedLoopPrediction(B, self.idx, self.p_steps, self.p_dt, self.nb, compile=compile)
            self.obj = Objective(objective, eps, self.p_dt, self.input_limits, constrained, TIME_PULL)
            d = len(self.idx)
            self.gn = GaussNewton(d * self.nb, np.tile(self.log_lo, self.nb), np.tile(self.log_hi, self.nb))
            self.z = np.tile(np.log(self.nominal)[:, None], (1, self.nb))
            self.t_prev = 0.0

    def params_matrix(self, theta):
        lp = np.repeat(self.base[None, :], theta.shape[0], axis=0)
        lp[:, self.idx] = theta
        return lp

    def candidates(self):
        """(N, d) candidate sets: previous choice, nominal, coordinate pattern, Gaussian samples (log space)."""
        d = len(self.tuned)
        c = np.log(self.current)
        rows = [c, np.log(self.nominal)]
        for j in range(d):
            for sgn in (1.0, -1.0):
                r = c.copy(); r[j] += sgn * self.sigma; rows.append(r)
        rows = rows[:self.N]
        extra = self.N - len(rows)
        if extra > 0:
            rows.extend(c + self.sigma * self.rng.standard_normal((extra, d)))
        L = np.clip(np.array(rows), self.log_lo, self.log_hi)
        return np.exp(L)

    def cost(self, pred):
        if self.objective == "energy":
            # feasible: end error no larger than the nominal gains' (candidate 1), or than half the tube
            allowed = max(ENERGY_END_FRACTION * self.eps, float(pred["e_end"][1]))
            return np.where(pred["e_end"] <= allowed * (1 + 1e-9), pred["energy"], np.inf)
        return pred[self.objective]

    def update(self, x, I, t):
        """One outer update from the measured (x, I) at time t; returns a record of the update:
        ``params`` (the set to apply now), ``schedule`` ([(t_start, params)] over the horizon's blocks),
        the predicted costs, ``failed`` and the solve time."""
        if self.method == "gn":
            return self._update_gn(np.asarray(x, dtype=float), np.asarray(I, dtype=float), float(t))
        t_start, c_start = time.perf_counter(), time.thread_time()
        theta = self.candidates()
        pred = rollout(self.B, x, I, t, self.params_matrix(theta), self.p_steps, self.eps, dt=self.p_dt)
        J = self.cost(pred)
        failed = not np.isfinite(J).any()
        if failed:             # no candidate predicted a finite, feasible closed loop: keep the last set
            best, improved = 0, False
        else:
            best = int(np.argmin(J))
            improved = best != 0 and J[best] < J[0] * (1 - 1e-9) if np.isfinite(J[0]) else best != 0
            if not improved:
                best = 0
        self.sigma = float(np.clip(self.sigma * (1.5 if improved else 0.7), 0.02, 0.7))
        self.current = theta[best].copy()
        self.schedule = [(t, self.current.copy())]
        return {"t": t, "params": self.current.copy(), "schedule": list(self.schedule),
                "predicted_cost": float(J[best]) if not failed else None,
                "predicted_cost_keep": float(J[0]) if np.isfinite(J[0]) else None,
                "predicted_cost_nominal": float(J[1]) if np.isfinite(J[1]) else None,
                "iterations": 0, "failed": failed, "solve_time_s": time.perf_counter() - t_start,
                "solve_cpu_time_s": time.thread_time() - c_start}

    # --------------------------------------------------------------- Gauss-Newton ---
    def _jet(self, k):
        """(target jet, target position) at control instant k, memoised (the path's closed form)."""
        v = self._jets.get(k)
        if v is None:
            t = k * self.B.dt
            v = (self.B.P["path"](t), self.B.P["path"].position(t))
            self._jets[k] = v
        return v

    def horizon_data(self, t):
        k0 = int(round(t / self.B.dt))
        ks = [k0 + j * self.p_ratio for j in range(self.p_steps + 1)]
        jets = [self._jet(k) for k in ks]
        TG = np.array([j[0] for j in jets[:-1]]).T
        POS = np.array([j[1] for j in jets]).T
        tk = np.array(ks[:-1], dtype=float) * self.B.dt
        if len(self._jets) > 4 * (self.p_steps + 1) * 4 + 4096:      # bounded memo: drop the past
            for k in [k for k in self._jets if k < k0]:
                del self._jets[k]
        return TG, POS, tk

    def _warm(self, t):
        """The previous blocks shifted to the new horizon (each new block takes the old block that
        covers its midpoint; the last one is repeated)."""
        shift = (t - self.t_prev) / self.block_s
        cols = [min(self.nb - 1, max(0, int(np.floor(shift + j + 0.5)))) for j in range(self.nb)]
        return self.z[:, cols].ravel(order="F")

    def _update_gn(self, x, I, t):
        from .solve import finite, merit

        t_start, c_start = time.perf_counter(), time.thread_time()
        TG, POS, tk = self.horizon_data(t)
        xI0 = np.r_[x, I]
        pp = self.B.P["pvec_arr"]
        d, nb = len(self.idx), self.nb

        def ev(zf, jac=False):
            return self.pred.evaluate(zf.reshape(d, nb, order="F"), xI0, TG, POS, self.base, pp, jac)

        z0 = self._warm(t)
        znom = np.tile(np.log(self.nominal), nb)
        allowed, nom_cost, nom = None, None, None
        if self.objective == "energy" or self.try_nominal:
            nom = ev(znom)
            if self.objective == "energy":
                e_end = float(np.hypot(*nom["D"][:, -1])) if finite(nom) else self.eps
                allowed = max(ENERGY_END_FRACTION * self.eps, e_end)
            if finite(nom):
                nom_cost = self.obj.terms(nom, tk, allowed)
        failed, qp_failed, its = False, False, 0
        z = z0
        p = ev(z, jac=True)
        if not finite(p) and nom is not None and finite(nom):      # the warm start diverges: restart at nominal
            z = znom
            p = ev(z, jac=True)
        keep_cost = None
        if not finite(p):
            failed = True
        else:
            cost, r, Jr, g, Jg = self.obj.terms(p, tk, allowed)
            keep_cost = cost
            c0 = cost
            m_cur = merit(cost, g, c0)
            feasible = not len(g) or np.max(g) <= 0.0
            n_it = self.first_iterations if self.n_updates == 0 else self.iterations
            for it in range(n_it):
                delta = self.gn.step(z, cost, r, Jr, g, Jg)
                if delta is None:
                    qp_failed = it == 0
                    break
                accepted = None
                for alpha in (1.0, 0.5, 0.25):
                    zt = np.clip(z + alpha * delta, self.gn.lo, self.gn.hi)
                    pt = ev(zt)
                    if not finite(pt):
                        continue
                    ct, _, _, gt, _ = self.obj.terms(pt, tk, allowed)
                    mt = merit(ct, gt, c0)
                    if feasible and len(gt) and np.max(gt) > 0.0:
                        continue        # from a feasible point, only feasible steps (the limits hold on the run)
                    if mt < m_cur * (1 - 1e-12):
                        accepted = (alpha, zt, ct, gt, mt)
                        break
                self.gn.mu = max(self.gn.mu / 3.0, 1e-6) if accepted and accepted[0] == 1.0 \
                    else min(self.gn.mu * 4.0, 1e3)
                if accepted is None:
                    break
                its += 1
                _, z, cost, g, m_cur = accepted
                feasible = not len(g) or np.max(g) <= 0.0
                if it < n_it - 1:
                    p = ev(z, jac=True)
                    cost, r, Jr, g, Jg = self.obj.terms(p, tk, allowed)
            failed = qp_failed
            if not failed and nom_cost is not None:   # the nominal gains as a candidate (robustness)
                mn = merit(nom_cost[0], nom_cost[3], c0)
                nom_feasible = not len(nom_cost[3]) or np.max(nom_cost[3]) <= 0.0
                if mn < m_cur * (1 - 1e-12) and (nom_feasible or not feasible):
                    z, cost, g, m_cur = znom, nom_cost[0], nom_cost[3], mn
        if failed:                 # keep the last parameters; the inner law runs on with them
            z = z0
        self.z = z.reshape(d, nb, order="F").copy()
        self.t_prev = t
        self.n_updates += 1
        lo, hi = self.bounds[:, 0], self.bounds[:, 1]     # exp(log(hi)) may round above hi
        self.current = np.clip(np.exp(self.z[:, 0]), lo, hi)
        self.schedule = [(t + j * self.block_s, np.clip(np.exp(self.z[:, j]), lo, hi)) for j in range(nb)]
        viol = None if failed or not len(g) else float(max(0.0, np.max(g)))
        return {"t": t, "params": self.current.copy(), "schedule": list(self.schedule),
                "predicted_cost": None if failed else float(cost),
                "predicted_cost_keep": keep_cost,
                "predicted_cost_nominal": None if nom_cost is None else float(nom_cost[0]),
                "predicted_violation": viol, "iterations": its, "failed": failed,
                "solve_time_s": time.perf_counter() - t_start, "solve_cpu_time_s": time.thread_time() - c_start}


def running_costs(ser, dt, eps):
    """Running integrals of the three objectives over a run's series (left sums, as :func:`rollout`)."""
    from .solve import Objective

    t, e, u = ser["t"], ser["e"], ser["u"]
    phi = Objective("time", eps, dt, time_pull=TIME_PULL).phi(e)
    return {"itse": np.cumsum(dt * t * e * e), "time": np.cumsum(dt * phi),
            "energy": np.cumsum(dt * np.sum(u * u, axis=1))}


def simulate(target="line", objective="itse", horizon=3.0, outer_period=0.5, duration=None, candidates=32,
             seed=0, bounds=None, tuned=DEFAULT_TUNED, progress=None, saturate=False, predict_period=None,
             method="gn", blocks=1, iterations=2, constrained=False, compile=True, first_iterations=None):
    """Run the cascade and the fixed-gain SMC on the same plant; the report and the series.
    ``constrained``: the plant and law without clipping, the input limits as constraints of the
    outer problem (checked on the true run)."""
    check_objective(target, objective, constrained, saturate)
    B, x0, I0, eps = setup(target, duration=duration, saturate=saturate)
    C = Cascade(B, objective, eps, horizon, outer_period, tuned, bounds, candidates, seed, predict_period,
                method=method, blocks=blocks, iterations=iterations, constrained=constrained, compile=compile,
                first_iterations=first_iterations)
    nsteps = B.nsteps
    dt = B.dt
    # fixed-gain SMC (the thesis gains of the controller file) on the same plant
    fixed = rollout(B, x0, I0, 0.0, C.base[None, :], nsteps, eps, want=True)
    x, I = x0[None, :].copy(), I0[None, :].copy()
    updates, parts, applied = [], [], []
    k = 0
    tot = {"itse": 0.0, "time": 0.0, "energy": 0.0}
    ok = True
    while k < nsteps:
        t = k * dt
        rec = C.update(x[0], I[0], t)       # a failed update keeps the last parameters: the inner law runs on
        updates.append(rec)
        end = min(k + C.o_steps, nsteps)
        sched = rec["schedule"]
        for j, (ts, params) in enumerate(sched):
            ks = max(k, int(round(ts / dt)))
            ke = end if j == len(sched) - 1 else min(end, int(round(sched[j + 1][0] / dt)))
            if ke <= ks:
                continue
            applied.append((ks * dt, params))
            seg = rollout(B, x, I, ks * dt, C.params_matrix(params[None, :]), ke - ks, eps, want=True)
            for name in tot:
                tot[name] += float(seg[name][0])
            ok &= bool(seg["ok"][0])
            parts.append(seg["series"])
            x, I = seg["x"], seg["I"]
        k = end
        if progress is not None:
            progress(k, nsteps)
    ser = {key: np.concatenate([p[key][:, 0] for p in parts]) for key in ("x", "u", "e", "s")}
    ser["t"] = np.concatenate([p["t"] for p in parts])
    ser["target"] = np.array([B.P["path"].position(t) for t in ser["t"]])
    fser = {key: fixed["series"][key][:, 0] for key in ("x", "u", "e", "s")}
    fser["t"] = fixed["series"]["t"]
    hold = B.P["hold"]
    cascade_fig = figures(ser, eps, hold, {k: v for k, v in tot.items()})
    fixed_fig = figures(fser, eps, hold, {n: float(fixed[n][0]) for n in tot})
    times = np.array([u["solve_time_s"] for u in updates])
    cpu = np.array([u["solve_cpu_time_s"] for u in updates])
    run_c, run_f = running_costs(ser, dt, eps), running_costs(fser, dt, eps)
    lim = C.input_limits
    report = {
        "scenario": f"usv-cascade {target} {objective}{' constrained' if constrained else ''}",
        "target": target, "objective": objective, "constrained": bool(constrained),
        "method": method, "prediction_backend": None if C.pred is None else C.pred.backend,
        "prediction_backend_note": "batched numpy rollout" if C.pred is None else C.pred.note,
        "blocks": C.nb, "iterations": C.iterations if method == "gn" else None,
        "horizon_s": C.h_steps * dt, "outer_period_s": C.o_steps * dt, "control_period_s": dt,
        "prediction_step_s": C.p_dt, "saturate": saturate,
        "input_limits": None if B.P["limits"] is None else [float(v) for v in B.P["limits"]],
        "model_input_limits": None if lim is None else [float(v) for v in lim],
        "duration_s": nsteps * dt, "candidates": C.N if method == "es" else None, "seed": seed,
        "tuned": list(C.tuned),
        "bounds": {n: list(b) for n, b in zip(C.tuned, C.bounds.tolist())},
        "nominal": {n: float(v) for n, v in zip(C.tuned, C.nominal)},
        "tracking_tolerance_m": eps, "hold_s": hold,
        "cascade": cascade_fig, "fixed_gain_smc": fixed_fig,
        "cost_ratio": {n: (cascade_fig["cost"][n] / fixed_fig["cost"][n]) if fixed_fig["cost"][n] else None
                       for n in tot},
        "parameter_evolution": {"t": [u["t"] for u in updates],
                                "predicted_cost": [u["predicted_cost"] for u in updates],
                                "predicted_cost_nominal": [u["predicted_cost_nominal"] for u in updates],
                                "predicted_violation": [u.get("predicted_violation") for u in updates],
                                "iterations": [u["iterations"] for u in updates],
                                "solve_time_ms": [1e3 * u["solve_time_s"] for u in updates],
                                "solve_cpu_time_ms": [1e3 * u["solve_cpu_time_s"] for u in updates],
                                "failed": [u["failed"] for u in updates],
                                **{n: [float(u["params"][j]) for u in updates] for j, n in enumerate(C.tuned)}},
        "applied_parameters": {"t": [a[0] for a in applied],
                               **{n: [float(a[1][j]) for a in applied] for j, n in enumerate(C.tuned)}},
        "updates": len(updates), "failed_updates": sum(u["failed"] for u in updates),
        "failed_update_times_s": [u["t"] for u in updates if u["failed"]],
        "solve_time_ms": {"median": 1e3 * float(np.median(times)), "p99": 1e3 * float(np.percentile(times, 99)),
                          "max": 1e3 * float(np.max(times))},
        "solve_cpu_time_ms": {"median": 1e3 * float(np.median(cpu)), "p99": 1e3 * float(np.percentile(cpu, 99)),
                              "max": 1e3 * float(np.max(cpu))},
        "converged": bool(ok and cascade_fig["converged"]),
    }
    if lim is not None:
        peak = np.max(np.abs(ser["u"]), axis=0)
        report["input_limits_hold_on_true_run"] = bool(np.all(peak <= lim * (1 + 1e-9)))
        report["peak_input_over_limit"] = [float(v) for v in peak / lim]
    return report, {"cascade": ser, "fixed": fser, "updates": updates, "tuned": C.tuned, "eps": eps,
                    "inputs": B.P["inputs"], "running_cost": {"cascade": run_c, "fixed": run_f},
                    "applied": applied, "limits": lim}


def figures(ser, eps, hold, cost):
    """Reach time (enter and stay in the tube e <= eps), true tracking error figures, costs."""
    t, e = ser["t"], ser["e"]
    outside = np.nonzero(e > eps)[0]
    reach = None if len(outside) and outside[-1] == len(e) - 1 else \
        (float(t[outside[-1] + 1]) if len(outside) else float(t[0]))
    last = t >= t[-1] - hold
    return {"cost": cost, "reach_time_s": reach, "tracking_error_final_m": float(e[-1]),
            "tracking_error_max_hold_m": float(np.max(e[last])),
            "tracking_error_rms_m": float(np.sqrt(np.mean(e * e))),
            "max_abs_input": [float(v) for v in np.max(np.abs(ser["u"]), axis=0)],
            "converged": bool(np.all(e[last] <= eps))}


def optimise_offline(target="line", objective="itse", iterations=8, candidates=32, seed=0, duration=None,
                     saturate=False, method="es", constrained=False, compile=True, gn_iterations=30):
    """The column "SMC with parameters optimised once offline": one parameter set held over the whole
    run from the start.  ``method`` "es": the cascade's candidate search, ``iterations`` batched
    rollouts of the full duration; "gn": that search (without constraints) as a global start, then
    ``gn_iterations`` Gauss-Newton iterations on the compiled whole-run prediction (with the path
    constraints when ``constrained``).  Returns (parameters by name, the run's figures)."""
    check_objective(target, objective, constrained, saturate)
    B, x0, I0, eps = setup(target, duration=duration, saturate=saturate)
    # the candidate machinery of the cascade (its horizon and period are unused: the whole run is predicted)
    E = Cascade(B, objective, eps, B.dt, B.dt, candidates=candidates, seed=seed, method="es")
    for _ in range(int(iterations) if not constrained else 0):
        theta = E.candidates()
        pred = rollout(B, x0, I0, 0.0, E.params_matrix(theta), B.nsteps, eps)
        J = E.cost(pred)
        best = int(np.argmin(J)) if np.isfinite(J).any() else 0
        improved = best != 0 and J[best] < J[0] * (1 - 1e-9)
        E.sigma = float(np.clip(E.sigma * (1.5 if improved else 0.7), 0.02, 0.7))
        E.current = theta[best if improved or not np.isfinite(J[0]) else 0].copy()
    C = E
    if method == "gn":
        T = B.nsteps * B.dt
        C = Cascade(B, objective, eps, T, T, iterations=int(gn_iterations), first_iterations=int(gn_iterations),
                    constrained=constrained,
                    compile=compile, max_horizon=T)
        C.z = np.log(E.current)[:, None].copy()          # start at the search's best set
        C.update(x0, I0, 0.0)
    run = rollout(B, x0, I0, 0.0, C.params_matrix(C.current[None, :]), B.nsteps, eps, want=True)
    ser = {key: run["series"][key][:, 0] for key in ("x", "u", "e", "s")}
    ser["t"] = run["series"]["t"]
    fig = figures(ser, eps, B.P["hold"], {n: float(run[n][0]) for n in OBJECTIVES})
    return {n: float(v) for n, v in zip(C.tuned, C.current)}, fig
