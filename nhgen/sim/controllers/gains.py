"""Controller gains and supervisor settings of a generated law bundle, from its manifest.

The manifest's ``data.controller`` holds the gains of the controller file the
bundle was derived from (``gains``) and its supervisor settings (``hybrid``).
:class:`ControllerSettings` applies ``--gain NAME=VALUE`` overrides to them:
an unknown name is an error that lists the bundle's gains, a value outside
the gain's admissible interval (``symbols.<gain>.interval``) is an error that
names it.  Where a manifest does not carry a gain's interval, or a nested
supervisor table, they are read from the controller file itself with the
light loader (:func:`nhgen.model.settings.controller_file_settings`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from ...errors import ArgumentError
from ...runtime import RuntimeBundle

__all__ = ["Gain", "ControllerSettings", "parse_gain_items"]


@dataclass(frozen=True)
class Gain:
    name: str
    value: float
    interval: tuple[float, float, bool, bool] | None = None    # lo, hi, lo_closed, hi_closed
    unit: str = ""
    doc: str = ""

    def admits(self, v: float) -> bool:
        if not math.isfinite(v):
            return False
        if self.interval is None:
            return True
        lo, hi, lc, hc = self.interval
        return (v >= lo if lc else v > lo) and (v <= hi if hc else v < hi)

    def interval_text(self) -> str:
        if self.interval is None:
            return "(-inf, inf)"
        lo, hi, lc, hc = self.interval
        return f"{'[' if lc else '('}{lo:g}, {hi:g}{']' if hc else ')'}"


def parse_gain_items(items, argument="--gain") -> dict[str, float]:
    """``["NAME=VALUE", ...]`` -> ``{name: value}``; malformed items are one-line errors."""
    out = {}
    for item in items or []:
        name, sep, value = str(item).partition("=")
        name = name.strip()
        if not sep or not name:
            raise ArgumentError(argument, f"expected NAME=VALUE, got {item!r}")
        try:
            out[name] = float(value)
        except ValueError:
            raise ArgumentError(argument, f"{name}: not a number: {value!r}") from None
    return out


def _interval_from_manifest(sym: Mapping) -> tuple | None:
    iv = sym.get("interval")
    if not isinstance(iv, (list, tuple)) or len(iv) != 4:
        return None
    lo, hi, lc, hc = iv
    return (-math.inf if lo is None else float(lo), math.inf if hi is None else float(hi), bool(lc), bool(hc))


class ControllerSettings:
    """The gains (with overrides) and supervisor settings of ``bundle``'s controller."""

    def __init__(self, bundle: RuntimeBundle, overrides: Mapping[str, float] | None = None,
                 argument: str = "--gain", defaults: Mapping[str, float] | None = None):
        self.bundle = bundle
        data = bundle.data.get("controller") or {}
        self.name = data.get("name", bundle.name)
        nominal = {k: float(v) for k, v in (data.get("gains") or {}).items()}
        self.hybrid = dict(data.get("hybrid") or {})
        self.file = None
        intervals = {k: _interval_from_manifest(bundle.symbols.get(k, {})) for k in nominal}
        if any(v is None for v in intervals.values()) or "saturated_gains" not in self.hybrid:
            from ...model.settings import controller_file_settings
            try:
                self.file, file_iv, file_hybrid = controller_file_settings(bundle.model, self.name)
            except ArgumentError:
                file_iv, file_hybrid = {}, {}
            intervals = {k: v if v is not None else file_iv.get(k) for k, v in intervals.items()}
            for k, v in file_hybrid.items():
                self.hybrid.setdefault(k, v)
        requested = dict(defaults or {})
        requested.update(overrides or {})
        unknown = sorted(set(requested) - set(nominal))
        if unknown:
            raise ArgumentError(argument, f"unknown gain {unknown[0]!r} for {bundle.model}/{bundle.name} "
                                          f"(gains: {', '.join(sorted(nominal))})")
        self.gains: dict[str, Gain] = {}
        for k, v0 in nominal.items():
            sym = bundle.symbols.get(k, {})
            g = Gain(k, float(requested.get(k, v0)), intervals.get(k), sym.get("unit", ""), sym.get("doc", ""))
            if not g.admits(g.value):
                where = f" ({self.file})" if self.file else ""
                raise ArgumentError(argument, f"{k} = {g.value:g} is outside its admissible interval "
                                              f"{g.interval_text()}{where}")
            self.gains[k] = g

    def __getitem__(self, name: str) -> float:
        return self.gains[name].value

    def layout_overrides(self, extra: Mapping[str, float] | None = None) -> dict[str, float]:
        """Values for the bundle's parameter layout: every gain in it, then ``extra`` (limits)."""
        names = set(self.bundle.param_names)
        out = {k: g.value for k, g in self.gains.items() if k in names}
        out.update(extra or {})
        return out

    def param_vector(self, extra: Mapping[str, float] | None = None) -> tuple[float, ...]:
        return self.bundle.param_vector(self.layout_overrides(extra))
