"""References over the horizon, the initial guess, and the closed-loop figures of merit.

* :class:`SetpointReference` -- ``Xref_k = (xs, ys, psis, 0, 0, 0)`` (the setpoint at
  rest), ``uref = 0``; the setpoint heading is unwrapped to within pi of the
  measured heading (as the SMC supervisor does before (3.11)).
* :class:`TrackingReference` -- a target path ``(xt(t), yt(t))`` with its
  derivatives (the :class:`nhgen.sim.scenarios.usv.TargetJet` of the Chapter 3
  tracking scenario): position on the path at ``t + k dt``, heading its course
  ``atan2(yt', xt')``, surge speed ``|(xt', yt')|``, sway 0, yaw rate the course
  rate ``(xt' yt'' - yt' xt'') / |v|^2``; ``uref`` the input that holds these
  velocities in the prediction model (least squares on the generated ``rhs``,
  which is affine in the input).
* :func:`feedback_guess` -- the feasible first guess: a rollout of a saturated
  line-of-sight feedback through the discrete model ``F`` (dynamically
  consistent, inputs projected onto the input set).
* :func:`closed_loop_figures` -- closed-loop cost (the OCP's stage cost without
  the rate term, integrated along the run), tracking errors, setpoint errors.
"""
from __future__ import annotations

import math

import numpy as np

from ..sim.loop import reach_time, rms, wrap_angle
from .ocp import Ocp

TRACK_ENTRY_BAND = 0.05  # m: as the Chapter 3 tracking report: converged = last entry into 5 cm ...
TRACK_SETTLE = 2.0       # s: ... plus 2 s; errors are reported after that time


def _unwrap_near(angle, near):
    return near + wrap_angle(angle - near)


class SetpointReference:
    kind = "setpoint"

    def __init__(self, ocp: Ocp, setpoint):
        self.ocp = ocp
        self.setpoint = tuple(float(v) for v in setpoint)
        v = ocp.vehicle
        self.ipsi = v.state_names.index("psi")
        self.xs = np.zeros(v.nx)
        self.xs[v.state_names.index("x")] = self.setpoint[0]
        self.xs[v.state_names.index("y")] = self.setpoint[1]
        self.xs[self.ipsi] = self.setpoint[2]

    def __call__(self, t, x):
        ocp = self.ocp
        xs = self.xs.copy()
        xs[self.ipsi] = _unwrap_near(self.setpoint[2], x[self.ipsi])
        return np.tile(xs, (ocp.N + 1, 1)), np.zeros((ocp.N, ocp.nu))

    def at(self, t):
        """Reference state at times ``t`` (for the closed-loop cost), heading not unwrapped."""
        return np.tile(self.xs, (np.size(t), 1)), np.zeros((np.size(t), self.ocp.nu))

    def goal(self, t):
        return self.setpoint[0], self.setpoint[1]


class TrackingReference:
    kind = "tracking"

    def __init__(self, ocp: Ocp, jet):
        import casadi as ca
        self.ocp, self.jet = ocp, jet
        v = ocp.vehicle
        self.idx = {n: v.state_names.index(n) for n in ("x", "y", "psi", "vx", "vy", "omega")}
        xs, us = ca.SX.sym("x", v.nx), ca.SX.sym("u", v.nu)
        fx = ocp.rhs_nominal(xs, us)
        # rhs is affine in u: xdot = a(x) + B(x) u  ->  B = d rhs / du, a = rhs(x, 0)
        self._aB = ca.Function("aB", [xs], [ca.substitute(fx, us, ca.DM.zeros(v.nu)),
                                            ca.substitute(ca.jacobian(fx, us), us, ca.DM.zeros(v.nu))])

    def states(self, times):
        v = self.ocp.vehicle
        X = np.zeros((len(times), v.nx))
        for i, t in enumerate(times):
            xt, xd, xdd, _, yt, yd, ydd, _ = self.jet(t)
            sp2 = xd * xd + yd * yd
            X[i, self.idx["x"]], X[i, self.idx["y"]] = xt, yt
            X[i, self.idx["psi"]] = math.atan2(yd, xd)
            X[i, self.idx["vx"]] = math.sqrt(sp2)
            X[i, self.idx["omega"]] = (xd * ydd - yd * xdd) / sp2 if sp2 > 1e-12 else 0.0
        return X

    def inputs(self, X):
        v = self.ocp.vehicle
        U = np.zeros((X.shape[0], v.nu))
        for i, x in enumerate(X):
            a, B = (np.asarray(m) for m in self._aB(x))
            rows = np.any(np.abs(B) > 0, axis=1)
            U[i] = np.linalg.lstsq(B[rows], -a.ravel()[rows], rcond=None)[0]
        return np.clip(U, v.u_lower, v.u_upper)

    def __call__(self, t, x):
        ocp = self.ocp
        times = t + ocp.dt * np.arange(ocp.N + 1)
        X = self.states(times)
        ip = self.idx["psi"]
        X[:, ip] = np.unwrap(X[:, ip])
        X[:, ip] += _unwrap_near(X[0, ip], x[ip]) - X[0, ip]
        return X, self.inputs(X[:-1])

    def at(self, t):
        X = self.states(np.atleast_1d(t))
        return X, self.inputs(X)

    def goal(self, t):
        j = self.jet(t)
        return j[0], j[4]


