"""Independent checks of the derived sliding-mode laws (Chapter 3)."""
import numpy as np
import pytest
import sympy as sp

from nhgen.errors import ModelError
from nhgen.spec.functions import unguard
from nhgen.symbolic.smc import load_controller
from nhgen.symbolic.smc_laws import setpoint_law, tracking_law


def test_b_is_m22_vrx_minus_m11_vx():
    ctl, L = tracking_law()
    m = ctl.model
    m11, m22, m33 = (m.parameters[k].symbol for k in ("m11", "m22", "m33"))
    vrx, vx = ctl.scope["vrx"], m.symbol("vx")
    T = m.symbol("T")
    # coefficient of T in m22 m33 s2dot, taken from the raw surface derivative (3.45)-(3.50)
    coeff = sp.expand(L.equations["s2"]).diff(T) * m22 * m33
    assert sp.simplify(coeff - (m22 * vrx - m11 * vx)) == 0
    assert sp.simplify(L.robust["s2"]["b"] - (m22 * vrx - m11 * vx)) == 0


def test_k1_is_3_42():
    ctl, L = tracking_law()
    m = ctl.model
    P = {k: m.parameters[k] for k in ("m11", "m22", "d1")}
    vx, vy, om = (m.symbol(n) for n in ("vx", "vy", "omega"))
    h = L.robust["s1"]["h"]
    expected = (P["m22"].uncertainty * sp.Abs(vy * om) + P["d1"].uncertainty * sp.Abs(h.diff(P["d1"].symbol))
                + P["m11"].uncertainty * sp.Abs(h.diff(P["m11"].symbol)) + P["m11"].symbol * ctl.gains["eta1"].symbol)
    rng = np.random.default_rng(1)
    syms = sorted(L.robust["s1"]["k"].free_symbols | expected.free_symbols, key=str)
    fk = sp.lambdify(syms, L.robust["s1"]["k"] - expected)
    for _ in range(20):
        vals = [abs(rng.normal(0.3, 0.1)) for _ in syms]
        assert abs(fk(*vals)) < 1e-12
    # h of s1 is the nominal force (3.37): -m22 vy omega + d1 vx^a1 + m11 sr1
    assert sp.simplify(h.diff(P["m22"].symbol) + vy * om) == 0


def test_sliding_phase_lyapunov_symbolic():
    """(3.30)-(3.32): on s1 = s2 = s3 = 0 the reduced (z1, z2, z3) dynamics have
    Vdot = -lam z1^2 - mu z2^2 - dr z3^2 for V = (z1^2 + z2^2 + z3^2)/2."""
    ctl, L = setpoint_law()
    z1, z2, z3, z4, z5, z6 = ctl.states
    lam, dr, mr = ctl.gains["lam"].symbol, *ctl.abbreviations
    mu = ctl.scope["mu"]
    on_surfaces = {z5: -lam * z1, z6: -mu * z2, z4: -dr * z3}
    for name in ("s1", "s2", "s3"):
        assert sp.simplify(ctl.surfaces[name].subs(on_surfaces)) == 0
    zdot = [ctl.rhs[z].subs(on_surfaces) for z in (z1, z2, z3)]
    V = (z1 ** 2 + z2 ** 2 + z3 ** 2) / 2
    Vdot = sp.expand(sum(V.diff(z) * d for z, d in zip((z1, z2, z3), zdot)))
    assert sp.simplify(Vdot + lam * z1 ** 2 + mu * z2 ** 2 + dr * z3 ** 2) == 0
    # the remaining states follow: z4 = -dr z3, z5 = -lam z1, z6 = -mu z2 -> 0
    # the rates are positive: lam by its gain interval, mu = dr = d2/m22 with positive d2, m22 (3.17), (3.23)
    vals = {str(p.symbol): p.value for p in ctl.model.parameters.values()}
    vals.update(dr=vals["d2"] / vals["m22"], mr=vals["m11"] / vals["m22"])      # (3.17)
    for c in (mu, dr):
        assert float(sp.sympify(c).subs({sym: vals[str(sym)] for sym in sp.sympify(c).free_symbols})) > 0
    assert ctl.gains["lam"].value > 0


