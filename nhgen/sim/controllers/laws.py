"""Generated functions called with a name -> value mapping (robot laws and reference ODEs).

:func:`law` loads ``<model>/<bundle>`` through :mod:`nhgen.runtime` (the
generated numpy code, checked against its manifest) and returns a
:class:`LawFunction`, which packs each argument in the manifest's symbol order.
A missing generated bundle is a one-line error telling the user to run
``nhgen derive``; there is no fallback.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Mapping

from ...errors import SimulationError
from ..bundles import LAW_SOURCE, _load, bundle, generated_root
from ..loop import format_state

__all__ = ["LawFunction", "law", "law_functions", "bundle", "STATUS_NONFINITE", "LAW_SOURCE"]

#: status bit of the generated code: an input or output was NaN or infinite (nhgen.spec.ir)
STATUS_NONFINITE = 2

class LawFunction:
    """A generated function called with a name -> value mapping.

    ``f(values)`` packs each argument in its symbol order and returns
    ``(outputs..., status)`` as the generated scalar numpy code does.
    """

    def __init__(self, function):
        self.function = function
        self.name = function.name
        self.fn = function.impl
        self.layout = [tuple(a["symbols"]) for a in function.inputs]

    def __call__(self, values: Mapping[str, float]):
        try:
            args = [[values[n] for n in names] for names in self.layout]
        except KeyError as exc:
            raise KeyError(f"{self.name}: no value for {exc.args[0]!r}") from None
        return self.fn(*args)

    def checked(self, values: Mapping[str, float], t: float, state=None):
        """Call, and stop the run on status 2 (NONFINITE): the generated code then returns its safe
        value (zeros), which must never be applied silently."""
        res = self(values)
        if int(res[-1]) & STATUS_NONFINITE:
            where = f"; state {format_state(state)}" if state is not None else ""
            bad = {k: v for k, v in values.items() if isinstance(v, float) and not math.isfinite(v)}
            raise SimulationError(f"t = {t:.3f} s: generated law {self.name} returned status 2 "
                                  f"(NONFINITE){where}" + (f"; non-finite inputs {sorted(bad)}" if bad else ""))
        return res


@lru_cache(maxsize=None)
def _functions(root, model: str, name: str) -> dict[str, LawFunction]:
    b = _load(root, model, name)
    return {f: LawFunction(b.function(f)) for f in b.functions}


def law_functions(model: str, name: str) -> dict[str, LawFunction]:
    """Every function of bundle ``model/name`` as a :class:`LawFunction`."""
    bundle(model, name)
    return _functions(generated_root(), model, name)


_LAWS: dict[tuple, LawFunction] = {}


def law(model: str, name: str, function: str) -> LawFunction:
    """The generated function ``model/name/function`` of the current project (cached per project)."""
    key = (generated_root(), model, name, function)
    f = _LAWS.get(key)
    if f is None:
        fns = law_functions(model, name)
        if function not in fns:
            from ...errors import ArgumentError
            raise ArgumentError("function", f"{model}/{name} has no function {function!r} "
                                            f"(functions: {', '.join(fns)})")
        f = _LAWS[key] = fns[function]
    return f
