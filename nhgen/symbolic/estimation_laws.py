"""EKF bundles, registered for ``nhgen derive`` (docs/estimation.md).

* ``diffdrive/ekf``  robot pose from the encoder odometry (2.4) and the camera pose.
* ``usv/ekf``        vessel pose and body velocities from the power-law model (3.1)-(3.8)
                     (forward Euler) and the camera pose.

Each bundle has three functions with one parameter layout (model parameters and the
declared noises of ``models/estimators/<model>.toml``):

* ``ekf_predict(state, cov, input, params) -> state_next, cov_next``;
* ``ekf_camera_update(state, cov, camera, params) -> state, cov, innovation, nis``
  (Joseph form, wrapped heading innovation, NIS for the gate);
* ``ekf_jacobians(state, input, params) -> F, G`` (row-major) of the process model.

The manifest's ``data.estimator`` carries the rates, the latency and buffer in control
steps, the gate threshold and the initial covariance, so that the runtime filter
(:mod:`nhgen.estimate.filter`) needs nothing but the generated code.
"""
from __future__ import annotations

import sympy as sp

from ..model import load_model
from ..model.estimator import load_estimator
from ..spec.ir import Argument, Bundle, FunctionSpec, Output
from ..spec.plugins import law
from ..spec.walk import free_symbols
from . import estimation as E
from .dynamics_laws import parameter_ranges, ranges_of, used_parameters
from .metadata import model_metadata

#: verification ranges of the covariance entries: variances and (smaller) covariances
VAR_RANGE = (1e-5, 1e-3)
COV_RANGE = (-2e-6, 2e-6)


def _cov_ranges(P: sp.Matrix) -> dict:
    n = P.shape[0]
    return {P[i, j]: (VAR_RANGE if i == j else COV_RANGE) for i in range(n) for j in range(i, n)}


def _around(sym, value, lo=0.5, hi=1.5):
    return {sym: (lo * value, hi * value)}


def _estimator_data(spec) -> dict:
    return {"process": spec.process, "control_rate": spec.control_rate, "camera_rate": spec.camera_rate,
            "camera_every": spec.camera_every, "latency": spec.latency, "latency_steps": spec.latency_steps,
            "buffer_steps": spec.buffer_steps, "measures": list(spec.measures), "gate": spec.gate,
            "relock_frames": spec.relock,
            "gate_threshold": spec.gate_threshold, "initial_sigma": dict(spec.initial_sigma),
            "states": list(spec.states), "angles": list(spec.angles), "file": spec.path.name,
            "surface_slip": dict(spec.process_noise.get("surface", {})) if spec.process == "odometry" else {}}


