"""Reference trajectories (2.10)-(2.24): ramps, the no-crossing identity, and the symbolic
derivatives checked by finite differences along simulated trajectories."""
import math

import numpy as np
import pytest

from nhgen import project
import sympy as sp
from scipy.integrate import solve_ivp

from nhgen.cli import main
from nhgen.errors import ModelError
from nhgen.symbolic import trajectory as T
from nhgen.spec.functions import unguard
from nhgen.sim.robot import law


def test_ramp_boundary_conditions_2_15():
    dt, P, K = sp.symbols("dt P K", positive=True)
    p = T.ramp_polynomial(dt, P, K)
    assert sp.simplify(p.subs(dt, 0) - K / 100) == 0
    assert sp.simplify(p.subs(dt, P) - K) == 0
    for n in (1, 2):
        for end in (0, P):
            assert sp.simplify(sp.diff(p, dt, n).subs(dt, end)) == 0
    # monotone on [0, P]
    f = sp.lambdify(dt, sp.diff(p, dt).subs({P: 3, K: 1}))
    assert min(f(x) for x in np.linspace(0, 3, 50)) >= 0


def test_generated_ramp_is_c2_and_held():
    ts = np.linspace(-1.0, 8.0, 901)
    vals = np.array([law("reference", "ramp", "gain_ramp")({"t": t, "t0": 0.5, "period": 4.0, "final": 0.8,
                                                          "floor": 0.01})[0] for t in ts])
    assert vals[0, 0] == pytest.approx(0.008) and vals[-1, 0] == pytest.approx(0.8)
    h = ts[1] - ts[0]
    # derivatives match finite differences of the value (C^2 across both ends)
    assert np.max(np.abs(np.gradient(vals[:, 0], h) - vals[:, 1])) < 2e-3
    assert np.max(np.abs(np.gradient(vals[:, 1], h) - vals[:, 2])) < 5e-3


def test_limit_cycle_level_identity_never_crossing():
    """V' = -2 l (k1 xi1^2/a^2 + k2 xi2^2/b^2) for any motion of the centre and orientation."""
    ode = T.limit_cycle()
    xr, yr = ode.state
    a, b = sp.symbols("a b", positive=True)
    l, V, xi1, xi2 = T.ellipse_level(xr - T.signal("xo"), yr - T.signal("yo"), T.signal("phi"), a, b)
    resid = ode.total_derivative(V) + 2 * l * (T.signal("k1") * xi1 ** 2 / a ** 2 + T.signal("k2") * xi2 ** 2 / b ** 2)
    syms = sorted(resid.free_symbols, key=sp.default_sort_key)
    f = sp.lambdify(syms, resid)
    rng = np.random.default_rng(0)
    for _ in range(50):
        vals = rng.uniform(0.2, 1.5, len(syms)) * rng.choice([-1, 1], len(syms))
        vals = [abs(v) if s.name in ("a", "b") else v for s, v in zip(syms, vals)]
        assert abs(f(*vals)) < 1e-9


def test_coordinated_phase_error_dynamics():
    """With k1 = k2, the phase error obeys e' = -kappa Omega sin(e) (Section 2.3 design)."""
    ode = T.limit_cycle(coordinated=True)
    xr, yr = ode.state
    a, b = sp.symbols("a b", positive=True)
    l, V, xi1, xi2 = T.ellipse_level(xr - T.signal("xo"), yr - T.signal("yo"), T.signal("phi"), a, b)
    theta = sp.atan2(xi2 / b, xi1 / a)
    e = T.signal("theta_s") - theta
    kappa, Om = sp.Symbol("kappa", positive=True), T.signal("Omega")
    resid = unguard(ode.total_derivative(e) + kappa * Om * sp.sin(e)).subs(T.signal("k2"), T.signal("k1"))
    syms = sorted(resid.free_symbols, key=sp.default_sort_key)
    f = sp.lambdify(syms, resid)
    rng = np.random.default_rng(1)
    for _ in range(50):
        vals = {s: rng.uniform(-1, 1) for s in syms}
        for n in ("a", "b", "kappa", "Omega"):
            vals.update({s: rng.uniform(0.2, 0.9) for s in syms if s.name == n})
        vals.update({s: rng.choice([-1.0, 1.0]) for s in syms if s.name == "d"})
        assert abs(f(*[vals[s] for s in syms])) < 1e-9


def test_rates_override_for_vehicle_evaluated_reference():
    """total_derivative(rates=...) evaluates the ODE at a vehicle's position (USV use)."""
    ode = T.target_tracking()
    xr, yr = ode.state
    vx, vy = sp.symbols("vx vy", real=True)
    d2 = ode.total_derivative(ode.rhs[0], rates={xr: vx, yr: vy})
    k1 = T.signal("k1")
    expected = T.signal("xt", 2) - T.signal("k1", 1) * (xr - T.signal("xt")) - k1 * (vx - T.signal("xt", 1))
    assert sp.simplify(d2 - expected) == 0


