"""Gauss-Newton steps of the outer layer on the predicted closed loop (:mod:`nhgen.cascade.predict`).

Each objective of the cascade is written as a sum of squares ||r(z)||^2 of residuals r_k whose
Jacobian follows from that of the predicted position errors d_k and inputs u_k (CasADi AD), with
optional inequality constraints g(z) <= 0, every g dimensionless:

* ITSE, int t |e|^2 dt:            r = sqrt(dt t_k) d_k;
* time outside the tube e <= eps:  r_k = sqrt(dt phi(e_k)), phi the smoothed indicator of
  :func:`nhgen.cascade.core.rollout` (phi > 0, so r is differentiable);
* energy, int f^2 + T^2 dt:        r = sqrt(dt) u_k; constraint e_end / allowed - 1 <= 0;
* constrained ITSE:                ITSE with the path constraints |u_ik| / u_i,max - 1 <= 0 at every
  prediction instant (the propeller limits f_max, T_max of the model).

One step solves the Levenberg-Marquardt-damped Gauss-Newton QP in log-parameter space

    min_delta  1/2 |r + J delta|^2 / c0 + mu/2 |delta|^2 + rho sigma
    s.t.       g + G delta <= sigma,  sigma >= 0,  lo <= z + delta <= hi,  |delta| <= trust

(elastic constraints: the QP is always feasible; c0 the current cost), with a dense active-set QP
(CasADi ``conic``, DAQP), followed by a backtracking line search on the merit
cost / c0 + rho max(0, max g).
"""
from __future__ import annotations

import numpy as np

RHO = 100.0          # weight of the constraint violation in the merit and the QP (cost normalised to 1)
TRUST = 0.7          # largest log-parameter change per step (a factor of 2)
MU0 = 1e-3


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


class Objective:
    """Residuals and constraints of one objective from a prediction (``ClosedLoopPrediction.evaluate``)."""

    def __init__(self, kind, eps, dt, limits=None, constrained=False, time_pull=0.01):
        self.kind, self.eps, self.dt = kind, float(eps), float(dt)
        self.limits = None if limits is None else np.asarray(limits, dtype=float)
        self.constrained = bool(constrained)
        self.w = self.eps / 4.0
        self.pull = float(time_pull)

    def phi(self, e):
        from .core import time_indicator
        return time_indicator(e, self.eps, self.pull)

    def dphi(self, e):
        z = (e - self.eps) / self.w
        s = _sigmoid(z)
        return (s * (1.0 - s) + self.pull * self.w / self.eps * s) / self.w

    def terms(self, pred, tk, allowed=None):
        """(cost, r, Jr, g, Jg) at a prediction; Jr, Jg None without ``pred['jac']``; g may be empty."""
        D, U = pred["D"], pred["U"]
        n = U.shape[1]
        jac = pred.get("jac")
        nz = None if jac is None else jac.shape[1]
        dt = self.dt
        Jd = None if jac is None else jac[:2 * (n + 1)].reshape(n + 1, 2, nz)   # rows of vec(D), column-major
        Ju = None if jac is None else jac[2 * (n + 1):].reshape(n, 2, nz)
        d = D[:, :n].T                                            # (n, 2) position errors at the instants
        if self.kind == "itse":
            w = np.sqrt(dt * np.maximum(tk, 0.0))[:, None]
            r = (w * d).ravel()
            Jr = None if jac is None else (w[:, :, None] * Jd[:n]).reshape(2 * n, nz)
        elif self.kind == "time":
            e = np.hypot(d[:, 0], d[:, 1])
            r = np.sqrt(dt * self.phi(e))
            if jac is None:
                Jr = None
            else:
                de = np.einsum("ki,kiz->kz", d, Jd[:n]) / np.maximum(e, 1e-12)[:, None]
                Jr = (dt * self.dphi(e) / (2.0 * r))[:, None] * de
        elif self.kind == "energy":
            r = np.sqrt(dt) * U.T.ravel()
            Jr = None if jac is None else np.sqrt(dt) * Ju.reshape(2 * n, nz)
        else:
            raise ValueError(self.kind)
        cost = float(r @ r)
        g, Jg = [], []
        if self.kind == "energy" and allowed is not None:   # tracking at the horizon end
            de_ = D[:, n]
            e_end = float(np.hypot(*de_))
            g.append(np.array([e_end / allowed - 1.0]))
            if jac is not None:
                Jg.append((de_ @ Jd[n] / max(e_end, 1e-12) / allowed)[None, :])
        if self.constrained and self.limits is not None:    # path constraints |u_i| <= u_i,max
            a = U.T / self.limits                                 # (n, 2)
            g.append(np.abs(a).ravel() - 1.0)
            if jac is not None:
                Jg.append((np.sign(a)[:, :, None] * Ju / self.limits[None, :, None]).reshape(2 * n, nz))
        g = np.concatenate(g) if g else np.zeros(0)
        Jg = (np.concatenate(Jg) if Jg else np.zeros((0, nz))) if jac is not None else None
        return cost, r, Jr, g, Jg


def finite(pred):
    return (np.isfinite(pred["D"]).all() and np.isfinite(pred["U"]).all() and np.isfinite(pred["xI_end"]).all()
            and not np.any(pred["status"] == 2) and np.abs(pred["xI_end"]).max() < 1e6)


class GaussNewton:
    """Projected, damped Gauss-Newton (SQP with a Gauss-Newton Hessian) in log-parameter space."""

    def __init__(self, nz, lo, hi, qp="daqp"):
        self.nz, self.lo, self.hi = nz, np.asarray(lo, float), np.asarray(hi, float)
        self.qp = qp
        self._solvers = {}
        self.mu = MU0

    def _solver(self, m):
        import casadi as ca

        if m not in self._solvers:
            nv = self.nz + 1
            opts = {"error_on_fail": False}
            if self.qp == "qrqp":
                opts.update({"print_iter": False, "print_header": False, "print_info": False})
            self._solvers[m] = ca.conic("cascade_gn", self.qp, {"h": ca.Sparsity.dense(nv, nv),
                                                                 "a": ca.Sparsity.dense(max(m, 1), nv)}, opts)
        return self._solvers[m]

    def step(self, z, cost, r, Jr, g, Jg):
        """The QP step delta (nz,) from z; None when the QP fails."""
        nz = self.nz
        c0 = max(cost, 1e-300)
        H = np.zeros((nz + 1, nz + 1))
        H[:nz, :nz] = Jr.T @ Jr / c0 + self.mu * np.eye(nz)
        H[nz, nz] = 1e-8
        q = np.zeros(nz + 1)
        q[:nz] = Jr.T @ r / c0
        q[nz] = RHO
        m = len(g)
        if m:
            A = np.hstack([Jg, -np.ones((m, 1))])
            ua = -g
        else:
            A, ua = np.zeros((1, nz + 1)), np.zeros(1)
        la = np.full(max(m, 1), -np.inf)
        lx = np.append(np.maximum(self.lo - z, -TRUST), 0.0)
        ux = np.append(np.minimum(self.hi - z, TRUST), np.inf)
        S = self._solver(m)
        try:
            res = S(h=H, g=q, a=A, lba=la, uba=ua, lbx=lx, ubx=ux)
        except RuntimeError:
            return None
        if not S.stats().get("success", False):
            return None
        delta = np.asarray(res["x"].full()).ravel()[:nz]
        return delta if np.all(np.isfinite(delta)) else None


def merit(cost, g, c0):
    return cost / max(c0, 1e-300) + RHO * (max(0.0, float(np.max(g))) if len(g) else 0.0)
