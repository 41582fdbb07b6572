"""``nhgen simulate FILE.toml``: the closed loop of any model and controller, declared as data.

A scenario file names a model and a controller of the project; the plant is the
generated ``<model>/dynamics`` bundle's ``rhs`` and the law the generated
``<model>/<controller>`` bundle, both loaded through :mod:`nhgen.runtime`
(no SymPy).  The loop holds the input for one control period (zero-order hold)
and integrates the plant with ``scipy.integrate.solve_ivp``; integral states of
the law are integrated with it.

Format (``[scenario]`` model, controller, duration (s), rate (Hz);
``[plant] mismatch`` factors on nominal parameters, each within the model's
declared uncertainty; ``[initial] state``; ``[target]`` constant exogenous
signals (their derivatives are zero) or ``[setpoint]``; ``[report]`` per-surface
``tolerance`` and ``hold`` (s)).  *Converged* means every surface stays within
its tolerance over the last ``hold`` seconds; the exit code is 0 when the run
converged, 1 when it ran but did not, 2 on bad input.
"""
from __future__ import annotations

import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from ..errors import ArgumentError, ModelError, SimulationError
from ..fileio import atomic_write_bytes, check_writable, write_json

MAX_STEPS = 1_000_000
_SECTIONS = {"scenario", "plant", "initial", "target", "setpoint", "report"}


