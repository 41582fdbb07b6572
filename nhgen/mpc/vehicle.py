"""The prediction model of the NMPC: a vehicle read from its model file and generated code.

Nothing here is retyped.  The right-hand side is the generated CasADi function
``rhs`` of the ``<model>/dynamics`` bundle (``generated/<model>/casadi/dynamics.py``,
(3.1)-(3.8) for the USV); state and input names, nominal parameters and the
input limits come from ``models/<model>.toml`` (:func:`nhgen.model.load_model`)
and from the bundle's :class:`nhgen.spec.ir.FunctionSpec` (parameter order).

Input limits:

* ``limits`` (default): a limit named ``<input>_max`` in ``[limits]`` bounds
  ``|input|`` (the USV: ``|f| <= f_max``, ``|T| <= T_max``, the experiment's
  limits of Section 3.3, the plant's saturation with ``--saturate``);
* ``thrust-table``: additionally each propeller's force, through the generated
  map ``propeller_forces`` (3.29), lies within the range of the model's
  ``[actuators.thrust_table]`` (the reverse thrust is weaker), and within
  ``f_prop_max`` when the model declares it.  (3.29) is linear, so these are
  exact linear constraints on the inputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError, ModelError

INPUT_SETS = ("limits", "thrust-table")


@dataclass
class Vehicle:
    """Prediction model ``xdot = rhs(x, u, p)`` with its input constraint set."""

    name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    angle_states: tuple[int, ...]
    rhs: object                                  # casadi.Function (state, input, params) -> (xdot, status)
    param_names: tuple[str, ...]
    params: np.ndarray                           # values used in the prediction
    u_lower: np.ndarray
    u_upper: np.ndarray
    # linear input constraints  g_lower <= G u <= g_upper (per propeller, (3.29))
    G: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    g_lower: np.ndarray = field(default_factory=lambda: np.zeros(0))
    g_upper: np.ndarray = field(default_factory=lambda: np.zeros(0))
    input_set: str = "limits"
    safe_input: np.ndarray = field(default_factory=lambda: np.zeros(0))
    state_ranges: dict = field(default_factory=dict)

    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    def input_feasible(self, u, tol: float = 1e-9) -> bool:
        """``u`` inside the input set (box and, if any, the linear propeller constraints)."""
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            return False
        if np.any(u < self.u_lower - tol) or np.any(u > self.u_upper + tol):
            return False
        if self.G.size:
            gu = self.G @ u
            if np.any(gu < self.g_lower - tol) or np.any(gu > self.g_upper + tol):
                return False
        return True

    def project_input(self, u) -> np.ndarray:
        """Nearest point of the box; with propeller constraints, scaled towards the safe input until
        feasible (the input set is convex and contains the safe input)."""
        u = np.clip(np.asarray(u, dtype=float), self.u_lower, self.u_upper)
        if self.G.size and not self.input_feasible(u, tol=0.0):
            s0 = self.safe_input
            lo, hi = 0.0, 1.0
            for _ in range(60):                        # bisection on the segment safe -> u
                mid = 0.5 * (lo + hi)
                if self.input_feasible(s0 + mid * (u - s0), tol=0.0):
                    lo = mid
                else:
                    hi = mid
            u = s0 + lo * (u - s0)
        return u


def _parameter_names(mod, fn: str) -> tuple[str, ...]:
    """Parameter names of a generated CasADi function, in its argument order: the bundle's one
    parameter layout from the manifest the module embeds; checked against the function's input size."""
    import json
    try:
        names = tuple(json.loads(mod.MANIFEST_JSON)["parameters"]["names"])
    except (AttributeError, KeyError, ValueError):
        names = ()
    f = getattr(mod, fn)
    size = f.size1_in(f.n_in() - 1) if names else 0
    if not names or f.name_in(f.n_in() - 1) != "params" or size != len(names):
        raise ArgumentError("model", f"cannot read the parameter names of generated {fn} "
                                     "(regenerate with `nhgen derive`)")
    return names


