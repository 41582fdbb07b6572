"""Mobile-robot laws of Chapter 2, registered for ``nhgen derive``.

* ``diffdrive/odometry``     encoder odometry (2.4).
* ``diffdrive/kanayama``     tracking error (2.5), Kanayama law (2.6), and the law
                             composed with the wheel-speed inversion (2.7).
* ``reference/ramp``         5th-order gain / orbit-rate ramp (2.14), (2.15), (2.23), (2.24).
* ``reference/target_tracking``  ODE (2.12), (2.13), derivatives to 3rd order, posture (2.10), (2.11).
* ``reference/limit_cycle``  ODE (2.16)-(2.22), derivatives to 3rd order, posture, level (2.18).
* ``reference/coordination`` coordinated limit cycle (Section 2.3), posture, phase.

Signatures are floats in, floats out, with a parameter struct, so the same
functions run on the NXT brick.
"""
from __future__ import annotations


import sympy as sp

from ..spec.ir import Argument, Bundle, FunctionSpec, Output
from ..spec.plugins import law
from . import trajectory as T
from .metadata import model_metadata



# --------------------------------------------------------------------------- gains file
# The Kanayama gains file is read by the one loader in nhgen.model (no file I/O here).
from ..model.settings import KanayamaGains, kanayama_file, load_kanayama  # noqa: E402,F401


# --------------------------------------------------------------------------- robot laws
def _robot():
    from ..model import load_model
    return load_model("diffdrive")


def _robot_params(m):
    syms = (m.parameters["r"].symbol, m.parameters["l"].symbol)
    return Argument("params", syms, "wheel radius r, track width l (m)", is_parameters=True,
                    nominal=(m.parameters["r"].value, m.parameters["l"].value))


def _robot_ranges(m):
    rg = {s.symbol: s.range for s in m.states if s.range}
    for p in m.parameters.values():
        half = p.uncertainty or 0.01 * abs(p.value)
        rg[p.symbol] = (p.value - half, p.value + half)
    return rg


def odometry_update(m=None):
    """Expressions of (2.4): the pose after encoder increments ``dphiR, dphiL`` (rad).

    ``T v_k`` and ``T omega_k`` come from (2.3) applied to the increments, so the
    sample period cancels: the midpoint heading ``theta_{k-1} + T omega_k / 2``.
    """
    m = m or _robot()
    x, y, th = m.x
    wR, wL = m.u
    dR, dL = sp.symbols("dphiR dphiL", real=True)
    Tv = m.definitions["v"].subs({wR: dR, wL: dL})            # T v_k     (2.3)
    Tw = m.definitions["omega"].subs({wR: dR, wL: dL})        # T omega_k (2.3)
    mid = th + Tw / 2
    return (dR, dL), (x + Tv * sp.cos(mid), y + Tv * sp.sin(mid), th + Tw)


def tracking_error(pose, ref):
    """(2.5): ``e = R(theta)^T (p_r - p)``; ``etheta`` wrapped to (-pi, pi] by atan2."""
    x, y, th = pose
    xr, yr, thr = ref
    dx, dy = xr - x, yr - y
    ex = sp.cos(th) * dx + sp.sin(th) * dy
    ey = -sp.sin(th) * dx + sp.cos(th) * dy
    eth = sp.atan2(sp.sin(thr - th), sp.cos(thr - th))
    return ex, ey, eth


def kanayama_law(pose, ref, gains):
    """(2.6): ``v_s = v_r cos(etheta) + kx ex``, ``omega_s = omega_r + v_r (ky ey + ktheta sin(etheta))``.

    Only ``sin`` and ``cos`` of ``etheta`` appear, so no angle wrapping is needed.
    """
    x, y, th = pose
    xr, yr, thr, vr, wr = ref
    kx, ky, kth = gains
    dx, dy = xr - x, yr - y
    ex = sp.cos(th) * dx + sp.sin(th) * dy
    ey = -sp.sin(th) * dx + sp.cos(th) * dy
    eth = thr - th
    return vr * sp.cos(eth) + kx * ex, wr + vr * (ky * ey + kth * sp.sin(eth))


def wheel_inversion(m, v, w):
    """(2.7), solved from (2.3) of the model rather than typed in."""
    vs, ws = sp.symbols("v_tmp omega_tmp", real=True)
    sol = sp.solve([sp.Eq(vs, m.definitions["v"]), sp.Eq(ws, m.definitions["omega"])], list(m.u), dict=True)[0]
    return tuple(sp.simplify(sol[u]).subs({vs: v, ws: w}) for u in m.u)


