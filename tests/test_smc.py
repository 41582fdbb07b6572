"""Independent checks of the derived sliding-mode laws (Chapter 3)."""
import numpy as np
import pytest
import sympy as sp

from nhgen.errors import ModelError
from nhgen.symbolic.functions import unguard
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
    from nhgen.symbolic.functions import spow
    assert sp.simplify(unguard(L.raw_inputs[u1]) - (-beta1 * spow(s1, gamma1) - lam * z5)) == 0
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
    from nhgen.symbolic.functions import spow
    from nhgen.symbolic.pfl import derive_pfl
    f = derive_pfl(load_model("usv"), "pfl_power")
    z1, z2, z3, z4, z5, z6 = f.z
    dr, mr = (next(a for a in f.abbreviations if str(a) == n) for n in ("dr", "mr"))
    a2 = f.model.parameters["a2"].symbol
    assert sp.simplify(f.zdot[3] - (-dr * spow(z4, a2) - mr * z5 * z6)) == 0
    assert sp.simplify(f.zdot[2] - (-z2 * z5 + z4)) == 0


def test_setpoint_power_s4_carries_the_drag_residual():
    """On the power form s4 = s3dot = -mr z5 s2 + dr (z4 - spow(z4, a2)) ((3.24) plus the drag residual)."""
    from nhgen.symbolic.functions import spow
    ctl, L = setpoint_law("usv_setpoint_power")
    z1, z2, z3, z4, z5, z6 = ctl.states
    dr, mr = (next(a for a in ctl.abbreviations if str(a) == n) for n in ("dr", "mr"))
    a2 = ctl.model.parameters["a2"].symbol
    expected = -mr * z5 * ctl.surfaces["s2"] + dr * (z4 - spow(z4, a2))
    assert sp.simplify(L.surfaces["s4"] - expected) == 0