def feedback_guess(ocp: Ocp, reference, t0: float, x0, k_psi: float = 2.0, k_omega: float = 0.5,
                   k_dist: float = 2.0) -> np.ndarray:
    """A feasible first guess: rollout of a saturated line-of-sight law through ``F``.

    Yaw moment ``T = T_max sat(k_psi e_psi - k_omega omega)`` towards the bearing of the goal (the
    setpoint heading once within 5 cm), surge force ``f = f_max sat(k_dist d cos e_psi)``, ``f >= 0``;
    projected onto the input set and held over each block."""
    v = ocp.vehicle
    ix, iy, ip, iw = (v.state_names.index(n) for n in ("x", "y", "psi", "omega"))
    if_, iT = v.input_names.index("f"), v.input_names.index("T")
    X = np.zeros((ocp.N + 1, ocp.nx))
    X[0] = x0
    U = np.zeros((ocp.nb, ocp.nu))
    xref, _ = reference(t0, x0)
    for b, k0 in enumerate(ocp.block_start):
        x = X[k0]
        gx, gy = reference.goal(t0 + k0 * ocp.dt)
        d = math.hypot(gx - x[ix], gy - x[iy])
        psi_d = math.atan2(gy - x[iy], gx - x[ix]) if d > 0.05 else xref[k0, ip]
        e = float(wrap_angle(psi_d - x[ip]))
        u = np.zeros(ocp.nu)
        u[iT] = v.u_upper[iT] * np.clip(k_psi * e - k_omega * x[iw], -1, 1)
        u[if_] = v.u_upper[if_] * np.clip(k_dist * d * math.cos(e), 0, 1)
        U[b] = v.project_input(u)
        for k in range(k0, k0 + ocp.blocks[b]):
            X[k + 1] = np.asarray(ocp.F(X[k], U[b])).ravel()
    return ocp.pack(X, U)


def rest_guess(ocp: Ocp, x0) -> np.ndarray:
    """The second feasible guess: zero input, the vessel's own motion rolled out through ``F``."""
    U = np.zeros((ocp.nb, ocp.nu))
    return ocp.pack(ocp.rollout(x0, U[ocp.block_of]), U)


def closed_loop_figures(ocp: Ocp, reference, t, x, u) -> dict:
    """Closed-loop cost and errors of a sampled run (``u[k]`` held on ``[t[k], t[k+1])``).

    cost = sum_k Ts_k [e_k' Q e_k + (u_k - uref_k)' R (u_k - uref_k)], e the state error with the heading
    wrapped: the OCP's stage cost (without the rate term, which depends on the control rate)."""
    v = ocp.vehicle
    W = ocp.weights
    t = np.asarray(t, float)
    Xr, Ur = reference.at(t)
    e = np.asarray(x, float) - Xr
    for i in v.angle_states:
        e[:, i] = wrap_angle(e[:, i])
    du = np.asarray(u, float) - Ur
    stage = e ** 2 @ W.q + du ** 2 @ W.r
    h = np.diff(t, append=t[-1] + (t[-1] - t[-2] if t.size > 1 else 0.0))
    ix, iy, ip = (v.state_names.index(n) for n in ("x", "y", "psi"))
    pos_err = np.hypot(e[:, ix], e[:, iy])
    out = {"closed_loop_cost": float(np.sum(h * stage)),
           "peak_force": float(np.max(np.abs(u[:, v.input_names.index("f")]))),
           "peak_moment": float(np.max(np.abs(u[:, v.input_names.index("T")])))}
    if reference.kind == "tracking":
        t_entry = reach_time(t, pos_err, TRACK_ENTRY_BAND)
        t_conv = t_entry + TRACK_SETTLE if math.isfinite(t_entry) and t_entry + TRACK_SETTLE <= t[-1] else math.nan
        after = t >= (t_conv if math.isfinite(t_conv) else t[-1] / 2)
        out.update({"convergence_time": t_conv, "converged": bool(math.isfinite(t_conv)),
                    "rms_position_error": rms(pos_err[after]), "max_position_error": float(np.max(pos_err[after])),
                    "final_position_error": float(pos_err[-1])})
    else:
        win = t >= t[-1] - 5.0
        out.update({"final_position_error": float(pos_err[-1]),
                    "final_heading_error_deg": math.degrees(abs(float(e[-1, ip]))),
                    "max_position_error_final_window": float(np.max(pos_err[win])),
                    "converged": bool(np.all(pos_err[win] < 0.02) and np.all(np.abs(e[win, ip]) < math.radians(2))),
                    "reach_time_2cm": reach_time(t, pos_err, 0.02)})
    return out


__all__ = ["SetpointReference", "TrackingReference", "feedback_guess", "rest_guess", "closed_loop_figures"]
