"""What a study runs: the runs' plant parameters, gains and initial states, from the seed and the run index.

A study is a plain, picklable ``spec`` (dict): the scenario file, the project,
the kind (``montecarlo`` or ``sweep``), the number of runs, the seed, the varied
parameters with their bounds and distribution, the initial-condition
perturbations and the sweep axes.  :func:`draw` gives the inputs of the runs
``lo .. hi-1`` from it; run ``i``'s random numbers come from
``numpy.random.SeedSequence(seed, spawn_key=(i,))`` alone, so a run is the same
whichever chunk or worker computes it.

Distributions of a plant parameter with nominal value ``p0`` and declared
uncertainty ``u`` (Table 3.2 for the USV), times ``scale``:

* ``uniform``: ``p0 + u (2 U - 1)``, U uniform on [0, 1);
* ``normal``: ``p0 + u Z / 3``, Z standard normal truncated to [-3, 3] (by the
  inverse CDF of a uniform draw, so one uniform per parameter and run in both
  cases): the declared bound is three standard deviations.
"""
from __future__ import annotations

import hashlib
import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.special import ndtr, ndtri

from ..errors import ArgumentError, ModelError

DISTRIBUTIONS = ("uniform", "normal")
KINDS = ("montecarlo", "sweep")
#: runs of one study: its per-run results (about 0.5 kB a run) are merged in memory
MAX_RUNS = 1_000_000
MAX_GRID = 1_000_000
_Z = 3.0


def spec_key(spec: dict) -> str:
    """SHA-256 of the study's definition (what makes two studies the same, for resuming)."""
    keep = {k: v for k, v in spec.items() if k not in ("root",)}
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]


def load(spec: dict):
    """(scenario, prepared, Batch) of a spec; cached per process (each worker prepares once)."""
    return _load(json.dumps(spec, sort_keys=True))


@lru_cache(maxsize=8)
def _load(text: str):
    from .. import project
    from ..sim import generic
    from .engine import Batch

    spec = json.loads(text)
    if spec.get("root"):
        project.use(spec["root"])
    sc = generic.load_scenario(spec["scenario"])
    P = generic.prepare(sc)
    return sc, P, Batch(sc, P)


def parameter_bounds(P: dict, vary, bounds: dict, scale: float, file) -> dict[str, tuple[float, float]]:
    """(nominal, half-width) of each varied plant parameter, from the manifest (or ``--bound``)."""
    plant_b = P["plant_b"]
    names = plant_b.param_names
    declared = [n for n in names if plant_b.symbols.get(n, {}).get("uncertainty", 0.0) > 0]
    if vary == ["all"]:
        vary = declared
    out = {}
    for v in vary:
        if v not in names:
            raise ArgumentError("--vary", f"{v!r} is not a parameter of {P['plant_b'].model}/dynamics "
                                          f"(parameters: {', '.join(names)})")
    for k in bounds:
        if k not in names:
            raise ArgumentError("--bound", f"{k!r} is not a parameter of {plant_b.model}/dynamics "
                                           f"(parameters: {', '.join(names)})")
        if k not in vary:
            raise ArgumentError("--bound", f"{k} is not varied (add it to --vary)")
    manifest = Path(plant_b.module.__file__).parent.parent / f"{plant_b.name}.manifest.json"
    for v in sorted(set(vary), key=names.index):
        sym = plant_b.symbols.get(v, {})
        nom = float(plant_b.params()[v])
        unc = float(bounds.get(v, sym.get("uncertainty", 0.0))) * scale
        where = ("--bound", f"{v}={bounds[v]:g}") if v in bounds else (str(manifest), f"symbols.{v}.uncertainty")
        if unc <= 0:
            if v in bounds:
                raise ArgumentError("--bound", f"{v}: the half-width must be positive, got {bounds[v]:g}")
            raise ArgumentError("--vary", f"{v} has no declared uncertainty in {manifest.name}: nothing to vary")
        unit = sym.get("unit", "")
        lo = nom - unc
        # masses and inertias (kg, kg m^2), drag coefficients and exponents: physically positive
        if nom > 0 and lo <= 0:
            msg = f"{v} = {nom:g} +- {unc:g} {unit} reaches {lo:g}: a non-positive {sym.get('doc', v)}"
            if where[0] == "--bound":
                raise ArgumentError("--bound", msg)
            raise ModelError(where[0], where[1], msg)
        out[v] = (nom, unc)
    return out