def load_vehicle(model: str = "usv", input_set: str = "limits", limits: dict | None = None,
                 params: dict | None = None, drag: str | None = None) -> Vehicle:
    """The vehicle ``model`` with nominal parameters (``params`` overrides, e.g. linear drag).

    ``limits`` overrides limit values by name (e.g. ``{"f_max": 1.8}`` for setpoint case 2)."""
    from ..runtime import load_casadi
    from ..model import load_model

    if input_set not in INPUT_SETS:
        raise ArgumentError("--input-set", f"unknown input set {input_set!r} ({', '.join(INPUT_SETS)})")
    m = load_model(model)
    mod = load_casadi(model, "dynamics")
    if not hasattr(mod, "rhs"):
        raise ModelError(m.path, "equations", f"generated/{model}/casadi/dynamics.py has no rhs function")
    values = {k: p.value for k, p in m.parameters.items()}
    values.update({k: p.value for k, p in m.limits.items()})
    values.update(limits or {})
    pnames = _parameter_names(mod, "rhs")
    missing = [k for k in pnames if k not in values]
    if missing:
        raise ModelError(m.path, "parameters", f"generated rhs takes {', '.join(missing)}, not declared "
                                               f"(generated/{model} stale? run `nhgen derive {model}`)")
    pvals = {k: values[k] for k in pnames}
    if drag == "linear":
        # the linear variant of (3.8): a1 = a2 = a3 = 1 (models/usv.toml [variants.linear])
        pvals.update({k: 1.0 for k in pnames if k in ("a1", "a2", "a3")})
    for k, v in (params or {}).items():
        if k in pvals:
            pvals[k] = float(v)
    state_names = tuple(s.name for s in m.states)
    input_names = tuple(i.name for i in m.inputs)
    lim = {k: p.value for k, p in m.limits.items()}
    lim.update(limits or {})
    lo = np.full(len(input_names), -np.inf)
    hi = np.full(len(input_names), np.inf)
    for i, name in enumerate(input_names):
        key = f"{name}_max"
        if key in lim:
            v = float(lim[key])
            if not (v > 0 and math.isfinite(v)):
                raise ArgumentError(key, f"input limit must be positive and finite, got {v}")
            lo[i], hi[i] = -v, v
    if not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
        missing = [n for n, a in zip(input_names, lo) if not math.isfinite(a)]
        raise ModelError(m.path, "limits", f"no limit <input>_max for input(s) {', '.join(missing)}: "
                                           "the NMPC needs a bounded input set")
    G = np.zeros((0, len(input_names)))
    g_lo = np.zeros(0)
    g_hi = np.zeros(0)
    if input_set == "thrust-table":
        table = m.actuators.get("thrust_table") if m.actuators else None
        if table is None or not hasattr(mod, "propeller_forces"):
            raise ModelError(m.path, "actuators.thrust_table",
                             "--input-set thrust-table needs [actuators.thrust_table] and the generated "
                             "propeller_forces map")
        import casadi as ca
        pf = mod.propeller_forces
        pf_vals = tuple(values[k] for k in _parameter_names(mod, "propeller_forces"))
        usym = ca.SX.sym("u", len(input_names))
        forces = pf(usym, ca.DM(pf_vals))[0]
        jac = ca.Function("propeller_map", [usym], [ca.jacobian(forces, usym), forces])
        Gd, f0 = jac(np.zeros(len(input_names)))
        G = np.array(Gd, dtype=float)
        if np.max(np.abs(np.array(f0))) > 1e-12:
            raise ModelError(m.path, "actuators.map", "propeller_forces is not linear through the origin")
        lo_t, hi_t = float(min(table["thrust"])), float(max(table["thrust"]))
        if "f_prop_max" in lim:
            hi_t = min(hi_t, float(lim["f_prop_max"]))
            lo_t = max(lo_t, -float(lim["f_prop_max"]))
        g_lo = np.full(G.shape[0], lo_t)
        g_hi = np.full(G.shape[0], hi_t)
    safe = np.zeros(len(input_names))     # declared safe input: propellers off (zero force and moment)
    veh = Vehicle(model, state_names, input_names, tuple(i for i, s in enumerate(m.states) if s.angle),
                  mod.rhs, pnames, np.array([pvals[k] for k in pnames]), lo, hi, G, g_lo, g_hi, input_set,
                  safe, {s.name: s.range for s in m.states if s.range is not None})
    if not veh.input_feasible(safe):
        raise ModelError(m.path, "limits", "the safe input (zero) is outside the input set")
    return veh


__all__ = ["Vehicle", "load_vehicle", "INPUT_SETS"]