def test_setpoint_s1_law_is_3_21():
    ctl, L = setpoint_law()
    z1, z2, z3, z4, z5, z6 = ctl.states
    u1 = ctl.inputs[0]
    lam, beta1, gamma1 = (ctl.gains[k].symbol for k in ("lam", "beta1", "gamma1"))
    s1 = lam * z1 + z5
    from nhgen.symbolic.smc import capped_spow
    Ts = ctl.gains["Ts"].symbol
    law = unguard(L.raw_inputs[u1])
    # (3.21) with its slope capped at the sample time: u1 = -beta1 capped_spow(s1, gamma1, beta1 Ts) - lam z5
    assert sp.simplify(law - (-beta1 * capped_spow(s1, gamma1, beta1 * Ts) - lam * z5)) == 0
    gains = {lam: 1, beta1: 1, gamma1: sp.Rational(1, 2), Ts: sp.Rational(1, 100)}
    # where |s1|^(1-gamma1) >= beta1 Ts it is (3.21) itself ...
    at = {z1: sp.Rational(1, 2), z5: sp.Rational(1, 10)}             # s1 = 0.6
    s1v = float(s1.subs(gains).subs(at))
    assert abs(float(law.subs(gains).subs(at)) - (-np.sign(s1v) * abs(s1v) ** 0.5 - 0.1)) < 1e-12
    # ... and below it the law reaches s1 = 0 in one sample: s1dot = -s1/Ts
    at = {z1: sp.Rational(1, 10 ** 5), z5: 0}                            # s1 = 1e-5
    assert abs(float(law.subs(gains).subs(at)) - (-1e-5 / 0.01)) < 1e-12
    # s4 = s3dot = -mr z5 s2 (3.24)
    mr = [a for a in ctl.abbreviations if str(a) == "mr"][0]
    assert sp.simplify(L.surfaces["s4"] + mr * z5 * ctl.surfaces["s2"]) == 0


@pytest.mark.parametrize("gain,value", [("gamma1", 1.5), ("gamma1", 1.0), ("lam", -1.0), ("beta2", 0.0),
                                        ("gamma2", 0.0)])
def test_bad_setpoint_gains(gain, value):
    with pytest.raises(ModelError, match=gain):
        load_controller("usv_setpoint", {gain: value})


@pytest.mark.parametrize("gain,value", [("Phi1", 0.0), ("Phi2", -0.1), ("lambda2", 0.0)])
def test_bad_tracking_gains(gain, value):
    with pytest.raises(ModelError, match=gain):
        load_controller("usv_tracking", {gain: value})


def test_malformed_controller_file(tmp_path):
    text = (load_controller("usv_setpoint").file.read_text()
            .replace('gamma = "gamma2"', 'gamma = "gamma2"\nbogus = 1'))
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ModelError, match="bogus"):
        load_controller(p)


def test_pfl_power_form_keeps_the_power_law_sway_drag():
    """[transforms.pfl_power]: (3.9)-(3.17) with the sway drag of (3.8), z4dot = -dr spow(z4, a2) - mr z5 z6."""
    from nhgen.model import load_model
    from nhgen.spec.functions import spow
    from nhgen.symbolic.pfl import derive_pfl
    f = derive_pfl(load_model("usv"), "pfl_power")
    z1, z2, z3, z4, z5, z6 = f.z
    dr, mr = (next(a for a in f.abbreviations if str(a) == n) for n in ("dr", "mr"))
    a2 = f.model.parameters["a2"].symbol
    assert sp.simplify(f.zdot[3] - (-dr * spow(z4, a2) - mr * z5 * z6)) == 0
    assert sp.simplify(f.zdot[2] - (-z2 * z5 + z4)) == 0