@law("diffdrive", "odometry")
def diffdrive_odometry() -> Bundle:
    m = _robot()
    (dR, dL), nxt = odometry_update(m)
    ranges = {**_robot_ranges(m), dR: (-0.3, 0.3), dL: (-0.3, 0.3)}
    fn = FunctionSpec(
        "odometry_update",
        (Argument("pose", tuple(m.x), "previous pose x, y (m), theta (rad, not wrapped)"),
         Argument("increments", (dR, dL), "encoder angle increments over one sample, rad"),
         _robot_params(m)),
        (Output("pose_next", nxt, ("x", "y", "theta")),),
        "encoder odometry (2.4) with the midpoint heading; v_k, omega_k from (2.3)", ranges)
    return Bundle("diffdrive", "odometry", (fn,), "encoder odometry, thesis (2.4)", model_metadata(m))


def _kanayama_symbols():
    m = _robot()
    ref = sp.symbols("x_r y_r theta_r v_r omega_r", real=True)
    gains = sp.symbols("kx ky ktheta", positive=True)
    return m, ref, gains


@law("diffdrive", "kanayama", requires=(("models", "diffdrive.toml"), ("controllers", "kanayama.toml")))
def diffdrive_kanayama() -> Bundle:
    m, ref, gains = _kanayama_symbols()
    g = load_kanayama()
    pose = Argument("pose", tuple(m.x), "robot pose x, y (m), theta (rad)")
    refarg = Argument("reference", ref, "reference posture and velocity (2.10), (2.11)")
    posref = Argument("reference", ref[:3], "reference posture x_r, y_r, theta_r")
    garg = Argument("gains", gains, "Kanayama gains kx (1/s), ky (1/m^2), ktheta (1/m)",
                    is_parameters=True, nominal=(g.kx, g.ky, g.ktheta))
    v_s, w_s = kanayama_law(tuple(m.x), ref, gains)
    wR, wL = wheel_inversion(m, v_s, w_s)
    rp = _robot_params(m)
    ranges = {**_robot_ranges(m), ref[0]: (-2, 2), ref[1]: (-2, 2), ref[2]: (-3.14, 3.14),
              ref[3]: (0.0, 0.4), ref[4]: (-2.0, 2.0), gains[0]: (1, 20), gains[1]: (10, 100),
              gains[2]: (5, 30)}
    # Combined gain/parameter struct for the composed law keeps a single params pointer on the brick.
    both = Argument("params", (*gains, *rp.symbols), "Kanayama gains kx, ky, ktheta; wheel radius r, track l",
                    is_parameters=True, nominal=(g.kx, g.ky, g.ktheta, *rp.nominal))
    fns = (
        FunctionSpec("tracking_error", (pose, posref),
                     (Output("error", tracking_error(tuple(m.x), ref[:3]), ("ex", "ey", "etheta")),),
                     "robot-frame tracking error (2.5); etheta wrapped to (-pi, pi]", ranges),
        FunctionSpec("kanayama_law", (pose, refarg, garg),
                     (Output("command", (v_s, w_s), ("v_s", "omega_s")),),
                     "Kanayama tracking law (2.6) on the error (2.5)", ranges),
        FunctionSpec("kanayama_wheels", (pose, refarg, both),
                     (Output("wheels", (wR, wL), ("wR_s", "wL_s")),),
                     "Kanayama law (2.6) composed with the wheel-speed inversion (2.7)", ranges),
    )
    meta = model_metadata(m)
    meta["data"]["controller"] = {"name": "kanayama", "gains": {"kx": g.kx, "ky": g.ky, "ktheta": g.ktheta},
                                  "period": g.period}
    return Bundle("diffdrive", "kanayama", fns, "Kanayama tracking law, thesis (2.5)-(2.7)", meta)


# --------------------------------------------------------------------------- reference laws
_SIG_RANGES = {"xo": (-1, 1), "yo": (-1, 1), "xt": (-1, 1), "yt": (-1, 1), "phi": (-3.1, 3.1),
               "k1": (0.05, 1.5), "k2": (0.05, 1.5), "Omega": (0.05, 1.0), "theta_s": (-3.1, 3.1)}


def _ranges(ode: T.ReferenceODE, fn_args):
    rg = {ode.state[0]: (-2.0, 2.0), ode.state[1]: (-2.0, 2.0)}
    for a in fn_args:
        for s in a.symbols:
            if s in rg:
                continue
            if s.name in _SIG_RANGES:
                rg[s] = _SIG_RANGES[s.name]
            elif s.name in ("a", "b"):
                rg[s] = (0.2, 1.0)
            elif s.name == "d":
                rg[s] = (-1.0, 1.0)
            elif s.name == "kappa":
                rg[s] = (0.1, 0.9)
            elif s == T.t:
                rg[s] = (0.0, 20.0)
            else:
                rg[s] = (-0.3, 0.3)          # derivative jets
    return rg


