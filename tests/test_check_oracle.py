"""The check's brackets and ranks against ``symbtools`` (an independent Lie-bracket library).

``symbtools.lie_bracket(f, g, x)`` uses the same convention, ``(dg/dx) f - (df/dx) g``.
Under CI the library must be installed (a missing test dependency fails the run).
"""
from __future__ import annotations

import os
import random

import numpy as np
import pytest
import sympy as sp

try:
    import symbtools as st
except ImportError:  # pragma: no cover - the dependency is declared for tests
    if os.environ.get("CI") == "true":
        raise
    pytest.skip("symbtools is not installed (a test dependency)", allow_module_level=True)

from nhgen.analysis import analysed_system
from nhgen.model import load_model
from nhgen.symbolic.lie import accessibility, lie_bracket


def _words(system, depth, strong=True):
    """Left-normed brackets by symbtools, level by level, with their depth."""
    letters = [system.drift, *system.fields]
    level = list(system.fields) if strong else [system.drift, *system.fields]
    out = [(1, f) for f in level]
    for d in range(2, depth + 1):
        level = [st.lie_bracket(X, Y, list(system.states)) for Y in level for X in letters]
        out += [(d, f) for f in level]
    return out


def _rank(fields, syms, seed):
    rng = random.Random(seed)
    vals = {s: rng.uniform(0.2, 1.3) if s.is_positive else rng.uniform(-1.3, 1.3) for s in syms}
    cols = []
    for f in fields:
        fn = sp.lambdify(list(vals), f, "numpy")
        cols.append(np.asarray(fn(*vals.values()), dtype=float).reshape(-1))
    if not cols:
        return 0
    return int(np.linalg.matrix_rank(np.column_stack(cols), tol=1e-8))


def _growth(system, depth, strong=True):
    words = _words(system, depth, strong)
    syms = sorted(set().union(*(sp.Matrix(f).free_symbols for _, f in words)) | set(system.states), key=str)
    return [max(_rank([f for d, f in words if d <= k], syms, seed) for seed in range(3))
            for k in range(1, depth + 1)]


@pytest.mark.parametrize("name, depth", [("diffdrive", 2), ("kinematic_car", 3), ("usv", 3)])
def test_growth_matches_symbtools(name, depth):
    system = analysed_system(load_model(name))
    ours = accessibility(system, depth)
    theirs = _growth(system, depth)
    assert ours.strong.growth == theirs[:len(ours.strong.growth)]
    assert ours.strong.rank == theirs[-1]
    if ours.full is not ours.strong:
        assert ours.full.rank == _growth(system, depth, strong=False)[-1]


def test_spanning_fields_are_symbtools_brackets():
    system = analysed_system(load_model("usv"))
    x = list(system.states)
    F, g1, g2 = system.drift, *system.fields
    theirs = {
        "[F,g1]": st.lie_bracket(F, g1, x),
        "[F,g2]": st.lie_bracket(F, g2, x),
        "[g2,[F,g1]]": st.lie_bracket(g2, st.lie_bracket(F, g1, x), x),
        "[[F,g2],[F,g1]]": st.lie_bracket(st.lie_bracket(F, g2, x), st.lie_bracket(F, g1, x), x),
    }
    basis = {b.label: b.field for b in accessibility(system, 4).basis}
    for label, field in theirs.items():
        assert (basis[label] - sp.Matrix(field)).applyfunc(sp.simplify) == sp.zeros(6, 1), label
        assert (lie_bracket(*_split(label, system), x) - sp.Matrix(field)).applyfunc(sp.simplify) == sp.zeros(6, 1)


def _split(label, system):
    """The two arguments of a bracket label such as [g2,[F,g1]], as fields."""
    names = {"F": system.drift, "g1": system.fields[0], "g2": system.fields[1]}
    x = list(system.states)

    def build(s):
        if s in names:
            return names[s]
        inner = s[1:-1]
        depth = 0
        for i, ch in enumerate(inner):
            depth += ch == "["
            depth -= ch == "]"
            if ch == "," and depth == 0:
                return st.lie_bracket(build(inner[:i]), build(inner[i + 1:]), x)
        raise ValueError(s)

    inner = label[1:-1]
    depth = 0
    for i, ch in enumerate(inner):
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            return build(inner[:i]), build(inner[i + 1:])
    raise ValueError(label)