def parse_axis(text: str) -> tuple[str, float, float, int]:
    """``NAME=LO:HI:N`` of ``--param``."""
    name, eq, rng = str(text).partition("=")
    parts = rng.split(":")
    if not eq or not name or len(parts) != 3:
        raise ArgumentError("--param", f"expected NAME=LO:HI:N, got {text!r}")
    try:
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise ArgumentError("--param", f"expected NAME=LO:HI:N with numbers, got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or n < 1 or (n > 1 and not hi > lo):
        raise ArgumentError("--param", f"{text!r}: need finite LO < HI and N >= 1")
    return name.strip(), lo, hi, n


def resolve_axis(P: dict, name: str) -> tuple[str, str, int]:
    """(kind, name, index): ``initial.STATE``, a plant parameter, or a gain of the law (``gain.NAME`` forces the law)."""
    plant_b, law_b = P["plant_b"], P["law_b"]
    if name.startswith("initial."):
        st = name.removeprefix("initial.")
        if st not in P["states"]:
            raise ArgumentError("--param", f"{st!r} is not a state of {plant_b.model} ({', '.join(P['states'])})")
        return "initial", st, P["states"].index(st)
    forced = name.startswith("gain.")
    base = name.removeprefix("gain.")
    if not forced and base in plant_b.param_names:
        return "plant", base, plant_b.param_names.index(base)
    if base in law_b.param_names:
        return "gain", base, law_b.param_names.index(base)
    raise ArgumentError("--param", f"{name!r} is not a plant parameter, a gain of {law_b.name} or initial.STATE "
                                   f"(plant: {', '.join(plant_b.param_names)}; law: {', '.join(law_b.param_names)})")


def unit_of(P: dict, kind: str, name: str) -> str:
    b = P["law_b"] if kind == "gain" else P["plant_b"]
    return b.symbols.get(name, {}).get("unit", "") or ""


def grid_values(spec: dict) -> list[np.ndarray]:
    return [np.linspace(lo, hi, n) if n > 1 else np.array([lo]) for (_, _, lo, hi, n) in spec.get("axes", [])]


def draw(spec: dict, P: dict, lo: int, hi: int):
    """Plant parameters (N, p), law parameters (N, q) and initial states (N, n) of runs lo..hi-1."""
    plant_b = P["plant_b"]
    N = hi - lo
    pp = np.tile(np.asarray(P["pvec"], dtype=float), (N, 1))
    lp = np.tile(np.asarray(P["law_params"], dtype=float), (N, 1))
    x0 = np.tile(np.asarray(P["x0"], dtype=float), (N, 1))
    vary = spec["vary"]                   # [[name, nominal, half-width], ...] in the model's order
    init = spec.get("initial", [])        # [[state, half-width], ...]
    k = len(vary) + len(init)
    if k:
        U = np.empty((N, k))
        for r, i in enumerate(range(lo, hi)):
            U[r] = np.random.default_rng(np.random.SeedSequence(spec["seed"], spawn_key=(i,))).random(k)
        for j, (name, nom, unc) in enumerate(vary):
            col = plant_b.param_names.index(name)
            if spec["distribution"] == "uniform":
                pp[:, col] = nom + unc * (2.0 * U[:, j] - 1.0)
            else:
                a = ndtr(-_Z)
                pp[:, col] = nom + unc * ndtri(a + U[:, j] * (1.0 - 2.0 * a)) / _Z
        for j, (state, pm) in enumerate(init):
            col = P["states"].index(state)
            x0[:, col] += pm * (2.0 * U[:, len(vary) + j] - 1.0)
    axes = spec.get("axes", [])
    if axes:
        vals = grid_values(spec)
        shape = tuple(len(v) for v in vals)
        point = np.arange(lo, hi) // spec["per_point"]
        idx = np.unravel_index(point, shape)
        for (kind, name, _, _, _), v, ix in zip(axes, vals, idx):
            if kind == "plant":
                pp[:, plant_b.param_names.index(name)] = v[ix]
            elif kind == "gain":
                lp[:, P["law_b"].param_names.index(name)] = v[ix]
            else:
                x0[:, P["states"].index(name)] = v[ix]
    return pp, lp, x0


def run_chunk(spec: dict, lo: int, hi: int) -> dict:
    """Runs lo..hi-1 of the study: their inputs and metrics (the task of one Dask chunk)."""
    sc, P, batch = load(spec)
    pp, lp, x0 = draw(spec, P, lo, hi)
    seeds = noise_seeds(spec, lo, hi) if P["noise"] is not None else None
    res = batch.run(pp, lp, x0, seeds)
    res.update(index=np.arange(lo, hi), plant_params=pp, law_params=lp, initial_state=x0)
    if seeds is not None:
        res["noise_seed"] = seeds
    return res


def noise_seeds(spec: dict, lo: int, hi: int) -> np.ndarray:
    """Run i's measurement-noise seed: from ``SeedSequence(seed, spawn_key=(i, 1))`` (63 bits, a TOML integer)."""
    return np.array([int(np.random.SeedSequence(spec["seed"], spawn_key=(i, 1)).generate_state(1, np.uint64)[0] >> 1)
                     for i in range(lo, hi)], dtype=np.int64)
