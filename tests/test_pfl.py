"""The USV partial feedback linearisation (3.9)-(3.17), checked independently of its derivation.

The raw model (3.1)-(3.6) with linear drag is integrated numerically under
arbitrary inputs.  Along the trajectory the coordinates z = Phi(x) are computed
from the states, differentiated with finite differences, and compared with the
derived state equations evaluated at the numerically observed accelerations
u1 = omegadot, u2 = vxdot.
"""
from __future__ import annotations

import numpy as np
import sympy as sp
from scipy.integrate import solve_ivp

from nhgen.model import load_model
from nhgen.symbolic.pfl import derive_pfl


def test_pfl_form_matches_thesis_shape():
    p = derive_pfl(load_model("usv"))
    z1, z2, z3, z4, z5, z6 = p.z
    u1, u2 = p.v
    dr, mr = p.abbreviations
    expected = sp.Matrix([z5, z6 + z3 * z5, z4 - z2 * z5, -dr * z4 - mr * z5 * z6, u1, u2])
    assert (p.zdot - expected).applyfunc(sp.simplify) == sp.zeros(6, 1)   # published form (3.17)


def test_pfl_against_simulation_of_the_raw_model():
    model = load_model("usv").with_variant("linear")
    p = derive_pfl(load_model("usv"))
    nominal = model.nominal()
    xs_val = (2.0, 2.0, np.pi / 2)
    ref_sub = dict(zip(p.reference, xs_val))
    x = list(model.x)
    u = list(model.u)
    rhs = sp.lambdify((x, u), model.rhs.subs(nominal), "numpy")
    phi = sp.lambdify([x], p.coordinates.subs(ref_sub), "numpy")
    ab = {s: float(e.subs(nominal)) for s, e in p.abbreviations.items()}
    zdot = sp.lambdify((p.z, p.v), p.zdot.subs(ab), "numpy")

    def inputs(t):  # arbitrary smooth excitation within the actuator range
        return np.array([0.8 + 0.6 * np.sin(1.3 * t), 0.04 * np.sin(2.1 * t + 0.3)])

    def f(t, s):
        return np.ravel(rhs(s, inputs(t)))

    sol = solve_ivp(f, (0, 6), [0.47, 0.28, 0.0, 0.05, 0.0, 0.0], rtol=1e-11, atol=1e-12, dense_output=True)
    assert sol.success
    h = 1e-4
    worst = 0.0
    for t in np.linspace(0.5, 5.5, 40):
        s = sol.sol(t)
        dz_fd = (np.ravel(phi(sol.sol(t + h))) - np.ravel(phi(sol.sol(t - h)))) / (2 * h)
        acc = np.ravel(f(t, s))
        v = (acc[5], acc[3])               # u1 = omegadot, u2 = vxdot, observed
        dz = np.ravel(zdot(np.ravel(phi(s)), v))
        worst = max(worst, np.max(np.abs(dz - dz_fd)) / (1 + np.max(np.abs(dz))))
    assert worst < 1e-6


def test_input_transformation_realises_the_new_inputs():
    """(3.27)-(3.28): applying the derived f, T to the raw model gives omegadot = u1, vxdot = u2."""
    model = load_model("usv").with_variant("linear")
    p = derive_pfl(load_model("usv"))
    rng = np.random.default_rng(3)
    nominal = model.nominal()
    for _ in range(20):
        state = dict(zip(model.x, rng.uniform(-1, 1, 6)))
        v = dict(zip(p.v, rng.uniform(-1, 1, 2)))
        inp = {k: e.subs(state).subs(v).subs(nominal) for k, e in p.input_map.items()}
        acc = model.rhs.subs(state).subs(inp).subs(nominal)
        assert abs(float(acc[5]) - float(v[p.v[0]])) < 1e-12
        assert abs(float(acc[3]) - float(v[p.v[1]])) < 1e-12
