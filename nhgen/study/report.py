"""The study's report: success rate with its Wilson interval, distributions, worst runs, sensitivity.

* **Success** = converged (every surface, and with a path the distance to the
  target, within its tolerance over the last ``hold`` seconds) and not failed.
  The 95 % interval is Wilson's score interval (``scipy.stats.binomtest``).
* **Worst runs**: failed runs first (earliest failure first), then the
  non-converged by their largest tolerance ratio over the hold window, then the
  converged by reach time.  Each is written as a single scenario file (the
  plant's parameters as absolute values, the gains, the initial state) that
  ``nhgen simulate FILE.toml`` replays.
* **Sensitivity**: for every varied quantity, Spearman's rank correlation
  with the reach time (converged runs) and with the hold-window tolerance
  ratio (runs that did not fail), and the success rates in the lower and upper
  halves of its range.
"""
from __future__ import annotations

import json
import math

import numpy as np

from .engine import REASONS


def _f(v):
    v = float(v)
    return v if math.isfinite(v) else None


def wilson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    from scipy.stats import binomtest
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return float(ci.low), float(ci.high)


def distribution(v, unit: str) -> dict:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"unit": unit, "count": 0}
    q = np.quantile(v, [0.0, 0.05, 0.5, 0.95, 1.0])
    return {"unit": unit, "count": int(v.size), "mean": float(np.mean(v)), "min": float(q[0]), "p5": float(q[1]),
            "median": float(q[2]), "p95": float(q[3]), "max": float(q[4])}


def varied_columns(spec: dict, P: dict, res: dict) -> list[tuple[str, str, np.ndarray]]:
    """(label, unit, values) of every quantity the study varies."""
    from .plan import unit_of

    cols = []
    pnames = P["plant_b"].param_names
    for name, _, _ in spec["vary"]:
        cols.append((name, unit_of(P, "plant", name), res["plant_params"][:, pnames.index(name)]))
    for state, _ in spec.get("initial", []):
        cols.append((f"initial.{state}", P["plant_b"].symbols.get(state, {}).get("unit", ""),
                     res["initial_state"][:, P["states"].index(state)]))
    for kind, name, *_ in spec.get("axes", []):
        if kind == "plant":
            v = res["plant_params"][:, pnames.index(name)]
        elif kind == "gain":
            v = res["law_params"][:, P["law_b"].param_names.index(name)]
        else:
            v = res["initial_state"][:, P["states"].index(name)]
        label = f"initial.{name}" if kind == "initial" else name
        if not any(c[0] == label for c in cols):
            cols.append((label, unit_of(P, kind, name) if kind != "initial" else
                         P["plant_b"].symbols.get(name, {}).get("unit", ""), v))
    return cols


def success(res) -> np.ndarray:
    return res["converged"] & ~res["failed"]


def worst_order(res) -> np.ndarray:
    failed, conv = res["failed"], success(res)
    ratio = np.nan_to_num(res["hold_ratio"], nan=np.inf)
    reach = np.nan_to_num(res["reach_time"], nan=np.inf)
    tf = np.nan_to_num(res["fail_time"], nan=np.inf)
    # failed (earliest first), then not converged (largest ratio first), then converged (longest reach first)
    group = np.where(failed, 0, np.where(conv, 2, 1))
    key2 = np.where(failed, tf, np.where(conv, -reach, -ratio))
    return np.lexsort((res["index"], key2, group))


def sensitivity(cols, res) -> dict:
    from scipy.stats import spearmanr

    ok = success(res)
    notfailed = ~res["failed"]
    out = {}
    for label, unit, v in cols:
        entry = {"unit": unit}
        for what, mask, y in (("reach_time", ok, res["reach_time"]), ("hold_ratio", notfailed, res["hold_ratio"])):
            if mask.sum() >= 3 and np.ptp(v[mask]) > 0 and np.ptp(y[mask]) > 0:
                entry[f"spearman_{what}"] = _f(spearmanr(v[mask], y[mask]).statistic)
            else:
                entry[f"spearman_{what}"] = None
        mid = 0.5 * (np.min(v) + np.max(v))
        lo, hi = v <= mid, v > mid
        entry["success_lower_half"] = _f(ok[lo].mean()) if lo.any() else None
        entry["success_upper_half"] = _f(ok[hi].mean()) if hi.any() else None
        out[label] = entry
    return out


