"""Hostile-input suite, generated: random TOML mutations of the shipped models fed to the loader.

Each mutated model (structural: a key deleted, renamed, replaced or added with a
hostile value; textual: lines dropped, doubled or cut, characters changed) must
end, within a time bound, either in a clean :class:`~nhgen.errors.ModelError`
(one line, naming the file and, but for file-level errors, the key) or in a
loaded model.  Nothing is written.
"""
from __future__ import annotations

import contextlib
import copy
import math
import signal
import tempfile
import time
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nhgen import project
from nhgen.errors import ModelError, one_line
from nhgen.model import load_model

MODELS = sorted(project.current().models.glob("*.toml"))
BASE = {p.name: p.read_text(encoding="utf-8") for p in MODELS}
#: wall-clock bound of one load (the shipped models load in under 0.1 s)
BOUND_S = 20.0
#: messages that concern the whole file, where no key can be named
FILE_LEVEL = ("TOML syntax error", "empty model file", "not UTF-8 text", "nested too deeply",
              "TOML value cannot be read", "above the limit of")

SETTINGS = settings(deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@contextlib.contextmanager
def time_bound(seconds):
    def expire(signum, frame):  # noqa: ARG001
        raise TimeoutError(f"load ran past {seconds} s")
    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def assert_loads_or_fails_cleanly(text: str):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "mutant.toml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        before = sorted(p.name for p in Path(d).iterdir())
        t0 = time.monotonic()
        with time_bound(BOUND_S):
            try:
                model = load_model(str(path))
                for v in list(model.variants)[:3]:
                    model.with_variant(v)
                err = None
            except ModelError as exc:
                err = exc
        assert time.monotonic() - t0 < BOUND_S
        assert sorted(p.name for p in Path(d).iterdir()) == before       # nothing written
    if err is None:
        return None
    msg = str(err)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg and "Traceback" not in msg, msg
    if err.key is None:
        assert any(w in msg for w in FILE_LEVEL), msg
    else:
        assert msg.startswith(one_line(f"{path}: {err.key}: ")), msg
    return err


# --------------------------------------------------------------------------- structural mutations
hostile_expr = st.sampled_from([
    "", " ", "x +", "omega/0", "sqrt(-1)", "(10**64)**64", "exp(exp(exp(100)))", "7" * 300,
    "-" * 2000 + "x", "+".join(["x"] * 1200), "sin(" * 60 + "x" + ")" * 60, "((x+y)**64)**64",
    "__import__('os')", "lambda: 0", "\ufb01", "x\u00b2", "psi**65", "m11/(m22 - m22)", "q", "1e400",
    "x if y else 0", "[x]", "{x}", "x.real", "abs(x, y)", "spow(x, 1000)", "log(-1)", "acos(2)",
])
scalars = st.one_of(
    st.booleans(), st.integers(-2 ** 70, 2 ** 70), st.sampled_from([0, -1, 1, 10 ** 31, 2 ** 63, 10 ** 400]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e300, 1e-300]),
    st.text(max_size=12), hostile_expr, st.dates(),
)
values = st.one_of(scalars, st.lists(scalars, max_size=3),
                   st.dictionaries(st.text(min_size=1, max_size=6), scalars, max_size=3))
hostile_keys = st.one_of(
    st.sampled_from(["lambda", "if", "class", "None", "\ufb01", "x\u00b2", " ", "a.b", "sin", "pi", "E",
                     "value", "unit", "range", "positive", "uncertainty", "angle", "z1", "u1", "x", "psi",
                     "system", "equilibrium", "bracket_depth", "expect_rank", "definitions", "variant",
                     "inverse", "abbreviations", "map", "inputs", "thrust_table", "pwm", "camera"]),
    st.text(min_size=1, max_size=8))


def _paths(doc, prefix=()):
    """Every key path into nested tables (lists are leaves)."""
    for k, v in doc.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


