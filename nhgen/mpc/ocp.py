"""The optimal control problem of the NMPC (thesis Section 4.2), built once in CasADi.

Multiple shooting on the shooting grid ``t_k = k dt``, ``k = 0..N``:

* decision variables ``w``: the states ``X_0..X_N`` at the nodes and one input
  ``U_b`` per block of the move-blocking layout (Fig. 4.3's "control input
  vector parameterization": the input is piecewise constant over blocks of
  ``blocks[b]`` shooting intervals, ``sum(blocks) = N``); the input of
  interval ``k`` is ``u_k = U_{b(k)}``;
* continuity ``X_{k+1} = F(X_k, u_k)`` with ``F`` ``substeps`` classical RK4
  steps of the generated right-hand side (3.1)-(3.8) over ``dt``; the
  initial-state embedding ``X_0 = x0`` (so the QP matrices do not depend on
  the measurement, which enters only a bound);
* least-squares cost ``J = |r(w, p)|^2`` with residuals
  ``sqrt(dt q) (X_k - Xref_k)``, ``sqrt(dt r) (u_k - uref_k)`` on every
  interval, ``sqrt(rd) (U_b - U_{b-1})`` at every block start (``U_{-1}`` the
  input applied last), and the terminal cost ``sqrt(terminal q) (X_N - Xref_N)``;
* input bounds ``u_lower <= U_b <= u_upper`` and the linear propeller
  constraints of the vehicle (:mod:`nhgen.mpc.vehicle`); optional state bounds
  on ``X_1..X_N`` (``X_0`` is measured and left free, so a measured state
  outside the bounds does not make the problem infeasible at once).

The parameter vector ``p`` holds ``x0``, the reference states ``Xref_0..N``, the
reference inputs ``uref_0..N-1`` and the previous input.

The least-squares form gives the Gauss-Newton Hessian ``2 J_r^T J_r``
directly (no second derivatives of the drag powers, whose curvature
``|v|^(a-2)`` is unbounded at ``v = 0`` for ``a < 2``); it is what the
real-time iteration uses.  IPOPT gets the same ``f = |r|^2`` and ``g``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError
from .vehicle import Vehicle

MAX_HORIZON = 400          # shooting intervals: bounds the problem size
MAX_SUBSTEPS = 20


def parse_blocks(text: str | None, horizon: int) -> tuple[int, ...]:
    """``--blocks``: comma-separated block lengths summing to the horizon; ``None``: one block per
    interval.  ``AxB`` repeats ``B`` ``A`` times (``4x1,4x2,2x4`` = 1,1,1,1,2,2,2,2,4,4)."""
    if text is None or text == "":
        return (1,) * horizon
    out = []
    for part in str(text).split(","):
        part = part.strip()
        rep, sep, val = part.partition("x")
        try:
            n, v = (int(rep), int(val)) if sep else (1, int(part))
        except ValueError:
            raise ArgumentError("--blocks", f"expected block lengths like 1,1,2,4 or 4x1,2x4, got {text!r}") from None
        if n < 1 or v < 1:
            raise ArgumentError("--blocks", f"block lengths and repeats must be >= 1, got {part!r}")
        out.extend([v] * n)
    if sum(out) != horizon:
        raise ArgumentError("--blocks", f"block lengths sum to {sum(out)}, the horizon is {horizon} intervals")
    return tuple(out)


@dataclass
class Weights:
    """Cost weights (per state, per input); every value finite and >= 0."""

    q: np.ndarray          # state error, per second of the horizon
    r: np.ndarray          # input (relative to the reference input), per second
    rd: np.ndarray         # input change at a block start
    terminal: float        # terminal weight = terminal * q (seconds of cost-to-go)

    def check(self, vehicle: Vehicle) -> None:
        for name, vec, n in (("q", self.q, vehicle.nx), ("r", self.r, vehicle.nu), ("rd", self.rd, vehicle.nu)):
            if len(vec) != n:
                raise ArgumentError("--weight", f"{name}: {len(vec)} values for {n} components")
        for name, v in self.items(vehicle):
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError("--weight", f"{name} = {v!r}: weights must be finite and >= 0")
        if not np.any(self.q > 0):
            raise ArgumentError("--weight", "every state weight q_* is zero: the cost does not see the state")

    def items(self, vehicle: Vehicle):
        yield from ((f"q_{n}", float(v)) for n, v in zip(vehicle.state_names, self.q))
        yield from ((f"r_{n}", float(v)) for n, v in zip(vehicle.input_names, self.r))
        yield from ((f"rd_{n}", float(v)) for n, v in zip(vehicle.input_names, self.rd))
        yield ("terminal", float(self.terminal))

    def as_dict(self, vehicle: Vehicle) -> dict:
        return dict(self.items(vehicle))

    def with_overrides(self, vehicle: Vehicle, overrides: dict | None) -> "Weights":
        q, r, rd, term = self.q.copy(), self.r.copy(), self.rd.copy(), self.terminal
        known = dict(self.items(vehicle))
        for key, val in (overrides or {}).items():
            if key not in known:
                raise ArgumentError("--weight", f"unknown weight {key!r} (known: {', '.join(known)})")
            try:
                v = float(val)
            except (TypeError, ValueError):
                raise ArgumentError("--weight", f"{key}: not a number: {val!r}") from None
            if not (math.isfinite(v) and v >= 0):
                raise ArgumentError("--weight", f"{key} = {val}: weights must be finite and >= 0")
            kind, _, comp = key.partition("_")
            if key == "terminal":
                term = v
            elif kind == "q":
                q[vehicle.state_names.index(comp)] = v
            elif kind == "r":
                r[vehicle.input_names.index(comp)] = v
            elif kind == "rd":
                rd[vehicle.input_names.index(comp)] = v
        w = Weights(q, r, rd, term)
        w.check(vehicle)
        return w


def default_weights(vehicle: Vehicle, target: str) -> Weights:
    """Weights normalised by the input limits: an input at its limit for one second costs ``r``.

    Setpoint: position 10 per m^2 s, heading 1 per rad^2 s, velocities 0.1 (they must vanish at
    the setpoint), terminal 10 s, inputs 0.01; with 0.1 the cost of the last manoeuvre outweighs a
    2-6 cm position error and the setpoint runs stop short (docs/mpc.md).  Tracking: position 20
    only (the reference heading, surge speed and yaw rate of the target's course are not a
    trajectory of the vessel, which drifts sideways in a turn: weighting them leaves a 17 mm offset
    on the circle), inputs 0.001 about the reference input, terminal 5 s.  Input changes 0.01."""
    names = vehicle.state_names
    q = np.zeros(vehicle.nx)
    table = ({"x": 10.0, "y": 10.0, "psi": 1.0, "vx": 0.1, "vy": 0.1, "omega": 0.1} if target == "setpoint"
             else {"x": 20.0, "y": 20.0, "psi": 0.0, "vx": 0.0, "vy": 0.0, "omega": 0.1})
    for i, n in enumerate(names):
        q[i] = table.get(n, 1.0)
    scale = np.maximum(np.abs(vehicle.u_upper), 1e-12)
    r = (0.01 if target == "setpoint" else 0.001) / scale ** 2
    rd = 0.01 / scale ** 2
    return Weights(q, r, rd, terminal=10.0 if target == "setpoint" else 5.0)


class Ocp:
    """Symbolic multiple-shooting NLP and its Gauss-Newton QP data (see the module docstring)."""

    def __init__(self, vehicle: Vehicle, horizon: int = 20, dt: float = 0.1, blocks=None,
                 weights: Weights | None = None, substeps: int = 1, state_bounds: dict | None = None,
                 target: str = "setpoint"):
        import casadi as ca

        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 1 <= horizon <= MAX_HORIZON:
            raise ArgumentError("--horizon", f"must be an integer in [1, {MAX_HORIZON}] shooting intervals, "
                                             f"got {horizon!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ArgumentError("--dt", f"must be positive and finite, got {dt!r}")
        if not (isinstance(substeps, int) and 1 <= substeps <= MAX_SUBSTEPS):
            raise ArgumentError("--substeps", f"must be an integer in [1, {MAX_SUBSTEPS}], got {substeps!r}")
        self.vehicle = v = vehicle
        self.N, self.dt, self.substeps = int(horizon), float(dt), substeps
        self.blocks = tuple(blocks) if blocks is not None else (1,) * self.N
        if sum(self.blocks) != self.N or min(self.blocks) < 1:
            raise ArgumentError("--blocks", f"block lengths {self.blocks} must be >= 1 and sum to {self.N}")
        self.weights = weights if weights is not None else default_weights(v, target)
        self.weights.check(v)
        nx, nu, N = v.nx, v.nu, self.N
        self.nx, self.nu, self.nb = nx, nu, len(self.blocks)
        self.block_of = np.repeat(np.arange(self.nb), self.blocks)          # interval -> block
        self.block_start = np.concatenate([[0], np.cumsum(self.blocks)[:-1]]).astype(int)
        self.state_bounds = self._state_bounds(state_bounds or {})

        # ---- discrete dynamics: RK4 of the generated rhs (3.1)-(3.8)
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        pdm = ca.DM(v.params)
        h = self.dt / substeps

        def f(x, u):
            return v.rhs(x, u, pdm)[0]

        xk = xs
        for _ in range(substeps):
            k1 = f(xk, us)
            k2 = f(xk + 0.5 * h * k1, us)
            k3 = f(xk + 0.5 * h * k2, us)
            k4 = f(xk + h * k3, us)
            xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        self.F = ca.Function("F", [xs, us], [xk], ["x", "u"], ["x_next"])
        self.rhs_nominal = ca.Function("f", [xs, us], [f(xs, us)], ["x", "u"], ["xdot"])

        # ---- variables, interleaved X_0 U_0 X_1 ... for a banded KKT system
        X = [ca.SX.sym(f"X{k}", nx) for k in range(N + 1)]
        U = [ca.SX.sym(f"U{b}", nu) for b in range(self.nb)]
        parts, self.x_index, self.u_index = [], [], []
        pos = 0
        for k in range(N + 1):
            parts.append(X[k])
            self.x_index.append(np.arange(pos, pos + nx))
            pos += nx
            if k < N and k in self.block_start:
                b = int(self.block_of[k])
                parts.append(U[b])
                self.u_index.append(np.arange(pos, pos + nu))
                pos += nu
        self.x_index = np.array(self.x_index)
        self.u_index = np.array(self.u_index)
        self.nw = pos
        w = ca.vertcat(*parts)

        # ---- parameters: x0, Xref_0..N, uref_0..N-1, u_prev
        self.np_ = nx + (N + 1) * nx + N * nu + nu
        p = ca.SX.sym("p", self.np_)
        x0 = p[0:nx]
        xref = [p[nx + k * nx: nx + (k + 1) * nx] for k in range(N + 1)]
        off = nx + (N + 1) * nx
        uref = [p[off + k * nu: off + (k + 1) * nu] for k in range(N)]
        u_prev = p[off + N * nu: off + N * nu + nu]

        # ---- residuals of the least-squares cost
        W = self.weights
        sq = np.sqrt(self.dt * W.q)
        sr = np.sqrt(self.dt * W.r)
        srd = np.sqrt(W.rd)
        sN = np.sqrt(W.terminal * W.q)
        res = []
        for k in range(N):
            uk = U[int(self.block_of[k])]
            res.append(sq * (X[k] - xref[k]))
            res.append(sr * (uk - uref[k]))
        for b in range(self.nb):
            res.append(srd * (U[b] - (u_prev if b == 0 else U[b - 1])))
        res.append(sN * (X[N] - xref[N]))
        r = ca.vertcat(*res)

        # ---- constraints
        g = []
        for k in range(N):
            g.append(X[k + 1] - self.F(X[k], U[int(self.block_of[k])]))
        lbg = [np.zeros(nx * N)]
        ubg = [np.zeros(nx * N)]
        if v.G.size:
            Gd = ca.DM(v.G)
            for b in range(self.nb):
                g.append(ca.mtimes(Gd, U[b]))
                lbg.append(v.g_lower)
                ubg.append(v.g_upper)
        gvec = ca.vertcat(*g)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        self.ng = gvec.shape[0]
        lbw = np.full(self.nw, -np.inf)
        ubw = np.full(self.nw, np.inf)
        for b in range(self.nb):
            lbw[self.u_index[b]] = v.u_lower
            ubw[self.u_index[b]] = v.u_upper
        for k in range(1, N + 1):
            lbw[self.x_index[k]] = self.state_bounds[0]
            ubw[self.x_index[k]] = self.state_bounds[1]
        self.lbw, self.ubw = lbw, ubw
        if np.any(lbw > ubw) or np.any(self.lbg > self.ubg):
            raise ArgumentError("--state-bound", "infeasible bound set: a lower bound exceeds its upper bound")

        self.w_sym, self.p_sym, self.r_sym, self.g_sym = w, p, r, gvec
        del x0                                      # X_0 = x0 is imposed through the bounds of X_0
        self.cost_fn = ca.Function("cost", [w, p], [ca.sumsqr(r)], ["w", "p"], ["J"])
        self.g_fn = ca.Function("g", [w, p], [gvec], ["w", "p"], ["g"])
        Jr = ca.jacobian(r, w)
        Jg = ca.jacobian(gvec, w)
        # Gauss-Newton QP data: H = 2 Jr' Jr, grad = 2 Jr' r (of J = |r|^2), A = dg/dw, g(w)
        self.qp_data = ca.Function("qp_data", [w, p],
                                   [2 * ca.mtimes(Jr.T, Jr), 2 * ca.mtimes(Jr.T, r), Jg, gvec],
                                   ["w", "p"], ["H", "grad", "A", "g"])
        self.H_sparsity = self.qp_data.sparsity_out(0)
        self.A_sparsity = self.qp_data.sparsity_out(2)

    # ------------------------------------------------------------------ helpers
    def _state_bounds(self, bounds: dict):
        v = self.vehicle
        lo = np.full(v.nx, -np.inf)
        hi = np.full(v.nx, np.inf)
        for name, (a, b) in bounds.items():
            if name not in v.state_names:
                raise ArgumentError("--state-bound", f"unknown state {name!r} ({', '.join(v.state_names)})")
            a, b = float(a), float(b)
            if math.isnan(a) or math.isnan(b):
                raise ArgumentError("--state-bound", f"{name}: bounds must be numbers, got {a}, {b}")
            if a > b:
                raise ArgumentError("--state-bound", f"{name}: infeasible bound set, lower {a:g} > upper {b:g}")
            i = v.state_names.index(name)
            lo[i], hi[i] = a, b
        return lo, hi

    def bounds(self, p) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds with ``X_0`` fixed to the measured state ``x0 = p[:nx]``."""
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        lbw[self.x_index[0]] = p[:self.nx]
        ubw[self.x_index[0]] = p[:self.nx]
        return lbw, ubw

    def violation(self, w, p) -> float:
        """Largest violation of the constraints and bounds at ``w`` (continuity, inputs, states)."""
        g = np.asarray(self.g_fn(w, p)).ravel()
        lbw, ubw = self.bounds(p)
        return float(max(np.max(np.maximum(self.lbg - g, 0), initial=0), np.max(np.maximum(g - self.ubg, 0), initial=0),
                         np.max(np.maximum(lbw - w, 0)), np.max(np.maximum(w - ubw, 0))))

    def params(self, x0, xref, uref, u_prev) -> np.ndarray:
        """Parameter vector from x0 (nx,), xref (N+1, nx), uref (N, nu), u_prev (nu,)."""
        return np.concatenate([np.asarray(x0, float), np.asarray(xref, float).ravel(),
                               np.asarray(uref, float).ravel(), np.asarray(u_prev, float)])

    def states(self, w) -> np.ndarray:
        return np.asarray(w)[self.x_index]

    def block_inputs(self, w) -> np.ndarray:
        return np.asarray(w)[self.u_index]

    def interval_inputs(self, w) -> np.ndarray:
        """(N, nu): the input of each shooting interval."""
        return self.block_inputs(w)[self.block_of]

    def pack(self, X, U_blocks) -> np.ndarray:
        w = np.zeros(self.nw)
        w[self.x_index] = X
        w[self.u_index] = U_blocks
        return w

    def rollout(self, x0, u_intervals) -> np.ndarray:
        """States at the nodes under the discrete model F for the given interval inputs."""
        X = np.zeros((self.N + 1, self.nx))
        X[0] = x0
        Fm = self.F
        for k in range(self.N):
            X[k + 1] = np.asarray(Fm(X[k], u_intervals[k])).ravel()
        return X

    def blocks_from_intervals(self, u_intervals) -> np.ndarray:
        """Block inputs taking each block's first interval (inputs projected onto the box)."""
        U = np.asarray(u_intervals)[self.block_start]
        return np.clip(U, self.vehicle.u_lower, self.vehicle.u_upper)

    def shift(self, w) -> np.ndarray:
        """Warm start for the next sample: every interval input moved one interval earlier (the last
        repeated) and re-blocked; the node states shifted by one node, the last one propagated with
        the last input (dynamically consistent at the tail)."""
        X = self.states(w)
        u = self.interval_inputs(w)
        u_next = np.vstack([u[1:], u[-1:]])
        Ub = self.blocks_from_intervals(u_next)
        u_int = Ub[self.block_of]
        Xn = np.vstack([X[1:], np.asarray(self.F(X[-1], u_int[-1])).reshape(1, -1)])
        return self.pack(Xn, Ub)


__all__ = ["Ocp", "Weights", "default_weights", "parse_blocks", "MAX_HORIZON"]
