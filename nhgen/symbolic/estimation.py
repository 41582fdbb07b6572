"""Extended Kalman filters derived from the model file (SymPy, no file I/O).

The filter of a vehicle is assembled from three derived pieces:

* the **discrete process model** ``x_{k+1} = f(x_k, u_k)``:
  - the robot: the encoder odometry (2.4) on the wheel increments ``u = (dphiR, dphiL)``
    (:func:`nhgen.symbolic.robot_laws.odometry_update`, the same discretisation as the
    odometry the thesis runs on the brick);
  - the vessel: forward Euler of the model's equations (3.1)-(3.8),
    ``f = x + T rhs(x, u)`` with ``u = (f, T)`` the commanded surge force and yaw moment;
* its **Jacobians** ``F = df/dx`` and ``G = df/du``, by differentiation of ``f``;
* the **measurement model** of the camera: ``h(x)`` = the measured states (the LED pose,
  Appendix A), ``H = dh/dx``.

Predict: ``x+ = f(x, u)``, ``P+ = F P F^T + Q`` with ``Q = G diag(var_u) G^T`` (robot:
wheel-increment noise ``(slip d)^2 + sigma^2``) or ``Q = diag(sigma^2) T`` (vessel).
Update (Joseph form, valid for any gain): ``nu = z - h(x)`` with angle components wrapped
by ``atan2(sin nu, cos nu)``, ``S = H P H^T + R``, ``K = P H^T S^-1``, ``x+ = x + K nu``,
``P+ = (I - K H) P (I - K H)^T + K R K^T``, and the normalised innovation squared
``NIS = nu^T S^-1 nu`` for the Mahalanobis gate.  ``S^-1`` is the adjugate over a guarded
determinant, so a singular ``S`` sets the SINGULAR status in every backend.

Covariances travel as their upper triangle, row by row (``P_x_x, P_x_y, ..., P_omega_omega``).
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from ..spec.functions import guard

#: guard on det(S): the camera variances are at least 1e-6, so det(S) >= 1e-18 for three
#: measured states; below this the update is singular and reported as such
DET_EPS = 1e-30


def covariance_symbols(names) -> sp.Matrix:
    """A symmetric matrix of symbols ``P_<a>_<b>`` (``a <= b`` in the order of ``names``)."""
    n = len(names)
    M = sp.zeros(n, n)
    for i in range(n):
        for j in range(i, n):
            s = sp.Symbol(f"P_{names[i]}_{names[j]}", real=True)
            M[i, j] = M[j, i] = s
    return M


def upper(M: sp.Matrix) -> tuple:
    """Upper triangle of a square matrix, row by row."""
    n = M.shape[0]
    return tuple(M[i, j] for i in range(n) for j in range(i, n))


def upper_names(names, prefix="P") -> tuple[str, ...]:
    n = len(names)
    return tuple(f"{prefix}_{names[i]}_{names[j]}" for i in range(n) for j in range(i, n))


def wrap(a):
    """Angle wrapped to (-pi, pi]: ``atan2(sin a, cos a)``."""
    return sp.atan2(sp.sin(a), sp.cos(a))


def inverse(S: sp.Matrix) -> sp.Matrix:
    """``S^-1`` as the adjugate over the guarded determinant (no pivoting, the same in every backend)."""
    return S.adjugate() / guard(S.det(), DET_EPS)


@dataclass(frozen=True)
class Process:
    """The discrete process model of one filter step."""

    state: tuple            # x_k symbols
    input: tuple            # u_k symbols
    f: sp.Matrix            # x_{k+1}
    F: sp.Matrix            # df/dx
    G: sp.Matrix            # df/du
    Q: sp.Matrix            # process noise covariance
    noise: tuple            # noise parameter symbols, in order


def odometry_process(model, slip, sigma) -> Process:
    """Robot: (2.4) on the increments; each increment has variance ``(slip d)^2 + sigma^2``."""
    from .robot_laws import odometry_update
    (dR, dL), nxt = odometry_update(model)
    x = tuple(model.x)
    f = sp.Matrix(nxt)
    F = f.jacobian(x)
    G = f.jacobian((dR, dL))
    var_u = sp.diag((slip * dR) ** 2 + sigma ** 2, (slip * dL) ** 2 + sigma ** 2)
    return Process(x, (dR, dL), f, F, G, G * var_u * G.T, (slip, sigma))


def euler_process(model, dt, sigmas) -> Process:
    """Vessel: ``x + T rhs(x, u)`` (forward Euler of (3.1)-(3.8)); ``Q = diag(sigma^2) T``."""
    x = tuple(model.x)
    u = tuple(model.u)
    rhs = sp.Matrix(model.rhs)
    f = sp.Matrix(x) + dt * rhs
    F = sp.eye(len(x)) + dt * rhs.jacobian(x)
    G = dt * rhs.jacobian(u)
    Q = sp.diag(*[s ** 2 * dt for s in sigmas])
    return Process(x, u, f, F, G, Q, (dt, *sigmas))


def predict(proc: Process, P: sp.Matrix):
    """EKF predict: ``x+ = f``, ``P+ = F P F^T + Q``."""
    return proc.f, proc.F * P * proc.F.T + proc.Q


@dataclass(frozen=True)
class Update:
    state: sp.Matrix
    cov: sp.Matrix
    innovation: sp.Matrix
    nis: sp.Expr
    H: sp.Matrix


def measurement_update(x, P: sp.Matrix, h: sp.Matrix, z, R: sp.Matrix, angle_rows=()) -> Update:
    """EKF update in Joseph form with the wrapped innovation and the NIS."""
    x = sp.Matrix(x)
    H = h.jacobian(list(x))
    nu = sp.Matrix([wrap(z[i] - h[i]) if i in angle_rows else z[i] - h[i] for i in range(len(z))])
    S = H * P * H.T + R
    Si = inverse(S)
    PHt = P * H.T
    K = PHt * Si
    I_KH = sp.eye(len(x)) - K * H
    Pn = I_KH * P * I_KH.T + K * R * K.T
    nis = (nu.T * Si * nu)[0, 0]
    return Update(x + K * nu, Pn, nu, nis, H)


def camera_model(model, measures) -> tuple[sp.Matrix, tuple, tuple[int, ...]]:
    """``h(x)``: the camera measures the listed states (the LED pose); rows that are angles."""
    by_name = {s.name: s for s in model.states}
    h = sp.Matrix([by_name[m].symbol for m in measures])
    z = tuple(sp.Symbol(f"z_{m}", real=True) for m in measures)
    angle_rows = tuple(i for i, m in enumerate(measures) if by_name[m].angle)
    return h, z, angle_rows
