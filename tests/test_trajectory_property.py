"""Property: a reference starting outside a limit cycle converges to it and never crosses it,
also while the ellipse moves and rotates (2.16)-(2.24); one starting inside stays inside."""
import math

import numpy as np
from hypothesis import HealthCheck, example, given, settings, strategies as st
from scipy.integrate import solve_ivp

from nhgen.sim.robot import Cycle, Ramp, ReferenceGenerator

cycles = st.builds(
    dict,
    a=st.floats(0.2, 1.0), b=st.floats(0.2, 1.0), phi=st.floats(-math.pi, math.pi),
    direction=st.sampled_from([1.0, -1.0]),
    vx=st.floats(-0.1, 0.1), vy=st.floats(-0.1, 0.1), phi_rate=st.floats(-0.3, 0.3),
    Omega=st.floats(0.1, 1.0), k1=st.floats(0.3, 1.5), k2=st.floats(0.3, 1.5),
    angle=st.floats(-math.pi, math.pi), scale=st.floats(1.1, 3.0), period=st.floats(0.5, 4.0),
)


def _run(c, start_scale, T=25.0):
    cyc = Cycle(a=c["a"], b=c["b"], phi=c["phi"], direction=c["direction"], centre=(0.1, -0.2),
                centre_velocity=(c["vx"], c["vy"]), phi_rate=c["phi_rate"], Omega=c["Omega"], k1=c["k1"], k2=c["k2"])
    # start on the ray at `angle` (ellipse frame), `start_scale` times the orbit's radius there
    ca, sa = math.cos(c["angle"]), math.sin(c["angle"])
    xi = np.array([c["a"] * ca, c["b"] * sa]) * start_scale
    cp, sp_ = math.cos(c["phi"]), math.sin(c["phi"])
    start = (0.1 + cp * xi[0] - sp_ * xi[1], -0.2 + sp_ * xi[0] + cp * xi[1])
    gen = ReferenceGenerator(start, cyc, Ramp(period=c["period"]))
    sol = solve_ivp(lambda t, p: gen.rate(t, p), (0, T), start, method="DOP853", rtol=1e-12, atol=1e-14,
                    dense_output=True)
    ts = np.linspace(0, T, 1500)
    levels = np.array([cyc.level(*sol.sol(t), t) for t in ts])
    return levels


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(cycles)
@example({'a': 1.0, 'b': 1.0, 'phi': 0.0, 'direction': -1.0, 'vx': 0.0, 'vy': 0.0, 'phi_rate': 0.25,
          'Omega': 1.0, 'k1': 1.5, 'k2': 0.625, 'angle': 0.0, 'scale': 1.5, 'period': 1.0})
@example({'a': 0.9, 'b': 0.2, 'phi': 1.0, 'direction': 1.0, 'vx': 0.1, 'vy': -0.1, 'phi_rate': -0.3,
          'Omega': 1.0, 'k1': 0.3, 'k2': 1.5, 'angle': 2.0, 'scale': 3.0, 'period': 0.5})
def test_outside_start_converges_without_crossing(c):
    levels = _run(c, c["scale"])
    assert levels[0] > 0
    # never crosses the orbit (1e-9: the integrator's accuracy at rtol 1e-12 on V ~ 1)
    assert np.all(levels > -1e-9), levels.min()
    assert abs(levels[-1]) < 1e-3                       # converged to it


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(cycles, st.floats(0.3, 0.9))
def test_inside_start_stays_inside_and_converges(c, s):
    """Documented behaviour for a start inside the orbit: converges from inside, never crosses out."""
    levels = _run(c, s)
    assert levels[0] < 0
    assert np.all(levels < 1e-9), levels.max()
    assert abs(levels[-1]) < 1e-3