def ekf_bundle(name: str) -> Bundle:
    spec = load_estimator(name)
    m = load_model(spec.model)
    names = [s.name for s in m.states]
    P = E.covariance_symbols(names)
    ranges = {**ranges_of(m.states), **ranges_of(m.inputs), **parameter_ranges(m), **_cov_ranges(P)}
    noise_syms, noise_nominal = [], []

    def noise(symname, value, doc_range=(0.5, 1.5)):
        s = sp.Symbol(symname, positive=True)
        noise_syms.append(s)
        noise_nominal.append(value)
        ranges.update(_around(s, value, *doc_range))
        return s

    if spec.process == "odometry":
        slip = noise("enc_slip", spec.process_noise["slip"] or 1e-3)
        sig = noise("enc_sigma", spec.process_noise["sigma"])
        proc = E.odometry_process(m, slip, sig)
        inp = Argument("increments", proc.input, "encoder angle increments over one control period (rad)")
        ranges.update({u: (-0.3, 0.3) for u in proc.input})
        pdoc = "encoder odometry (2.4) with the midpoint heading"
    else:
        dt = noise("dt", spec.dt, (0.5, 2.0))
        sigmas = [noise(f"q_{n}", spec.process_noise[n]) for n in names]
        proc = E.euler_process(m, dt, sigmas)
        inp = Argument("input", proc.input, ", ".join(f"{v.name} ({v.unit})" for v in m.inputs))
        pdoc = "forward Euler of the equations of motion (3.1)-(3.8), power-law drag"
    h, z, angle_rows = E.camera_model(m, spec.measures)
    R = sp.diag(*[noise(f"cam_sigma_{mn}", spec.camera_sigma[mn]) ** 2 for mn in spec.measures])
    by_name = {s.name: s for s in m.states}
    for zi, mn in zip(z, spec.measures):
        lo, hi = by_name[mn].range or (-3.0, 3.0)
        ranges[zi] = (lo, hi)

    xn, Pn = E.predict(proc, P)
    up = E.measurement_update(proc.state, P, h, z, R, angle_rows)

    def params_for(exprs):
        base = used_parameters(m, exprs)
        free = free_symbols(*exprs)          # each distinct node once (spec/walk.py)
        extra = [(s, v) for s, v in zip(noise_syms, noise_nominal) if s in free]
        return Argument("params", (*base.symbols, *(s for s, _ in extra)),
                        "model parameters and declared noises (nominal values)", is_parameters=True,
                        nominal=(*base.nominal, *(v for _, v in extra)))

    state = Argument("state", tuple(m.x), ", ".join(f"{v.name} ({v.unit})" for v in m.states))
    cov = Argument("cov", E.upper(P), "covariance, upper triangle row by row")
    cam = Argument("camera", z, "camera pose measurement " + ", ".join(spec.measures))
    cov_names = E.upper_names(names)
    pred_exprs = [*xn, *E.upper(Pn)]
    upd_exprs = [*up.state, *E.upper(up.cov), *up.innovation, up.nis]
    jac_exprs = [*proc.F, *proc.G]
    unames = [str(u) for u in proc.input]
    fns = (
        FunctionSpec("ekf_predict", (state, cov, inp, params_for(pred_exprs)),
                     (Output("state_next", tuple(xn), tuple(names)),
                      Output("cov_next", E.upper(Pn), cov_names)),
                     f"EKF predict: {pdoc}; P+ = F P F^T + Q", ranges),
        FunctionSpec("ekf_camera_update", (state, cov, cam, params_for(upd_exprs)),
                     (Output("state_post", tuple(up.state), tuple(names)),
                      Output("cov_post", E.upper(up.cov), cov_names),
                      Output("innovation", tuple(up.innovation), tuple(f"nu_{mn}" for mn in spec.measures)),
                      Output("nis", (up.nis,), ("nis",))),
                     "EKF camera update, Joseph form; heading innovation wrapped; NIS = nu^T S^-1 nu", ranges),
        FunctionSpec("ekf_jacobians", (state, inp, params_for(jac_exprs)),
                     (Output("F", tuple(proc.F), tuple(f"d{a}_d{b}" for a in names for b in names)),
                      Output("G", tuple(proc.G), tuple(f"d{a}_d{b}" for a in names for b in unames))),
                     f"Jacobians of the process model ({pdoc}), row-major", ranges),
    )
    meta = model_metadata(m)
    for s, v in zip(noise_syms, noise_nominal):
        meta["symbols"][str(s)] = {"kind": "parameter", "nominal": float(v),
                                   "source": f"estimators/{spec.path.name}"}
    meta["data"]["estimator"] = _estimator_data(spec)
    return Bundle(m.name, "ekf", fns, f"EKF of {m.name}: {spec.description}", meta)


@law("diffdrive", "ekf", requires=(("models", "diffdrive.toml"), ("models", "estimators/diffdrive.toml")))
def diffdrive_ekf() -> Bundle:
    return ekf_bundle("diffdrive")


@law("usv", "ekf", requires=(("models", "usv.toml"), ("models", "estimators/usv.toml")))
def usv_ekf() -> Bundle:
    return ekf_bundle("usv")