def _reference_functions(ode: T.ReferenceODE, order: int, nominal: dict, prefix: str):
    ds = ode.derivatives(order)
    out = []
    rhs = ds[0]
    args = ode.arguments(rhs, nominal)
    out.append(FunctionSpec(f"{prefix}_rhs", args, (Output("rate", rhs, ("xr_dot", "yr_dot")),),
                            f"{ode.doc}: right-hand side (2.8)", _ranges(ode, args)))
    post = T.reference_posture(ds[0], ds[1])
    exprs = [*ds[0], *ds[1], *post]
    args = ode.arguments(exprs, nominal)
    out.append(FunctionSpec(
        f"{prefix}_posture", args,
        (Output("d1", ds[0], ("xr_d1", "yr_d1")), Output("d2", ds[1], ("xr_d2", "yr_d2")),
         Output("posture", post, ("theta_r", "v_r", "omega_r"))),
        f"{ode.doc}: 1st and 2nd derivatives along the ODE, posture and velocity (2.10), (2.11)",
        _ranges(ode, args)))
    if order >= 3:
        rates = T.posture_rates(*ds[:3])
        exprs = [*exprs, *ds[2], *rates]
        args = ode.arguments(exprs, nominal)
        out.append(FunctionSpec(
            f"{prefix}_reference", args,
            (Output("d1", ds[0], ("xr_d1", "yr_d1")), Output("d2", ds[1], ("xr_d2", "yr_d2")),
             Output("d3", ds[2], ("xr_d3", "yr_d3")),
             Output("posture", post, ("theta_r", "v_r", "omega_r")),
             Output("posture_rates", rates, ("v_r_d1", "omega_r_d1"))),
            f"{ode.doc}: derivatives to 3rd order along the ODE (Lie derivatives), (2.10), (2.11)",
            _ranges(ode, args)))
    return out


@law("reference", "ramp", requires=(("trajectories", "limit_cycle.toml"),))
def reference_ramp() -> Bundle:
    tt = T.t
    t0, period, final, floor = sp.symbols("t0 period final floor", real=True)
    k = T.gain_ramp(tt, t0, period, final, floor)
    params = Argument("params", (t0, period, final, floor), "ramp start t0 (s), period t1 - t0 (s), final value, floor",
                      is_parameters=True, nominal=(0.0, 5.0, 0.8, 0.01))
    fn = FunctionSpec("gain_ramp", (Argument("time", (tt,), "time (s)"), params),
                      (Output("gain", k, ("k", "k_d1", "k_d2")),),
                      "5th-order ramp (2.14), (2.15) / (2.23), (2.24) and its 1st, 2nd derivatives",
                      {tt: (-1.0, 10.0), t0: (0.0, 2.0), period: (0.5, 6.0), final: (0.1, 2.0),
                       floor: (0.005, 0.1)})
    return Bundle("reference", "ramp", (fn,), "gain and orbit-rate ramps")


@law("reference", "target_tracking", requires=(("trajectories", "target_tracking.toml"),))
def reference_target_tracking() -> Bundle:
    ode = T.target_tracking(moving=True)
    fns = _reference_functions(ode, 3, {}, "target_tracking")
    return Bundle("reference", "target_tracking", tuple(fns), "target tracking trajectory (2.12)-(2.15)")


def _cycle_nominal():
    spec = T.load_trajectory("limit_cycle")
    a, b = sp.symbols("a b", positive=True)
    return {a: spec["ellipse.a"], b: spec["ellipse.b"], sp.Symbol("d", real=True): spec["ellipse.direction"],
            sp.Symbol("kappa", positive=True): 0.5}


@law("reference", "limit_cycle", requires=(("trajectories", "limit_cycle.toml"),))
def reference_limit_cycle() -> Bundle:
    ode = T.limit_cycle()
    nominal = _cycle_nominal()
    fns = _reference_functions(ode, 3, nominal, "limit_cycle")
    xr, yr = ode.state
    theta, lvl = T.cycle_phase(ode)
    args = ode.arguments([theta, lvl], nominal)
    fns.append(FunctionSpec("limit_cycle_level", args, (Output("level", (lvl, theta), ("l", "theta")),),
                            "ellipse level l (2.18) (l > 0 outside) and phase on the ellipse",
                            _ranges(ode, args)))
    return Bundle("reference", "limit_cycle", tuple(fns), "elliptical limit cycle trajectory (2.16)-(2.24)")


@law("reference", "coordination", requires=(("trajectories", "coordination.toml"),))
def reference_coordination() -> Bundle:
    ode = T.limit_cycle(coordinated=True)
    fns = _reference_functions(ode, 2, _cycle_nominal(), "coordinated_cycle")
    return Bundle("reference", "coordination", tuple(fns),
                  "limit cycle with phase slots for coordinated robots (Section 2.3)")