# Table 3.2 nominal values and uncertainties, typed from the thesis (not read from the model file)
_TABLE_3_2 = {"m11": (1.96, 0.019), "m22": (2.40, 0.12), "m33": (0.0430, 0.0068),
              "d1": (2.44, 0.023), "d2": (13.0, 0.30), "d3": (0.0564, 0.00085)}
_EXPONENTS = {"a1": 1.51, "a2": 1.75, "a3": 1.59}


def _independent_s2dot():
    """s2dot of (3.44) along the model (3.1)-(3.8), written out here from the thesis equations and
    differentiated directly (not through nhgen.symbolic.smc): a function of (state, f, T, target jet, p)."""
    x, y, psi, vx, vy, om, I2, f, T = sp.symbols("x y psi vx vy omega I2 f T", real=True)
    xt = sp.symbols("xt xt_d1 xt_d2 xt_d3", real=True)
    yt = sp.symbols("yt yt_d1 yt_d2 yt_d3", real=True)
    P = sp.symbols("m11 m22 m33 d1 d2 d3", real=True)
    m11, m22, m33, d1, d2, d3 = P
    a1, a2, a3 = (sp.Float(_EXPONENTS[k]) for k in ("a1", "a2", "a3"))
    kr, lam2 = 0.8, 1.0                                              # usv_tracking.toml gains
    # drag (3.8) with sgn(v)|v|^a = v (v^2)^((a-1)/2): smooth away from v = 0, no sign() to differentiate
    gx, gy, gz = d1 * vx ** a1, d2 * vy * (vy ** 2) ** ((a2 - 1) / 2), d3 * om * (om ** 2) ** ((a3 - 1) / 2)
    X = [x, y, psi, vx, vy, om]
    F = [vx * sp.cos(psi) - vy * sp.sin(psi), vx * sp.sin(psi) + vy * sp.cos(psi), om,     # (3.1)-(3.3)
         (f + m22 * vy * om - gx) / m11, (-m11 * vx * om - gy) / m22,                     # (3.4)-(3.5)
         (T - (m22 - m11) * vx * vy - gz) / m33]                                           # (3.6)

    def ddt(e):
        out = sum(e.diff(s) * d for s, d in zip(X, F))
        return out + sum(e.diff(j[k]) * j[k + 1] for j in (xt, yt) for k in range(3))

    xr_d, yr_d = xt[1] - kr * (x - xt[0]), yt[1] - kr * (y - yt[0])                   # (2.12) at the vessel
    e_vy = vy - (-xr_d * sp.sin(psi) + yr_d * sp.cos(psi))                             # (3.34)
    e_vy_d = ddt(e_vy)
    s2 = e_vy_d + 2 * lam2 * e_vy + lam2 ** 2 * I2                                      # (3.44)
    s2dot = ddt(s2) + lam2 ** 2 * e_vy                                                  # I2dot = e_vy
    return sp.lambdify([X, f, T, xt, yt, P], s2dot, cse=True)


