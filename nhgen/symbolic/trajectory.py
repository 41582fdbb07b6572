"""Reference trajectories as solutions of planar ODEs (thesis Section 2.2, (2.8)-(2.24)).

The reference point ``(x_r, y_r)`` solves ``p_r' = f(p_r, t)`` (2.8).  This module
builds ``f`` symbolically for the two families of the thesis and differentiates
it *along its own solution* to get the reference derivatives that tracking laws
need (the Kanayama law needs the 2nd, the USV tracking law the 3rd).

Exogenous signals
-----------------
Everything that moves on its own (a target, an ellipse centre, the ellipse
orientation, the ramped gains and orbit rate) is a *signal*: a symbol ``s`` with
a chain of derivative symbols ``s_d1, s_d2, ...``.  The total time derivative
(the Lie derivative along the trajectory ODE, extended to the jets of the
signals) is

    D e = de/dx_r * f_1 + de/dy_r * f_2 + sum_s sum_k de/ds_dk * s_d(k+1) + de/dt

so ``D^n f`` is the ``(n+1)``-th derivative of the reference as an explicit
function of the reference state and of the signals' derivatives up to the
order needed -- no numerical differencing anywhere.  A signal may instead have
a prescribed rate (``ReferenceODE.rates``), e.g. the coordination phase clock
``theta_s' = d * Omega``.

API
---
* :func:`target_tracking` -- (2.12), (2.13); moving target as error dynamics.
* :func:`limit_cycle` -- (2.16)-(2.22), elliptical orbit (2.18) with moving
  centre and rotating ellipse; ``coordinated=True`` adds the phase-slot law
  used for coordination (Section 2.3).
* :class:`ReferenceODE` -- ``rhs``, :meth:`~ReferenceODE.total_derivative`
  (optionally with user-supplied ``rates``, e.g. a vehicle's own velocity when
  the ODE is evaluated at the vehicle position), :meth:`~ReferenceODE.derivatives`,
  :meth:`~ReferenceODE.arguments`.
* :func:`reference_posture` -- (2.10), (2.11); :func:`posture_rates` -- their
  time derivatives (needs the 3rd derivative).
* :func:`ramp_polynomial`, :func:`gain_ramp` -- the 5th-order ramp (2.14),
  (2.15), (2.23), (2.24), with its 1st and 2nd derivatives.
* :func:`ellipse_level` -- ``l`` of (2.18) and the normalised radius ``V``.
* :func:`load_trajectory` -- ``models/trajectories/*.toml`` declarations.

Restoration of (2.19)-(2.22)
----------------------------
Work in the ellipse frame ``xi = R(phi)^T (p_r - p_o)``.  The particle motion on
the orbit is ``xi1' = -d Omega (a/b) xi2``, ``xi2' = d Omega (b/a) xi1`` (it solves
``xi = (a cos(Omega t), b sin(Omega t))``), and the attraction acts along the
ellipse axes: ``xi_i' += -k_i xi_i l``.  With ``V = (xi1/a)^2 + (xi2/b)^2`` and
``l = V - 1``::

    V' = -2 l (k1 xi1^2/a^2 + k2 xi2^2/b^2)

whose sign is that of ``-l`` for *any* positive ``k1, k2``: ``V -> 1`` from
either side and the orbit is never crossed.  Back in the inertial frame the
rotating ellipse adds ``phi' J (p_r - p_o)`` (``J`` the rotation by +90 deg) and
the moving centre adds ``p_o'``.  For ``phi = 0``, or ``k1 = k2``, this is
exactly the inertial form (2.17) printed in the thesis.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import sympy as sp

from ..spec.functions import guard
from ..spec.walk import free_symbols

__all__ = [
    "t", "ReferenceODE", "signal", "target_tracking", "limit_cycle", "reference_posture",
    "posture_rates", "ramp_polynomial", "gain_ramp", "ellipse_level", "TrajectorySpec",
    "load_trajectory", "V_EPS",
]

#: explicit time
t = sp.Symbol("t", real=True)

#: denominator guard of omega_r (2.11): |p_r'|^2 below this (m^2/s^2) is a stopped reference
V_EPS = 1e-8

_CHAIN = re.compile(r"^(?P<base>.+?)_d(?P<k>[1-9][0-9]*)$")


def signal(name: str, k: int = 0) -> sp.Symbol:
    """The ``k``-th time derivative symbol of signal ``name`` (``name``, ``name_d1``, ...)."""
    return sp.Symbol(name if k == 0 else f"{name}_d{k}", real=True)


@dataclass(frozen=True)
class ReferenceODE:
    """A planar reference ODE ``(x_r, y_r)' = rhs`` (2.8) with exogenous signals.

    ``signals`` are the base names of exogenous signals with derivative chains;
    ``groups`` maps an argument name (for generated code) to the signal names it
    packs, component-interleaved per derivative order (``xo, yo, xo_d1, yo_d1, ...``);
    ``rates`` prescribes the derivative of a signal symbol instead of its chain;
    ``parameters`` are constants.
    """

    name: str
    state: tuple[sp.Symbol, sp.Symbol]
    rhs: tuple[sp.Expr, sp.Expr]
    signals: tuple[str, ...]
    groups: tuple[tuple[str, tuple[str, ...]], ...]
    parameters: tuple[sp.Symbol, ...]
    rates: Mapping[sp.Symbol, sp.Expr] = field(default_factory=dict)
    doc: str = ""

    # -- total derivative ---------------------------------------------------
    def _rate(self, s: sp.Symbol, rates: Mapping[sp.Symbol, sp.Expr]):
        if s in rates:
            return rates[s]
        if s == self.state[0]:
            return self.rhs[0]
        if s == self.state[1]:
            return self.rhs[1]
        if s in self.rates:
            return self.rates[s]
        if s == t:
            return sp.Integer(1)
        if s.name in self.signals:
            return signal(s.name, 1)
        m = _CHAIN.match(s.name)
        if m and m.group("base") in self.signals:
            return signal(m.group("base"), int(m.group("k")) + 1)
        return sp.Integer(0)          # a parameter

    def total_derivative(self, expr, rates: Mapping[sp.Symbol, sp.Expr] | None = None) -> sp.Expr:
        """``d/dt expr`` along the reference ODE (a Lie derivative extended to the signal jets).

        ``rates`` overrides the derivative of any symbol, e.g. ``{x_r: vehicle_xdot}``
        when the ODE is evaluated at a vehicle's position rather than on its own state.
        """
        rates = dict(rates or {})
        expr = sp.sympify(expr)
        out = sp.Integer(0)
        for s in sorted(expr.free_symbols, key=sp.default_sort_key):
            r = self._rate(s, rates)
            if r != 0:
                out += sp.diff(expr, s) * r
        return out

    def derivatives(self, order: int = 3, rates: Mapping[sp.Symbol, sp.Expr] | None = None
                    ) -> list[tuple[sp.Expr, sp.Expr]]:
        """``[p_r', p_r'', ..., p_r^(order)]``, each a pair ``(x, y)``, by repeated :meth:`total_derivative`."""
        if order < 1:
            raise ValueError("order must be >= 1")
        out = [tuple(self.rhs)]
        for _ in range(order - 1):
            out.append(tuple(self.total_derivative(e, rates) for e in out[-1]))
        return out

    # -- generated-code arguments -------------------------------------------
    def arguments(self, exprs: Iterable[sp.Expr], parameter_values: Mapping[sp.Symbol, float] | None = None):
        """Codegen :class:`~nhgen.spec.ir.Argument` list covering the free symbols of ``exprs``.

        Order: ``state``, then each group with the derivative orders that occur
        (always from order 0), then ``time`` if used, then ``params``.
        """
        from ..spec.ir import Argument
        free = free_symbols(*exprs)          # each distinct node once (spec/walk.py)
        args = [Argument("state", self.state, "reference position x_r, y_r (m)")]
        covered = set(self.state)
        for gname, names in self.groups:
            depth = -1
            for n in names:
                for s in free:
                    if s.name == n:
                        depth = max(depth, 0)
                    m = _CHAIN.match(s.name)
                    if m and m.group("base") == n:
                        depth = max(depth, int(m.group("k")))
            if depth < 0:
                continue
            syms = tuple(signal(n, k) for k in range(depth + 1) for n in names)
            covered.update(syms)
            args.append(Argument(gname, syms, f"{', '.join(names)} and time derivatives to order {depth}"))
        if t in free:
            args.append(Argument("time", (t,), "time (s)"))
            covered.add(t)
        params = tuple(p for p in self.parameters if p in free)
        covered.update(params)
        if params:
            vals = parameter_values or {}
            nominal = tuple(float(vals.get(p, 1.0)) for p in params)
            args.append(Argument("params", params, "trajectory parameters", is_parameters=True, nominal=nominal))
        missing = sorted(free - covered, key=sp.default_sort_key)
        if missing:
            raise ValueError(f"{self.name}: symbols not covered by any argument: {missing}")
        return args


# --------------------------------------------------------------------------- (2.10), (2.11)
def reference_posture(d1: Sequence[sp.Expr], d2: Sequence[sp.Expr], eps: float = V_EPS):
    """``(theta_r, v_r, omega_r)`` from the first two reference derivatives (2.10), (2.11).

    ``omega_r = (x' y'' - y' x'') / v_r^2`` is the curvature rate from the
    nonholonomic constraint (2.1); ``v_r^2`` is guarded (a stopped reference).
    """
    xd, yd = d1
    xdd, ydd = d2
    v2 = xd ** 2 + yd ** 2
    theta_r = sp.atan2(yd, xd)
    v_r = sp.sqrt(v2)
    omega_r = (xd * ydd - yd * xdd) / guard(v2, sp.Float(eps))
    return theta_r, v_r, omega_r


def posture_rates(d1, d2, d3, eps: float = V_EPS):
    """``(v_r', omega_r')``: time derivatives of (2.11), using the 3rd reference derivative."""
    xd, yd = d1
    xdd, ydd = d2
    xddd, yddd = d3
    v2 = xd ** 2 + yd ** 2
    g = guard(v2, sp.Float(eps))
    vdot = (xd * xdd + yd * ydd) / guard(sp.sqrt(v2), sp.Float(math.sqrt(eps)))
    cross = xd * ydd - yd * xdd
    wdot = (xd * yddd - yd * xddd) / g - 2 * cross * (xd * xdd + yd * ydd) / g ** 2
    return vdot, wdot


# --------------------------------------------------------------------------- (2.14), (2.15)
def ramp_polynomial(dt: sp.Expr, period: sp.Expr, final: sp.Expr, floor=sp.Rational(1, 100)) -> sp.Expr:
    """The 5th-order ramp (2.14) with coefficients solved from the six conditions (2.15).

    ``k(0) = floor*final``, ``k(period) = final``, ``k' = k'' = 0`` at both ends;
    ``dt = t - t0``.  The same polynomial ramps the orbit rate (2.23), (2.24).
    """
    c = sp.symbols("c0:6", real=True)
    tau = sp.Symbol("tau", real=True)
    poly = sum(ci * tau ** i for i, ci in enumerate(c))
    conds = [poly.subs(tau, 0) - floor * final, poly.subs(tau, period) - final]
    for n in (1, 2):
        d = sp.diff(poly, tau, n)
        conds += [d.subs(tau, 0), d.subs(tau, period)]
    sol = sp.solve(conds, c, dict=True)[0]
    return sp.expand(poly.subs(sol)).subs(tau, dt)


def gain_ramp(time: sp.Expr, t0: sp.Expr, period: sp.Expr, final: sp.Expr, floor=sp.Rational(1, 100)):
    """``(k, k', k'')`` of the ramp (2.14), (2.15), held at ``final`` after ``t0 + period``.

    The polynomial is evaluated at ``clip(t - t0, 0, period)``; because its 1st
    and 2nd derivatives vanish at both ends, the clipped derivatives are the
    exact derivatives of the C^2 piecewise ramp.
    """
    dt = sp.Symbol("dt_ramp", real=True)
    p = ramp_polynomial(dt, period, final, floor)
    clipped = sp.Min(sp.Max(time - t0, 0), period)
    return tuple(sp.diff(p, dt, n).subs(dt, clipped) for n in range(3))


# --------------------------------------------------------------------------- (2.12), (2.13)
def target_tracking(moving: bool = True) -> ReferenceODE:
    """Target tracking (2.12), (2.13): ``x_i' = -k_i x_i`` with ``x = p_r - p_t``.

    For a moving target this is the error dynamics, so ``p_r' = p_t' - K (p_r - p_t)``.
    Signals: target ``xt, yt`` and ramped gains ``k1, k2``.
    """
    xr, yr = sp.symbols("x_r y_r", real=True)
    xt, yt, k1, k2 = (signal(n) for n in ("xt", "yt", "k1", "k2"))
    x1, x2 = xr - xt, yr - yt                                  # (2.12)
    rhs = (-k1 * x1, -k2 * x2)                                 # (2.13)
    if moving:
        rhs = (signal("xt", 1) + rhs[0], signal("yt", 1) + rhs[1])
    return ReferenceODE(
        "target_tracking", (xr, yr), rhs, ("xt", "yt", "k1", "k2"),
        (("target", ("xt", "yt")), ("gains", ("k1", "k2"))), (),
        doc="target tracking (2.12), (2.13); moving target as error dynamics")


# --------------------------------------------------------------------------- (2.16)-(2.22)
def ellipse_level(x1, x2, phi, a, b):
    """``(l, V, xi1, xi2)`` of the ellipse (2.18): ``l = V - 1``, ``xi`` the ellipse-frame coordinates."""
    c, s = sp.cos(phi), sp.sin(phi)
    xi1 = c * x1 + s * x2
    xi2 = -s * x1 + c * x2
    V = (xi1 / a) ** 2 + (xi2 / b) ** 2
    return V - 1, V, xi1, xi2


def limit_cycle(coordinated: bool = False, phase_eps: float = 1e-6) -> ReferenceODE:
    """Elliptical limit cycle (2.16)-(2.22) with moving centre and rotating ellipse.

    Signals: centre ``xo, yo``; orientation ``phi``; gains ``k1, k2`` (ellipse
    axes); orbit rate ``Omega``.  Parameters: semi-axes ``a, b`` and direction
    ``d = +1`` (counter-clockwise) or ``-1``.

    ``coordinated=True`` (Section 2.3): the orbit rate of this reference becomes
    ``Omega (1 + kappa d sin(theta_s - theta))`` where ``theta = atan2(xi2/b, xi1/a)``
    is its phase on the ellipse and ``theta_s`` its phase slot, a clock with
    ``theta_s' = d Omega``.  With ``k1 = k2`` the phase error ``e = theta_s - theta``
    obeys ``e' = -kappa Omega sin(e)``; the radial dynamics (and so the
    no-crossing property) are unchanged.
    """
    xr, yr = sp.symbols("x_r y_r", real=True)
    a, b = sp.symbols("a b", positive=True)
    d = sp.Symbol("d", real=True)
    xo, yo, phi, k1, k2, Om = (signal(n) for n in ("xo", "yo", "phi", "k1", "k2", "Omega"))
    x1, x2 = xr - xo, yr - yo                                   # (2.16)
    l, V, xi1, xi2 = ellipse_level(x1, x2, phi, a, b)           # (2.18)
    params = [a, b, d]
    signals = ["xo", "yo", "phi", "k1", "k2", "Omega"]
    groups = [("centre", ("xo", "yo")), ("orientation", ("phi",)), ("gains", ("k1", "k2")),
              ("rate", ("Omega",))]
    rates = {}
    rate = Om
    if coordinated:
        kappa = sp.Symbol("kappa", positive=True)
        ths = signal("theta_s")
        params.append(kappa)
        signals.append("theta_s")
        groups.append(("phase", ("theta_s",)))
        rates[ths] = d * Om                                     # the slot clock
        rho = guard(sp.sqrt(V), sp.Float(phase_eps))
        cos_th, sin_th = xi1 / a / rho, xi2 / b / rho
        sin_err = sp.sin(ths) * cos_th - sp.cos(ths) * sin_th   # sin(theta_s - theta)
        rate = Om * (1 + kappa * d * sin_err)
    # particle motion on the orbit, ellipse frame: restored (2.19), (2.20)
    g1 = -d * rate * (a / b) * xi2
    g2 = d * rate * (b / a) * xi1
    # attraction along the ellipse axes (2.17)
    xi1_dot = g1 - k1 * xi1 * l
    xi2_dot = g2 - k2 * xi2 * l
    # back to the inertial frame, rotating ellipse and moving centre: restored (2.21), (2.22)
    c, s = sp.cos(phi), sp.sin(phi)
    phid = signal("phi", 1)
    x1_dot = c * xi1_dot - s * xi2_dot - phid * x2
    x2_dot = s * xi1_dot + c * xi2_dot + phid * x1
    rhs = (signal("xo", 1) + x1_dot, signal("yo", 1) + x2_dot)
    name = "coordinated_cycle" if coordinated else "limit_cycle"
    return ReferenceODE(name, (xr, yr), rhs, tuple(signals), tuple(groups), tuple(params), rates,
                        doc="elliptical limit cycle (2.16)-(2.22)"
                            + (", coordinated phase slots (Section 2.3)" if coordinated else ""))


def cycle_phase(ode: ReferenceODE):
    """``(theta, l)``: phase ``atan2(xi2/b, xi1/a)`` on the ellipse and the level ``l`` (2.18)."""
    xr, yr = ode.state
    a, b = sp.symbols("a b", positive=True)
    l, V, xi1, xi2 = ellipse_level(xr - signal("xo"), yr - signal("yo"), signal("phi"), a, b)
    return sp.atan2(xi2 / b, xi1 / a), l


# --------------------------------------------------------------------------- declarations
# The trajectory files are read by the one loader in nhgen.model (no SymPy, no file I/O here).
from ..model.settings import TrajectorySpec, load_trajectory  # noqa: E402,F401