def _num(v, file, key, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise ModelError(file, key, f"expected a finite {'positive ' if positive else ''}number, got {v!r}")
    return float(v)


def load_scenario(path: str | Path) -> dict:
    file = Path(path)
    if not file.is_file():
        raise ArgumentError("FILE", f"no scenario file {file}")
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(file, None, f"not valid TOML: {exc}") from None
    for k in data:
        if k not in _SECTIONS:
            raise ModelError(file, k, f"unknown section (known: {', '.join(sorted(_SECTIONS))})")
    sc = data.get("scenario")
    if not isinstance(sc, dict):
        raise ModelError(file, "scenario", "missing [scenario] table")
    for k in sc:
        if k not in ("name", "model", "controller", "duration", "rate"):
            raise ModelError(file, f"scenario.{k}", "unknown key")
    for k in ("model", "controller"):
        if not isinstance(sc.get(k), str):
            raise ModelError(file, f"scenario.{k}", "missing (a name)")
    duration = _num(sc.get("duration"), file, "scenario.duration", positive=True)
    rate = _num(sc.get("rate"), file, "scenario.rate", positive=True)
    if duration * rate > MAX_STEPS:
        raise ModelError(file, "scenario.duration", f"duration x rate = {duration * rate:.0f} steps, over the "
                                                    f"limit of {MAX_STEPS}")
    return {"file": file, "name": str(sc.get("name", file.stem)), "model": sc["model"],
            "controller": sc["controller"], "duration": duration, "rate": rate,
            "mismatch": dict((data.get("plant") or {}).get("mismatch") or {}),
            "plant_keys": data.get("plant") or {},
            "initial": dict((data.get("initial") or {}).get("state") or {}),
            "target": dict(data.get("target") or {}), "setpoint": dict(data.get("setpoint") or {}),
            "report": dict(data.get("report") or {})}


def _vector(names, given: dict, file, key, default=None):
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ModelError(file, f"{key}.{unknown[0]}", f"unknown name (known: {', '.join(names)})")
    out = []
    for n in names:
        if n in given:
            out.append(_num(given[n], file, f"{key}.{n}"))
        elif default is not None:
            out.append(default)
        else:
            raise ModelError(file, f"{key}.{n}", "missing")
    return np.array(out)


def run_scenario(sc: dict, progress=True) -> dict:
    from .. import runtime

    file = sc["file"]
    for k in sc["plant_keys"]:
        if k != "mismatch":
            raise ModelError(file, f"plant.{k}", "unknown key (known: mismatch)")
    try:
        plant_b = runtime.load_bundle(sc["model"], "dynamics")
        law_b = runtime.load_bundle(sc["model"], sc["controller"])
    except ArgumentError as exc:
        raise ModelError(file, "scenario", str(exc)) from None
    rhs = plant_b.function("rhs")
    law_name = next((f for f in law_b.functions if f.endswith("_law")), law_b.functions[0])
    law = law_b.function(law_name)
    states = plant_b.data["model"]["states"]
    angles = set(plant_b.data["model"].get("angles", []))
    # plant parameters: nominal x mismatch factor, each within the declared uncertainty
    pp = plant_b.params()
    for k, fac in sc["mismatch"].items():
        if k not in pp:
            raise ModelError(file, f"plant.mismatch.{k}", f"unknown parameter (known: {', '.join(pp)})")
        fac = _num(fac, file, f"plant.mismatch.{k}", positive=True)
        unc = plant_b.symbols.get(k, {}).get("uncertainty", 0.0)
        if abs(fac - 1.0) * abs(pp[k]) > unc * (1 + 1e-9):
            raise ModelError(file, f"plant.mismatch.{k}", f"{pp[k] * fac:g} is outside the declared bounds "
                                                          f"{pp[k]:g} +- {unc:g}")
        pp[k] *= fac
    pvec = tuple(pp[n] for n in plant_b.param_names)
    x0 = _vector(states, sc["initial"], file, "initial.state")
    # exogenous inputs of the law
    args = {a["name"]: a for a in law.inputs}
    fixed = {}
    if "target" in args:
        syms = args["target"]["symbols"]
        bases = sorted({s for s in syms if not any(s.startswith(b + "_d") and s != b for b in syms if b != s)})
        tv = []
        for s in syms:
            if s in sc["target"]:
                tv.append(_num(sc["target"][s], file, f"target.{s}"))
            elif any(s.startswith(b + "_d") for b in sc["target"]):
                tv.append(0.0)      # derivatives of a constant target
            else:
                raise ModelError(file, f"target.{s}", "missing")
        unknown = sorted(set(sc["target"]) - set(syms))
        if unknown:
            raise ModelError(file, f"target.{unknown[0]}", f"unknown signal (known: {', '.join(bases)})")
        fixed["target"] = tuple(tv)
    if "setpoint" in args:
        fixed["setpoint"] = tuple(_vector(args["setpoint"]["symbols"], sc["setpoint"], file, "setpoint"))
    n_int = len(args["integrals"]["symbols"]) if "integrals" in args else 0
    snames = next(o["names"] for o in law.outputs if o["name"] == "surfaces")
    rep = sc["report"]
    tol = _vector(snames, rep.get("tolerance", {}), file, "report.tolerance", default=0.01)
    hold = _num(rep.get("hold", 0.1 * sc["duration"]), file, "report.hold", positive=True)

    dt = 1.0 / sc["rate"]
    nsteps = int(round(sc["duration"] * sc["rate"]))
    x = np.concatenate([x0, np.zeros(n_int)])
    T, X, U, S, status = [], [], [], [], []
    t0 = time.perf_counter()
    shown = -1
    for k in range(nsteps):
        t = k * dt
        call = dict(fixed, state=tuple(x[:len(states)]))
        if n_int:
            call["integrals"] = tuple(x[len(states):])
        out = law(**call)
        u = np.asarray(out["input"], dtype=float)
        if out["status"] == 2 or not np.all(np.isfinite(u)):
            raise SimulationError(f"{file}: the law returned non-finite input at t = {t:.2f} s "
                                  f"(state {np.round(x[:len(states)], 4).tolist()})")
        dint = np.asarray(out.get("integrands", ()), dtype=float)

        def f(_t, y):
            d = np.asarray(rhs.raw(tuple(y[:len(states)]), tuple(u), pvec)[0], dtype=float)
            return np.concatenate([d, dint]) if n_int else d
        sol = solve_ivp(f, (t, t + dt), x, rtol=1e-8, atol=1e-10)
        if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
            raise SimulationError(f"{file}: the plant integration failed at t = {t:.2f} s")
        T.append(t); X.append(x[:len(states)].copy()); U.append(u); S.append(np.asarray(out["surfaces"]))
        status.append(int(out["status"]))
        x = sol.y[:, -1]
        if progress and sys.stderr.isatty():
            pct = int(100 * (k + 1) / nsteps)
            if pct != shown and pct % 10 == 0:
                print(f"\rnhgen simulate: {sc['name']}: {pct}%", end="", file=sys.stderr)
                shown = pct
    if progress and sys.stderr.isatty():
        print(file=sys.stderr)
    T, X, U, S = np.array(T), np.array(X), np.array(U), np.array(S)
    last = T >= T[-1] - hold
    within = np.all(np.abs(S[last]) <= tol, axis=1)
    converged = bool(np.all(within))
    inside = np.all(np.abs(S) <= tol, axis=1)
    reach = None
    for i in range(len(T)):
        if inside[i:].all():
            reach = float(T[i])
            break
    return {
        "scenario": sc["name"], "file": str(file), "model": sc["model"], "controller": sc["controller"],
        "duration_s": sc["duration"], "rate_hz": sc["rate"], "steps": nsteps, "mismatch": sc["mismatch"],
        "converged": converged, "reach_time_s": reach,
        "final_state": {n: float(v) for n, v in zip(states, X[-1])},
        "final_surfaces": {n: float(v) for n, v in zip(snames, S[-1])},
        "max_abs_input": {n: float(v) for n, v in zip(plant_b.data["model"]["inputs"], np.max(np.abs(U), axis=0))},
        "singular_steps": int(sum(1 for s in status if s == 1)),
        "wall_time_s": time.perf_counter() - t0,
        "_series": {"t": T, "x": X, "u": U, "s": S, "states": states, "inputs": plant_b.data["model"]["inputs"],
                    "surfaces": snames, "tol": tol, "angles": angles,
                    "units": {n: plant_b.symbols.get(n, {}).get("unit", "") for n in
                              [*states, *plant_b.data["model"]["inputs"]]}},
    }


def plot_scenario(res: dict, path) -> None:
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = res["_series"]
    t = s["t"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for i, n in enumerate(s["states"]):
        unit = s["units"].get(n, "")
        axes[0].plot(t, s["x"][:, i], label=f"{n} ({unit})" if unit else n)
    axes[0].set_ylabel("state (units in legend)")
    axes[0].set_title(f"{res['scenario']}: {'converged' if res['converged'] else 'not converged'}, reach time "
                      + (f"{res['reach_time_s']:.2f} s" if res["reach_time_s"] is not None else "not reached"))
    for i, n in enumerate(s["inputs"]):
        unit = s["units"].get(n, "")
        axes[1].step(t, s["u"][:, i], where="post", label=f"{n} ({unit})" if unit else n)
    axes[1].set_ylabel("input (units in legend)")
    for i, n in enumerate(s["surfaces"]):
        line, = axes[2].plot(t, s["s"][:, i], label=n)
        axes[2].axhline(s["tol"][i], color=line.get_color(), ls=":", label=f"|{n}| tolerance")
        axes[2].axhline(-s["tol"][i], color=line.get_color(), ls=":")
    axes[2].set_ylabel("surface value (surface units)")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(loc="best", fontsize="small")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue(), "--plot")


def cmd_scenario(args) -> int:
    for opt, val in (("--plot", args.plot), ("--json", args.json)):
        if val is not None:
            if not str(val).strip():
                raise ArgumentError(opt, "empty path")
            check_writable(val, opt)
    if args.plot and args.json and Path(args.plot).resolve() == Path(args.json).resolve():
        raise ArgumentError("--json", "the same path as --plot")
    sc = load_scenario(args.file)
    res = run_scenario(sc)
    public = {k: v for k, v in res.items() if not k.startswith("_")}
    if args.json:
        write_json(args.json, public)
    if args.plot:
        plot_scenario(res, args.plot)
    reach = f"{res['reach_time_s']:.2f} s" if res["reach_time_s"] is not None else "not reached"
    print(f"{res['scenario']}: {'converged' if res['converged'] else 'NOT converged'}; reach time {reach}; "
          "final surfaces " + ", ".join(f"{k} = {v:.3g}" for k, v in res["final_surfaces"].items()))
    return 0 if res["converged"] else 1


def register_scenarios(subparsers) -> None:
    p = subparsers.add_parser("scenario", help="run a scenario file (any model and controller; "
                                               "also `nhgen simulate FILE.toml`)")
    p.add_argument("file", metavar="FILE", help="scenario TOML file")
    p.add_argument("--plot", metavar="FILE", default=None, help="write a PNG figure")
    p.add_argument("--json", metavar="FILE", default=None, help="write the report as JSON")
    p.set_defaults(func=cmd_scenario)
