"""Special functions used by derived control laws, with defined singular behaviour.

These are SymPy ``Function`` classes that every codegen backend knows how to
print, so that a law has *the same* behaviour at its singular set in numpy,
CasADi and C:

* ``sat(z)``          -- ``z`` for ``|z| <= 1``, ``sgn(z)`` otherwise (boundary layer, (3.38)).
* ``spow(z, p)``      -- ``sgn(z) |z|^p``; defined as 0 at ``z = 0`` for ``p > 0``
  (finite-time reaching laws, (3.21), (3.26)).
* ``guard(d, eps)``   -- the denominator ``d`` pushed away from zero:
  ``d`` if ``|d| >= eps``, else ``eps`` with the sign of ``d`` (``+eps`` at exactly 0).
  Every division by a quantity that can vanish in a derived law is written
  ``n / guard(d, eps)``; the singular set is then the declared set ``|d| < eps``,
  reported through the status code of the generated function.
* ``sgn(z)``          -- SymPy's ``sign`` (0 at 0) is used directly.
"""
from __future__ import annotations

import sympy as sp


class sat(sp.Function):
    """Unit saturation: z for |z| <= 1, sgn(z) otherwise."""

    nargs = 1

    @classmethod
    def eval(cls, z):
        if z.is_number and z.is_extended_real:   # numeric constants, sqrt(15) included
            return sp.Max(-1, sp.Min(1, z))
        return None

    def fdiff(self, argindex=1):
        z = self.args[0]
        return sp.Piecewise((1, sp.Abs(z) <= 1), (0, True))

    def _eval_rewrite_as_Piecewise(self, z, **kwargs):
        return sp.Piecewise((-1, z < -1), (1, z > 1), (z, True))

    def _numpycode(self, printer):  # used by plain lambdify in tests and baselines
        return f"numpy.clip({printer._print(self.args[0])}, -1.0, 1.0)"


class spow(sp.Function):
    """Signed power sgn(z)|z|^p, continuous at z = 0 for p > 0."""

    nargs = 2

    @classmethod
    def eval(cls, z, p):
        if z.is_Number and p.is_Number:
            return sp.sign(z) * sp.Abs(z) ** p
        if p == 1:
            return z
        if z.is_zero and p.is_positive:
            # sgn(0)|0|^p = 0 for any p > 0, symbolic exponents included (the drag (3.8)
            # at rest); the same value every backend computes.
            return sp.Integer(0)
        return None

    def fdiff(self, argindex=1):
        z, p = self.args
        if argindex == 1:
            return p * sp.Abs(z) ** (p - 1)
        return spow(z, p) * sp.log(sp.Abs(z))

    def _eval_rewrite_as_Abs(self, z, p, **kwargs):
        return sp.sign(z) * sp.Abs(z) ** p

    def _numpycode(self, printer):
        z = printer._print(self.args[0])
        p = printer._print(self.args[1])
        return f"(numpy.sign({z})*numpy.abs({z})**({p}))"


class guard(sp.Function):
    """Denominator guard: d if |d| >= eps, else copysign(eps, d) (with +eps at d = 0)."""

    nargs = 2

    @classmethod
    def eval(cls, d, eps):
        if d.is_Number and eps.is_Number:
            return d if abs(d) >= eps else (eps if d >= 0 else -eps)
        return None

    def fdiff(self, argindex=1):
        # Away from the singular set the guard is the identity.
        return sp.Integer(1) if argindex == 1 else sp.Integer(0)

    def _numpycode(self, printer):
        d = printer._print(self.args[0])
        e = printer._print(self.args[1])
        return f"numpy.where(numpy.abs({d}) >= {e}, {d}, numpy.where({d} >= 0, {e}, -{e}))"


def unguard(expr: sp.Expr) -> sp.Expr:
    """Replace every guard(d, eps) by d: the mathematical law away from its singular set."""
    return expr.replace(lambda e: isinstance(e, guard), lambda e: e.args[0])


def guards_in(expr) -> list[sp.Expr]:
    """The guarded denominators of an expression (deterministic order)."""
    found = {g for g in sp.preorder_traversal(expr) if isinstance(g, guard)}
    return sorted(found, key=sp.default_sort_key)
