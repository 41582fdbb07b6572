"""Laws derived from the vehicle models themselves (issue: foundation + codegen).

* ``usv/dynamics``   right-hand side (3.1)-(3.6) with power-law drag (3.8), and
                     the propeller allocation (3.7) with its inverse (3.29).
* ``usv/pfl``        the PFL form (3.17): z-dynamics, the coordinate map
                     (3.11)-(3.16) and the input transformation (3.27)-(3.28).
* ``diffdrive/kinematics``  (2.2)-(2.3) and the wheel inversion (2.7).
"""
from __future__ import annotations

import sympy as sp

from ..spec.ir import Argument, Bundle, FunctionSpec, Output
from ..spec.plugins import law
from ..spec.walk import free_symbols
from ..model import load_model
from .metadata import model_metadata
from .pfl import derive_pfl


def used_parameters(model, exprs, extra=()) -> Argument:
    """The parameter argument holding the model parameters that ``exprs`` use, in model order."""
    free = free_symbols(*exprs)          # each distinct node once (spec/walk.py)
    params = [p for p in (*model.parameters.values(), *extra) if p.symbol in free]
    return Argument("params", tuple(p.symbol for p in params), "model parameters (nominal values)",
                    is_parameters=True, nominal=tuple(p.value for p in params))


def ranges_of(variables) -> dict:
    return {v.symbol: v.range for v in variables if v.range is not None}


def parameter_ranges(model) -> dict:
    """Verification range of each parameter: nominal +- uncertainty (+-1 % where none is declared)."""
    out = {}
    for p in model.parameters.values():
        half = p.uncertainty or 0.01 * abs(p.value)
        out[p.symbol] = (p.value - half, p.value + half)
    return out


def _solve_allocation(model):
    """Invert the actuator map (3.7) symbolically: (3.29)."""
    act = model.actuators
    eqs = [sp.Eq(model.symbol(k), v) for k, v in act["map"].items()]
    sol = sp.solve(eqs, list(act["inputs"]), dict=True)
    if len(sol) != 1:
        raise ValueError("actuator map is not invertible")
    return [sp.simplify(sol[0][a]) for a in act["inputs"]]


@law("usv", "dynamics")
def usv_dynamics() -> Bundle:
    m = load_model("usv")            # power-law drag, Table 3.2
    state = Argument("state", tuple(m.x), "x, y, psi, vx, vy, omega")
    inp = Argument("input", tuple(m.u), "surge force f, yaw moment T")
    rhs = list(m.rhs)
    alloc_in = Argument("input", tuple(m.u), "surge force f, yaw moment T")
    alloc = _solve_allocation(m)
    props = m.actuators["inputs"]
    fwd = [m.actuators["map"][u.name] for u in m.inputs]
    ranges = {**ranges_of(m.states), **ranges_of(m.inputs), **parameter_ranges(m)}
    f1, f2 = props
    return Bundle("usv", "dynamics", (
        FunctionSpec("rhs", (state, inp, used_parameters(m, rhs)),
                     (Output("xdot", tuple(rhs), tuple(f"d{s.name}" for s in m.states)),),
                     "USV equations of motion (3.1)-(3.6), power-law drag (3.8)", ranges),
        FunctionSpec("propeller_forces", (alloc_in, used_parameters(m, alloc)),
                     (Output("forces", tuple(alloc), tuple(str(a) for a in props)),),
                     "propeller forces from surge force and yaw moment (3.29)", ranges),
        FunctionSpec("body_inputs", (Argument("forces", tuple(props), "propeller forces f1, f2"),
                                     used_parameters(m, fwd)),
                     (Output("input", tuple(fwd), tuple(u.name for u in m.inputs)),),
                     "surge force and yaw moment from the propeller forces (3.7)",
                     {**ranges, f1: (-0.9, 0.9), f2: (-0.9, 0.9)}),
    ), "USV model, Chapter 3", model_metadata(m))


@law("usv", "pfl")
def usv_pfl() -> Bundle:
    p = derive_pfl(load_model("usv"))
    m = p.model
    ab = [sp.Symbol(str(s), positive=True) for s in p.abbreviations]
    zarg = Argument("z", p.z, "PFL coordinates z1..z6 (3.11)-(3.16)")
    varg = Argument("v", p.v, "new inputs u1 = omegadot, u2 = vxdot (3.9)-(3.10)")
    abarg = Argument("params", tuple(p.abbreviations), "dr = d2/m22, mr = m11/m22 (3.17)",
                     is_parameters=True, nominal=tuple(p.abbreviation_values[s] for s in p.abbreviations))
    del ab
    state = Argument("state", tuple(m.x), "x, y, psi, vx, vy, omega")
    ref = Argument("setpoint", p.reference, "setpoint xs, ys, psis")
    imap = [p.input_map[u] for u in m.u]
    zr = {z: (-2.0, 2.0) for z in p.z[:4]}
    zr.update({p.z[3]: (-0.3, 0.3), p.z[4]: (-1.5, 1.5), p.z[5]: (0.0, 0.6)})
    ranges = {**ranges_of(m.states), **parameter_ranges(m), **zr,
              p.v[0]: (-3.0, 3.0), p.v[1]: (-1.0, 1.0),
              p.reference[0]: (-3.0, 3.0), p.reference[1]: (-3.0, 3.0), p.reference[2]: (-3.14, 3.14)}
    for s in p.abbreviations:
        val = p.abbreviation_values[s]
        ranges[s] = (0.9 * val, 1.1 * val)
    return Bundle("usv", "pfl", (
        FunctionSpec("zdot", (zarg, varg, abarg),
                     (Output("zdot", tuple(p.zdot), tuple(f"d{z}" for z in p.z)),),
                     "PFL state equations (3.17), derived from (3.1)-(3.6) with linear drag", ranges),
        FunctionSpec("coordinates", (state, ref),
                     (Output("z", tuple(p.coordinates), tuple(str(z) for z in p.z)),),
                     "PFL coordinates relative to the setpoint (3.11)-(3.16)", ranges),
        FunctionSpec("input_transform", (state, varg, used_parameters(m, imap)),
                     (Output("input", tuple(imap), tuple(u.name for u in m.inputs)),),
                     "physical inputs from the new inputs (3.27)-(3.28), linear drag", ranges),
    ), "USV partial feedback linearisation, (3.9)-(3.17), (3.27)-(3.28)", model_metadata(m))