def summarize(spec: dict, P: dict, res: dict, worst: int = 5) -> dict:
    n = len(res["index"])
    ok = success(res)
    k = int(ok.sum())
    lo, hi = wilson(k, n)
    inputs = P["inputs"]
    unit = lambda name: P["plant_b"].symbols.get(name, {}).get("unit", "")   # noqa: E731
    fails = {}
    for c in np.unique(res["fail_code"][res["failed"]]):
        fails[REASONS[int(c)]] = int(np.sum(res["fail_code"] == c))
    cols = varied_columns(spec, P, res)
    order = worst_order(res)[:worst]
    worst_runs = []
    for i in order:
        worst_runs.append({
            "run": int(res["index"][i]), "success": bool(ok[i]), "failed": bool(res["failed"][i]),
            "reason": REASONS[int(res["fail_code"][i])] or None, "fail_time_s": _f(res["fail_time"][i]),
            "reach_time_s": _f(res["reach_time"][i]), "hold_ratio": _f(res["hold_ratio"][i]),
            "error_max_hold_m": _f(res["error_max_hold"][i]), "guard_steps": int(res["guard_steps"][i]),
            "peak_input": {nm: _f(res["peak_input"][i, j]) for j, nm in enumerate(inputs)},
            "varied": {label: float(v[i]) for label, _, v in cols},
        })
    dists = {"reach_time": distribution(res["reach_time"][ok], "s"),
             "hold_ratio": distribution(res["hold_ratio"], "1 (max |s|/tol over the hold window)"),
             "guard_steps": distribution(res["guard_steps"], "control steps")}
    for j, nm in enumerate(inputs):
        dists[f"peak_{nm}"] = distribution(res["peak_input"][:, j], unit(nm))
    if P["path"] is not None or P.get("setpoint_tolerance") is not None:
        dists["error_max_hold"] = distribution(res["error_max_hold"], "m")
        dists["error_rms_hold"] = distribution(res["error_rms_hold"], "m")
        dists["error_final"] = distribution(res["error_final"], "m")
    summary = {
        "kind": spec["kind"], "scenario": spec["scenario"], "model": P["plant_b"].model,
        "controller": P["law_b"].name, "runs": n, "seed": spec["seed"], "distribution": spec["distribution"],
        "varied": {name: {"nominal": nom, "plus_minus": unc, "unit": P["plant_b"].symbols.get(name, {}).get("unit", "")}
                   for name, nom, unc in spec["vary"]},
        "initial_perturbation": {s: pm for s, pm in spec.get("initial", [])},
        "axes": [{"kind": a[0], "name": a[1], "lo": a[2], "hi": a[3], "n": a[4]} for a in spec.get("axes", [])],
        "runs_per_point": spec.get("per_point", 1),
        "success": k, "success_rate": k / n, "success_ci95_wilson": [lo, hi],
        "failed": int(res["failed"].sum()), "failures": fails,
        "not_converged": int((~res["converged"] & ~res["failed"]).sum()),
        "runs_with_guard_hits": int((res["guard_steps"] > 0).sum()),
        **({"retriggers": distribution(res["retriggers"], "re-triggers of the supervisor")}
           if P.get("hybrid") is not None else {}),
        "distributions": dists, "worst": worst_runs, "sensitivity": sensitivity(cols, res),
    }
    if spec.get("axes"):
        from .plan import grid_values
        vals = grid_values(spec)
        shape = tuple(len(v) for v in vals)
        rate = ok.reshape(shape + (spec["per_point"],)).mean(axis=-1)
        summary["grid"] = {"values": [v.tolist() for v in vals], "success_rate": rate.tolist()}
    return json.loads(json.dumps(summary, allow_nan=True).replace("NaN", "null"))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(a) for a in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(a)}" for k, a in v.items()) + " }"
    raise TypeError(type(v))


def replay_toml(sc_raw: dict, P: dict, res: dict, i: int, run: int, spec_text: str) -> str:
    """A single scenario file that replays run ``i`` exactly (absolute plant parameters, gains, initial state)."""
    pnames = P["plant_b"].param_names
    data = {k: dict(v) for k, v in sc_raw.items()}
    data.setdefault("scenario", {})["name"] = f"{data['scenario'].get('name', 'scenario')}-run{run}"
    nominal = P["plant_b"].params()
    params = {n: float(res["plant_params"][i, j]) for j, n in enumerate(pnames)
              if float(res["plant_params"][i, j]) != nominal[n]}
    data["plant"] = {"parameters": params} if params else {}
    lnames = P["law_b"].param_names
    nominal_l = P["law_b"].params()
    gains = {n: float(res["law_params"][i, j]) for j, n in enumerate(lnames)
             if float(res["law_params"][i, j]) != nominal_l[n]}
    ctl = {k: v for k, v in data.get("controller", {}).items() if k != "gains"}
    if gains:
        ctl["gains"] = gains
    if ctl:
        data["controller"] = ctl
    else:
        data.pop("controller", None)
    init = dict(data.get("initial", {}))
    init["state"] = {s: float(res["initial_state"][i, j]) for j, s in enumerate(P["states"])}
    data["initial"] = init
    if "noise_seed" in res:
        data["measure"] = dict(data.get("measure", {}), seed=int(res["noise_seed"][i]))
    lines = [f"# Run {run} of the study {spec_text}: replay with `nhgen simulate` on this file."]
    for sec in ("scenario", "controller", "plant", "initial", "measure", "target", "setpoint", "report"):
        if sec in data and data[sec]:
            lines.append(f"\n[{sec}]")
            for k, v in data[sec].items():
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"