def _parent(doc, path):
    for k in path[:-1]:
        doc = doc[k]
    return doc


@st.composite
def structural_mutants(draw):
    name = draw(st.sampled_from(sorted(BASE)))
    doc = tomllib.loads(BASE[name])
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(doc))
        if not paths:
            break
        deep = [p for p in paths if len(p) >= 2]
        path = draw(st.sampled_from(deep if deep and draw(st.booleans()) else paths))
        parent = _parent(doc, path)
        op = draw(st.sampled_from(["delete", "replace", "rename", "insert", "copy"]))
        if op == "delete":
            del parent[path[-1]]
        elif op == "replace":
            parent[path[-1]] = draw(values)
        elif op == "rename":
            new = draw(hostile_keys)
            if new not in parent:
                parent[new] = parent.pop(path[-1])
        elif op == "insert":
            table = parent[path[-1]] if isinstance(parent[path[-1]], dict) else parent
            table[draw(hostile_keys)] = draw(values)
        else:                                   # a value of another key put here
            other = draw(st.sampled_from(paths))
            if path[:len(other)] != other:      # not an ancestor: no cycle
                parent[path[-1]] = copy.deepcopy(_parent(doc, other)[other[-1]])
    return name, doc


@settings(SETTINGS, max_examples=90)
@given(structural_mutants())
def test_structural_mutations_end_cleanly(mutant):
    tomli_w = pytest.importorskip("tomli_w")
    _, doc = mutant
    assert_loads_or_fails_cleanly(tomli_w.dumps(doc))


# --------------------------------------------------------------------------- textual mutations
snippets = st.sampled_from(["[", "]", "=", '"', "'", "{", "}", "\x00", "\ufb01", "\n", "#", "\\", "\ufeff",
                            "[states]\n", "x = 1\n", 'psi = "psi**99"\n', "[[equations]]\n", "a = " + "[" * 400,
                            "\udcff", "é", "inf", "nan"])


@st.composite
def textual_mutants(draw):
    name = draw(st.sampled_from(sorted(BASE)))
    lines = BASE[name].splitlines(keepends=True)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["drop", "double", "cut", "char", "insert"]))
        i = draw(st.integers(0, max(0, len(lines) - 1)))
        if not lines:
            lines = [""]
        if op == "drop":
            del lines[i]
        elif op == "double":
            lines.insert(i, lines[i])
        elif op == "cut":
            text = "".join(lines)
            lines = [text[:draw(st.integers(len(text) // 3, len(text)))]]
        elif op == "char":
            line = lines[i]
            j = draw(st.integers(0, len(line)))
            lines[i] = line[:j] + draw(snippets) + line[j + 1:]
        else:
            lines.insert(i, draw(snippets))
    return name, "".join(lines)


@settings(SETTINGS, max_examples=70)
@given(textual_mutants())
def test_textual_mutations_end_cleanly(mutant):
    _, text = mutant
    assert_loads_or_fails_cleanly(text)


# --------------------------------------------------------------------------- baseline
@pytest.mark.parametrize("name", sorted(BASE))
def test_unmutated_models_load(name):
    """The oracle of the suite: every shipped model loads as it is (so a failure is the mutation's)."""
    assert assert_loads_or_fails_cleanly(BASE[name]) is None


def test_suite_reaches_both_outcomes():
    """The mutations are neither all harmless nor all fatal: both outcomes occur on a fixed sample."""
    tomli_w = pytest.importorskip("tomli_w")
    doc = tomllib.loads(BASE["diffdrive.toml"])
    doc["parameters"]["l"]["description"] = "changed, still a model"
    assert assert_loads_or_fails_cleanly(tomli_w.dumps(doc)) is None
    doc["parameters"]["l"]["value"] = math.inf
    err = assert_loads_or_fails_cleanly(tomli_w.dumps(doc))
    assert err is not None and err.key == "parameters.l.value"
