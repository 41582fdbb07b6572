"""Many closed loops of one scenario file stepped at once on the generated batched code.

The plant is the generated ``<model>/dynamics`` ``rhs`` and the law the
generated ``<model>/<controller>`` law, both from the ``batch`` backend of
:mod:`nhgen.runtime` (arrays of shape ``(N, k)``): one call evaluates every
run of a chunk.  Each control period the law is evaluated once and its input
held (zero-order hold) while the plant is integrated with one fixed-step
classical Runge-Kutta (RK4) step of the control period; the integral states
of the law advance with their integrands held over the period (as in the
scalar runner, :mod:`nhgen.sim.generic`, where they are constant on the
interval).  Nothing is stored per step: the metrics are accumulated as the
runs go (reach time, peak inputs, guard hits, errors over the hold window),
so memory is O(N) whatever the duration.

A run that diverges (non-finite state, ``|x| > MAX_STATE``, or the law's
status NONFINITE) is frozen at its last finite state and recorded as failed
with its reason and time; the other runs go on.

Every row is computed independently of the others (element-wise array
operations only), so a run's result does not depend on the chunk it is in.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ModelError

#: |state| beyond this is divergence (as in the scalar loop)
MAX_STATE = 1e6
#: failure reasons, by code
REASONS = {0: "", 1: "state non-finite", 2: f"state beyond {MAX_STATE:g}", 3: "law returned non-finite values",
           4: "integral start: surfaces not affine in the integral states"}


class Batch:
    """The prepared scenario (:func:`nhgen.sim.generic.prepare`) on the batched backend."""

    def __init__(self, sc: dict, P: dict, root=None):
        from .. import runtime

        self.sc, self.P = sc, P
        plant_b = runtime.load_bundle(sc["model"], "dynamics", "batch", root=root)
        law_b = runtime.load_bundle(sc["model"], sc["controller"], "batch", root=root)
        self.rhs = plant_b.function("rhs").impl
        law = law_b.function(P["law_name"])
        self.law = law.impl
        outs = [o["name"] for o in law.outputs]
        self.i_input, self.i_surf = outs.index("input"), outs.index("surfaces")
        self.i_int = outs.index("integrands") if "integrands" in outs else None
        self.i_piv = outs.index("pivot") if "pivot" in outs else None
        self.surge = law_b.function("surge_law").impl if P["hybrid"] is not None else None
        self.arg_names = [a["name"] for a in law.inputs]
        self.plant_names = plant_b.param_names
        self.law_names = law_b.param_names
        self.n = len(P["states"])
        self.dt = 1.0 / sc["rate"]
        self.nsteps = int(round(sc["duration"] * sc["rate"]))

    def _law(self, x, I, target, lp, setpoint=None, fn=None):
        args = []
        for name in self.arg_names:
            if name == "state":
                args.append(x)
            elif name == "integrals":
                args.append(I)
            elif name == "target":
                args.append(target)
            elif name == "setpoint":
                args.append(np.asarray(self.P["fixed"]["setpoint"]) if setpoint is None else setpoint)
            else:
                args.append(lp)
        return (fn or self.law)(*args)

    def _f(self, x, u, pp):
        return self.rhs(x, u, pp)[0]

    def target(self, t):
        P = self.P
        if P["path"] is not None:
            return P["path"](t)
        return np.asarray(P["fixed"].get("target", ()), dtype=float)

    def run(self, plant_params: np.ndarray, law_params: np.ndarray, x0: np.ndarray, noise_seeds=None) -> dict:
        """Simulate ``len(x0)`` runs; ``plant_params`` (N, p), ``law_params`` (N, q), ``x0`` (N, n);
        ``noise_seeds`` (N,) with ``[measure] noise`` (default: the scenario's seed for every run)."""
        P, dt, nsteps, n = self.P, self.dt, self.nsteps, self.n
        N = x0.shape[0]
        x = np.array(x0, dtype=float)
        pp = np.asarray(plant_params, dtype=float)
        lp = np.asarray(law_params, dtype=float)
        n_int = P["n_int"]
        I = np.zeros((N, n_int))
        code = np.zeros(N, dtype=np.int8)
        t_fail = np.full(N, math.nan)
        from ..sim.generic import NoiseStreams

        noise = None
        if P["noise"] is not None:
            seeds = np.full(N, P["noise_seed"]) if noise_seeds is None else noise_seeds
            noise = NoiseStreams(seeds, P["noise"])
        if P["integrals_start"] == "surface":
            x = x + noise.sample(0) if noise is not None else x
            # surfaces affine in the integral states ((3.35), (3.44)): read the map off the law and solve
            tg = self.target(0.0)
            s0 = self._law(x, I, tg, lp)[self.i_surf][:, :n_int]
            J = np.empty((N, n_int, n_int))
            for j in range(n_int):
                e = np.zeros((N, n_int))
                e[:, j] = 1.0
                J[:, :, j] = self._law(x, e, tg, lp)[self.i_surf][:, :n_int] - s0
            with np.errstate(all="ignore"):
                ok = np.isfinite(J).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.where(np.isfinite(J), J, 1.0))) > 0)
                Js = np.where(ok[:, None, None], J, np.eye(n_int))
                I = np.linalg.solve(Js, -np.where(ok[:, None], s0, 0.0)[..., None])[..., 0]
                res = self._law(x, I, tg, lp)[self.i_surf][:, :n_int]
            bad = ~ok | ~np.all(np.abs(res) <= 1e-9 * (1 + np.abs(s0)), axis=1)
            code[bad], t_fail[bad] = 4, 0.0
            x = np.array(x0, dtype=float)
        from ..sim.generic import HybridSupervisor, windup, wrap

        lim = P["limits"]

        sup = None
        if P["hybrid"] is not None:
            H = P["hybrid"]
            sup = HybridSupervisor(H["settings"], H["z5_switch"], P["fixed"]["setpoint"], x, H["approach"])
        sp_tol = P["setpoint_tolerance"]
        sp = np.asarray(P["fixed"].get("setpoint", (0.0, 0.0, 0.0)), dtype=float)
        tol = np.asarray(P["tol"], dtype=float)
        ttol = P["tracking_tolerance"]
        path, follows = P["path"], P["follows"]
        T_last = (nsteps - 1) * dt
        hold_from = T_last - P["hold"]
        m = len(P["inputs"])
        peak = np.zeros((N, m))
        guard = np.zeros(N, dtype=np.int64)
        last_out = np.full(N, -1, dtype=np.int64)
        hold_bad = np.zeros(N, dtype=bool)
        hold_ratio = np.zeros(N)                     # max over the hold window of |s|/tol (and error/tol)
        err_max_hold = np.zeros(N)
        err_sq_hold = np.zeros(N)
        n_hold = 0
        err_final = np.full(N, math.nan)
        final_x = np.full((N, n), math.nan)
        final_s = np.full((N, len(tol)), math.nan)
        h2, h6 = dt / 2.0, dt / 6.0
        inv_tol = 1.0 / tol
        all_alive = not code.any()
        alive = code == 0
        for k in range(nsteps):
            t = k * dt
            tg = self.target(t)
            y = x + noise.sample(k) if noise is not None else x
            spv = sup.update(y) if sup is not None else None
            out = self._law(y, I, tg, lp, spv)
            if sup is not None:
                surge = sup.surge_mode(out[self.i_piv])
                if surge.any():
                    o2 = self._law(y, I, tg, lp, spv, self.surge)
                    out = tuple(np.where(surge.reshape((-1,) + (1,) * (a.ndim - 1)), b, a) for a, b in zip(out, o2))
            u, s, status = out[self.i_input], out[self.i_surf], out[-1]
            if lim is not None:
                if n_int:
                    integrand = np.where(windup(u, s, out[self.i_int], lim), 0.0, out[self.i_int])
                u = np.clip(u, -lim, lim)
            elif n_int:
                integrand = out[self.i_int]
            if (status == 2).any() or not np.isfinite(u).all():
                nonfin = alive & ((status == 2) | ~np.isfinite(u).all(axis=1))
                code[nonfin], t_fail[nonfin] = 3, t
                alive = alive & ~nonfin
                all_alive = bool(alive.all())
            with np.errstate(invalid="ignore"):
                ratio = np.max(np.abs(s) * inv_tol, axis=1)
            if sp_tol is not None:
                err = np.hypot(x[:, 0] - sp[0], x[:, 1] - sp[1])
                np.maximum(ratio, err / sp_tol[0], out=ratio)
                np.maximum(ratio, np.abs(wrap(x[:, 2] - sp[2])) / sp_tol[1], out=ratio)
            if path is not None:
                px, py = path.position(t)
                err = np.hypot(x[:, follows[0]] - px, x[:, follows[1]] - py)
                if ttol is not None:
                    np.maximum(ratio, err / ttol, out=ratio)
            outside = ratio > 1.0
            if all_alive:
                np.maximum(peak, np.abs(u), out=peak)
                guard += status == 1
                last_out[outside] = k
            else:
                np.maximum(peak, np.where(alive[:, None], np.abs(u), 0.0), out=peak)
                guard += alive & (status == 1)
                last_out[alive & outside] = k
            if t >= hold_from:
                hold_bad |= outside
                live = ratio if all_alive else np.where(alive, ratio, 0.0)
                np.maximum(hold_ratio, live, out=hold_ratio)
                if path is not None or sp_tol is not None:
                    e = err if all_alive else np.where(alive, err, 0.0)
                    np.maximum(err_max_hold, e, out=err_max_hold)
                    err_sq_hold += e * e
                n_hold += 1
            if k == nsteps - 1:
                final_x[alive], final_s[alive] = x[alive], s[alive]
                if path is not None or sp_tol is not None:
                    err_final[alive] = err[alive]
                break
            # RK4 over one control period, input held (zero-order hold)
            k1 = self._f(x, u, pp)
            k2 = self._f(x + h2 * k1, u, pp)
            k3 = self._f(x + h2 * k2, u, pp)
            k4 = self._f(x + dt * k3, u, pp)
            with np.errstate(all="ignore"):
                k2 += k3
                k2 *= 2.0
                k1 += k4
                k1 += k2
                k1 *= h6
                xn = x + k1
                good = np.isfinite(xn).all() and np.max(np.abs(xn)) <= MAX_STATE
            if good and all_alive:
                x = xn
                if n_int:
                    I = I + dt * integrand
                continue
            with np.errstate(all="ignore"):
                fin = np.isfinite(xn).all(axis=1)
                big = fin & (np.max(np.abs(xn), axis=1) > MAX_STATE)
            for c, mask in ((1, alive & ~fin), (2, alive & big)):
                code[mask], t_fail[mask] = c, t + dt
            alive = alive & fin & ~big
            all_alive = bool(alive.all())
            x = np.where(alive[:, None], xn, x)
            if n_int:
                I = np.where(alive[:, None], I + dt * integrand, I)
        failed = code != 0
        has_err = path is not None or sp_tol is not None
        reach = np.where(last_out + 1 < nsteps, (last_out + 1) * dt, math.nan)
        reach[failed] = math.nan
        converged = ~hold_bad & ~failed
        return {
            "converged": converged, "failed": failed, "fail_code": code, "fail_time": t_fail,
            "reach_time": reach, "peak_input": peak, "guard_steps": guard,
            "hold_ratio": np.where(failed, math.nan, hold_ratio),
            "final_state": final_x, "final_surfaces": final_s,
            "error_final": err_final,
            "error_max_hold": np.where(failed | (not has_err), math.nan, err_max_hold),
            "error_rms_hold": np.where(failed | (not has_err), math.nan, np.sqrt(err_sq_hold / max(n_hold, 1))),
            "retriggers": sup.retriggers.copy() if sup is not None else np.zeros(N, dtype=np.int64),
        }


def check_finite_inputs(file, names, arr, what):
    bad = ~np.isfinite(arr)
    if bad.any():
        j = int(np.nonzero(bad.any(axis=0))[0][0])
        raise ModelError(file, what, f"{names[j]} is not finite")