def test_k2_is_3_55_against_finite_differences():
    """k2 = beta (H + m22 m33 eta2) + (beta - 1)|h| (3.55) of the generated law against an
    independent evaluation.  m22 m33 s2dot = b T - h (3.49)-(3.52) is affine in T, so h and b come
    from s2dot at T = 0 and T = 1; H = sum |dh/dp| U_p (3.56) and B = sum |db/dp| U_p by central
    differences in each parameter with the Table 3.2 uncertainties, beta = |b| / (|b| - B).  The
    surge force in h is the law's own (applied) f, held fixed in the parameter differences, as the
    sequential solve s1 -> f, s2 -> T does."""
    from nhgen.sim import usv_scenarios as S
    s2dot = _independent_s2dot()
    tc = S.TrackingController(S.TargetJet(*S.target_expressions("line", 0.2)), 0.01)
    eta2 = 0.05
    assert tc.ctl.gains["eta2"].value == eta2
    nom = np.array([_TABLE_3_2[k][0] for k in ("m11", "m22", "m33", "d1", "d2", "d3")])
    unc = np.array([_TABLE_3_2[k][1] for k in ("m11", "m22", "m33", "d1", "d2", "d3")])
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(20):
        st = np.array([rng.uniform(0, 2), rng.uniform(0, 2), rng.uniform(-3, 3), rng.uniform(0.05, 0.5),
                       rng.uniform(-0.2, 0.2), rng.uniform(-1, 1)])
        tj = tuple(rng.uniform(-2, 2) if k % 4 == 0 else rng.uniform(-0.3, 0.3) for k in range(8))
        u, _, _, d, status = tc.mod.tracking_law(st, rng.uniform(-0.2, 0.2, 2), tj, tc.params)
        f_applied, b_law, k2_law = u[0], d[0], d[2]

        def h_b(p):
            sc = p[1] * p[2]                                                           # m22 m33 (3.52)
            r0, r1 = (s2dot(st, f_applied, T, tj[:4], tj[4:], p) for T in (0.0, 1.0))
            return -sc * r0, sc * (r1 - r0)

        h, b = h_b(nom)
        H = B = 0.0
        for j in range(6):
            dp = 1e-6 * nom[j]
            (hp, bp), (hm, bm) = h_b(nom + dp * np.eye(6)[j]), h_b(nom - dp * np.eye(6)[j])
            H += abs(hp - hm) / (2 * dp) * unc[j]
            B += abs(bp - bm) / (2 * dp) * unc[j]
        if abs(b) - B <= 0.005:                        # the guard of beta (eps_b) would act: not this formula
            continue
        beta = abs(b) / (abs(b) - B)
        k2 = beta * (H + nom[1] * nom[2] * eta2) + (beta - 1) * abs(h)
        assert status == 0
        assert b_law == pytest.approx(b, rel=1e-9)                                     # b (3.50)
        assert k2_law == pytest.approx(k2, rel=1e-6)
        checked += 1
    assert checked >= 15


def test_finite_time_2_default_is_homogeneous():
    """The closed loop s3dot = s4, s4dot = w(s3, s4) of (3.26), default form and the file's gains, is
    homogeneous of degree g - 1 for the weights (2 - g, 1): w(l^(2-g) s3, l s4) = l^g w(s3, s4)
    (and s4 -> l s4 = l^((g - 1) + (2 - g)) s4)."""
    from nhgen.spec.functions import spow
    from nhgen.symbolic.smc import finite_time_2
    ctl = load_controller("usv_setpoint")
    r = next(r for r in ctl.reaching if r.surface == "s3")
    assert r.args["form"] == "bhat_bernstein"
    gv = {k: sp.nsimplify(ctl.gains[k].value) for k in ("beta2", "beta3", "gamma2")}
    assert (gv["beta2"], gv["beta3"], gv["gamma2"]) == (2, sp.Rational(11, 10), sp.Rational(1, 2))
    s3, s4 = sp.symbols("s3 s4", real=True)
    lam = sp.Symbol("l", positive=True)
    for g in (gv["gamma2"], sp.Rational(1, 3), sp.Rational(3, 4)):
        w = finite_time_2(r.args["form"], s3, s4, gv["beta2"], gv["beta3"], g)
        w = w.replace(lambda a: isinstance(a, spow), lambda a: sp.sign(a.args[0]) * sp.Abs(a.args[0]) ** a.args[1])
        scaled = w.subs({s3: lam ** (2 - g) * s3, s4: lam * s4}, simultaneous=True)
        assert sp.simplify(sp.powsimp(sp.factor_terms(scaled)) - lam ** g * w) == 0
    # a field that is not homogeneous for these weights fails the same check (the check can fail)
    g = gv["gamma2"]
    bad = -2 * sp.sign(s3) * sp.Abs(s3) ** g - sp.sign(s4) * sp.Abs(s4) ** g
    scaled = bad.subs({s3: lam ** (2 - g) * s3, s4: lam * s4}, simultaneous=True)
    assert sp.simplify(sp.powsimp(sp.factor_terms(scaled)) - lam ** g * bad) != 0