def _signals_limit_cycle(t):
    """Moving centre on a circle, wobbling rotation, ramps active: every jet nonzero."""
    w = 0.4
    v = {"xo": 0.2 * math.cos(w * t), "yo": 0.1 * math.sin(w * t),
         "xo_d1": -0.2 * w * math.sin(w * t), "yo_d1": 0.1 * w * math.cos(w * t),
         "xo_d2": -0.2 * w ** 2 * math.cos(w * t), "yo_d2": -0.1 * w ** 2 * math.sin(w * t),
         "xo_d3": 0.2 * w ** 3 * math.sin(w * t), "yo_d3": -0.1 * w ** 3 * math.cos(w * t),
         "phi": 0.3 + 0.2 * t + 0.1 * math.sin(t), "phi_d1": 0.2 + 0.1 * math.cos(t),
         "phi_d2": -0.1 * math.sin(t), "phi_d3": -0.1 * math.cos(t), "a": 0.5, "b": 0.3, "d": -1.0}
    for name, final in (("k1", 0.8), ("k2", 0.6), ("Omega", 0.45)):
        k = law("reference", "ramp", "gain_ramp")({"t": t, "t0": 0.0, "period": 6.0, "final": final, "floor": 0.01})[0]
        v.update({name: k[0], f"{name}_d1": k[1], f"{name}_d2": k[2]})
    return v


def _signals_target(t):
    w = 0.5
    v = {"xt": math.cos(w * t), "yt": math.sin(w * t), "xt_d1": -w * math.sin(w * t), "yt_d1": w * math.cos(w * t),
         "xt_d2": -w ** 2 * math.cos(w * t), "yt_d2": -w ** 2 * math.sin(w * t),
         "xt_d3": w ** 3 * math.sin(w * t), "yt_d3": -w ** 3 * math.cos(w * t)}
    for name, final in (("k1", 0.8), ("k2", 0.5)):
        k = law("reference", "ramp", "gain_ramp")({"t": t, "t0": 0.0, "period": 6.0, "final": final, "floor": 0.01})[0]
        v.update({name: k[0], f"{name}_d1": k[1], f"{name}_d2": k[2]})
    return v


@pytest.mark.parametrize("bundle,prefix,signals,start", [
    ("limit_cycle", "limit_cycle", _signals_limit_cycle, (1.2, -0.7)),
    ("target_tracking", "target_tracking", _signals_target, (-1.0, 0.8)),
])
def test_derivatives_match_finite_differences_along_trajectory(bundle, prefix, signals, start):
    rhs = law("reference", bundle, f"{prefix}_rhs")
    full = law("reference", bundle, f"{prefix}_reference")

    def f(t, p):
        return rhs({**signals(t), "x_r": p[0], "y_r": p[1]})[0]

    sol = solve_ivp(f, (0, 5), start, method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
    h = 1e-3
    for t in (1.0, 2.5, 4.0):                 # inside the ramp: k', k'' nonzero
        d1 = [np.array(f(tt, sol.sol(tt))) for tt in (t - h, t, t + h)]
        out = full({**signals(t), "x_r": sol.sol(t)[0], "y_r": sol.sol(t)[1]})
        D1, D2, D3, post, rates, status = out
        assert status == 0
        fd2 = (d1[2] - d1[0]) / (2 * h)
        fd3 = (d1[2] - 2 * d1[1] + d1[0]) / h ** 2
        assert np.allclose(D1, d1[1], atol=1e-12)
        assert np.allclose(D2, fd2, rtol=1e-5, atol=1e-7), (D2, fd2)
        assert np.allclose(D3, fd3, rtol=1e-3, atol=1e-5), (D3, fd3)
        # posture (2.10), (2.11): omega_r = d theta_r / dt, v_r = |p'|
        hs = 1e-4
        ds = [np.array(f(tt, sol.sol(tt))) for tt in (t - hs, t + hs)]
        th = [math.atan2(d[1], d[0]) for d in ds]
        assert post[1] == pytest.approx(math.hypot(*d1[1]), rel=1e-12)
        assert post[2] == pytest.approx(math.remainder(th[1] - th[0], 2 * math.pi) / (2 * hs), rel=1e-6, abs=1e-7)
        # v_r' from the 3rd-order function against differences of v_r
        v = [math.hypot(*d) for d in d1]
        assert rates[0] == pytest.approx((v[2] - v[0]) / (2 * h), rel=1e-5, abs=1e-7)


@pytest.mark.parametrize("key,text,msg", [
    ("a", "a = 0.0", "must be positive"),
    ("b", "b = -0.3", "must be positive"),
    ("direction", "direction = 2", "counter-clockwise"),
    ("Omega", "Omega = 0", "must be positive"),
    ("k1", "k1 = -0.8", "must be positive"),
    ("period", "period = 0", "must be positive"),
])
def test_bad_trajectory_files(tmp_path, key, text, msg):
    src = (project.current().trajectories / "coordination.toml").read_text()
    lines = [text if ln.split("=")[0].strip() == key else ln for ln in src.splitlines()]
    p = tmp_path / "bad.toml"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ModelError, match=msg) as exc:
        T.load_trajectory(p)
    assert "bad.toml" in str(exc.value) and key in str(exc.value)


def test_bad_trajectory_unknown_key_and_cli_exit(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text((project.current().trajectories / "avoidance.toml").read_text() + "\n[rate]\nOmegaa = 1\n")
    with pytest.raises(ModelError, match="unknown key"):
        T.load_trajectory(p)
    assert main(["simulate", "robot-avoid", "--trajectory", str(p), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "rate.Omegaa" in err