@law("diffdrive", "kinematics")
def diffdrive_kinematics() -> Bundle:
    m = load_model("diffdrive")
    state = Argument("pose", tuple(m.x), "x, y, theta")
    wheels = Argument("wheels", tuple(m.u), "wheel rates wR, wL")
    rhs = list(m.rhs)
    v, w = sp.symbols("v omega", real=True)
    # Wheel inversion (2.7), solved from (2.3) rather than typed in.
    sol = sp.solve([sp.Eq(v, m.definitions["v"]), sp.Eq(w, m.definitions["omega"])], list(m.u), dict=True)[0]
    inv = [sp.simplify(sol[u]) for u in m.u]
    body = Argument("body", (v, w), "body velocities v, omega")
    ranges = {**ranges_of(m.states), **ranges_of(m.inputs), **parameter_ranges(m),
              v: (-0.4, 0.4), w: (-4.0, 4.0)}
    fwd = [m.definitions["v"], m.definitions["omega"]]
    return Bundle("diffdrive", "kinematics", (
        FunctionSpec("rhs", (state, wheels, used_parameters(m, rhs)),
                     (Output("pose_dot", tuple(rhs), ("dx", "dy", "dtheta")),),
                     "differential-drive kinematics (2.2) with wheel rates (2.3)", ranges),
        FunctionSpec("body_velocity", (wheels, used_parameters(m, fwd)),
                     (Output("body", tuple(fwd), ("v", "omega")),),
                     "body velocities from wheel rates (2.3)", ranges),
        FunctionSpec("wheel_rates", (body, used_parameters(m, inv)),
                     (Output("wheels", tuple(inv), ("wR", "wL")),),
                     "wheel rates from body velocities (2.7)", ranges),
    ), "differential-drive robot kinematics, Chapter 2", model_metadata(m))


def generic_dynamics(name: str) -> Bundle:
    """``<model>/dynamics`` for any model file, with no Python written for it.

    * ``rhs``: xdot = rhs(x, u), the model's equations as declared;
    * ``drift`` and ``input_matrix``: the control-affine split xdot = f(x) + G(x) u
      (only when the equations are affine in the inputs; G row-major, n x m);
    * ``jacobians``: A = d rhs/dx and B = d rhs/du at (x, u), row-major, for
      linearisation, EKF prediction and NMPC sensitivities.
    """
    m = load_model(name)
    x, u = list(m.x), list(m.u)
    rhs = sp.Matrix(m.rhs)
    state = Argument("state", tuple(x), ", ".join(f"{v.name} ({v.unit})" if v.unit else v.name for v in m.states))
    inp = Argument("input", tuple(u), ", ".join(f"{v.name} ({v.unit})" if v.unit else v.name for v in m.inputs))
    ranges = {**ranges_of(m.states), **ranges_of(m.inputs), **parameter_ranges(m)}
    n, k = len(x), len(u)
    names = [s.name for s in m.states]
    A = rhs.jacobian(x)
    B = rhs.jacobian(u) if u else sp.zeros(n, 0)
    all_exprs = [*rhs, *A, *B]
    params = used_parameters(m, all_exprs)
    fns = [FunctionSpec("rhs", (state, inp, params),
                        (Output("xdot", tuple(rhs), tuple(f"d{s}" for s in names)),),
                        f"{m.title or name}: the model's equations of motion", ranges)]
    affine = all(sp.expand(sp.diff(e, a, b)) == 0 for e in rhs for a in u for b in u)
    if affine and u:
        zero = {a: 0 for a in u}
        drift = rhs.subs(zero)
        G = B   # affine: the Jacobian in u is G(x)
        if not any(s in G.free_symbols for s in u):
            fns.append(FunctionSpec("drift", (state, params),
                                    (Output("f", tuple(drift), tuple(f"f_{s}" for s in names)),),
                                    "drift vector field f(x) of xdot = f(x) + G(x) u", ranges))
            fns.append(FunctionSpec("input_matrix", (state, params),
                                    (Output("G", tuple(G), tuple(f"G_{s}_{a}" for s in names for a in map(str, u))),),
                                    "input vector fields G(x) (row-major, states x inputs) of xdot = f(x) + G(x) u",
                                    ranges))
    fns.append(FunctionSpec("jacobians", (state, inp, params),
                            (Output("A", tuple(A), tuple(f"d{s}_d{t}" for s in names for t in names)),
                             Output("B", tuple(B), tuple(f"d{s}_d{a}" for s in names for a in map(str, u)))),
                            "Jacobians A = d rhs/dx and B = d rhs/du (row-major)", ranges))
    return Bundle(name, "dynamics", tuple(fns), f"{m.title or name}: dynamics generated from the model file",
                  model_metadata(m))
