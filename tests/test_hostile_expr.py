"""Hostile-input suite, generated: expressions of random depth and size fed to the model
expression parser (:func:`nhgen.model.expr.parse_expr`).

Every input must end, within a time bound, either in a clean
:class:`~nhgen.errors.ModelError` (one line, naming the file and the key) or in
an expression that respects the declared limits: only declared symbols, no
infinity, no complex or oversized constant, no power above the exponent limit.
"""
from __future__ import annotations

import contextlib
import signal
import time

import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nhgen.errors import ModelError
from nhgen.model import expr as E

FILE, KEY = "hostile.toml", "equations.theta"
x, y, theta = sp.symbols("x y theta", real=True)
m = sp.Symbol("m", positive=True)
NAMES = {"x": x, "y": y, "theta": theta, "m": m}
#: wall-clock bound of one parse; the slowest accepted input takes milliseconds
BOUND_S = 5.0

SETTINGS = settings(max_examples=250, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@contextlib.contextmanager
def time_bound(seconds):
    """Turn a hang into a test failure (SIGALRM in the main thread)."""
    def expire(signum, frame):  # noqa: ARG001
        raise TimeoutError(f"parse ran past {seconds} s")
    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(text):
    """Parse under the time bound; return the expression or the ModelError (anything else raises)."""
    t0 = time.monotonic()
    with time_bound(BOUND_S):
        try:
            result = E.parse_expr(text, NAMES, FILE, KEY)
        except ModelError as exc:
            result = exc
    assert time.monotonic() - t0 < BOUND_S
    return result


def assert_clean(text):
    r = outcome(text)
    if isinstance(r, ModelError):
        msg = str(r)
        assert msg.startswith(f"{FILE}: {KEY}: "), msg
        assert "\n" not in msg and "Traceback" not in msg, msg
        assert r.file == FILE and r.key == KEY
        return r
    assert isinstance(r, sp.Expr), (text, r)
    assert r.free_symbols <= set(NAMES.values()), (text, r)
    assert not r.has(sp.zoo, sp.oo, -sp.oo, sp.nan, sp.I), (text, r)
    for a in r.atoms(sp.Number):
        assert abs(a) <= E.MAX_MAGNITUDE, (text, a)
    for p in r.atoms(sp.Pow):
        assert not (p.exp.is_Number and abs(p.exp) > E.MAX_EXPONENT), (text, p)
    # independent of the parser's own measure: SymPy's traversal of the tree as written out
    assert sum(1 for _ in sp.preorder_traversal(r)) <= E.MAX_TREE_NODES
    assert _height(r) <= E.MAX_TREE_HEIGHT
    return r


def _height(e):
    return 1 + max((_height(a) for a in e.args), default=0)


# --------------------------------------------------------------------------- grammar
names = st.sampled_from(["x", "y", "theta", "m", "pi", "E", "q", "fi", "\ufb01", "x\u00b2", "lambda",
                         "__import__", "sin", "I", "oo", "nan"])
ints = st.one_of(st.integers(-10, 10), st.integers(-10 ** 40, 10 ** 40),
                 st.sampled_from([10 ** 30, 10 ** 31, 2 ** 64]))
floats = st.one_of(st.floats(allow_nan=False, allow_infinity=False, width=64),
                   st.sampled_from([1e30, 1e31, 1e308, 5e-324, -0.0, 0.1]))
numbers = st.one_of(ints.map(str), floats.map(repr), st.sampled_from(["1e999", "0x1f", "1_000", "7" * 60,
                                                                      "1j", "0b101", "1e-999"]))
leaves = st.one_of(names, numbers)
binops = st.sampled_from(["+", "-", "*", "/", "**", "//", "%", "^", "@", "<", " and ", "|"])
functions = st.sampled_from(sorted(E.FUNCTIONS) + ["erf", "eval", "getattr", "print"])


def _compose(children):
    return st.one_of(
        st.tuples(children, binops, children).map(lambda t: f"({t[0]}{t[1]}{t[2]})"),
        st.tuples(children, binops, children).map(lambda t: f"{t[0]}{t[1]}{t[2]}"),
        st.tuples(st.sampled_from(["-", "+", "~", "not "]), children).map(lambda t: t[0] + t[1]),
        st.tuples(functions, st.lists(children, max_size=3)).map(lambda t: f"{t[0]}({', '.join(t[1])})"),
        st.tuples(children, st.sampled_from([".real", "[0]", ".__class__", "(1)"])).map(lambda t: t[0] + t[1]),
        st.tuples(children, st.sampled_from(["x", "m"]), children)
        .map(lambda t: f"lambda {t[1]}: {t[0]} if {t[2]} else 0"),
    )


expressions = st.recursive(leaves, _compose, max_leaves=40)


@st.composite
def deep(draw):
    """One core expression wrapped in a random stack of up to 120 unary or call layers."""
    core = draw(st.one_of(leaves, expressions))
    for _ in range(draw(st.integers(0, 120))):
        layer = draw(st.sampled_from(["-{}", "({})", "sin({})", "exp({})", "sqrt({})", "({})**2",
                                      "{}*x", "({})**64", "log({})", "spow({}, 3)"]))
        core = layer.format(core)
    return core


@st.composite
def chains(draw):
    """Long flat sums and products (a 3000-term sum fits the length limit)."""
    term = draw(st.sampled_from(["x", "1", "m", "-x", "sin(x)", "0.5", "10**20"]))
    n = draw(st.integers(1, 3000))
    op = draw(st.sampled_from(["+", "*", "-", "/", "**"]))
    return op.join([term] * n)


@SETTINGS
@given(expressions)
def test_random_expressions_end_cleanly(text):
    assert_clean(text)


@settings(SETTINGS, max_examples=120)
@given(deep())
def test_random_depth_ends_cleanly(text):
    assert_clean(text)


@settings(SETTINGS, max_examples=60)
@given(chains())
def test_random_size_ends_cleanly(text):
    r = assert_clean(text)
    if len(text) > E.MAX_LENGTH:
        assert isinstance(r, ModelError) and "longer than" in str(r)


@settings(SETTINGS, max_examples=40)
@given(st.text(max_size=200))
def test_arbitrary_text_ends_cleanly(text):
    assert_clean(text)


# --------------------------------------------------------------------------- listed
@pytest.mark.parametrize("text,words", [
    ("-" * 5000 + "x", "more than 1000 tokens"),
    ("+".join(["x"] * 3000), "more than 1000 tokens"),
    ("sin(" * 180 + "x" + ")" * 180, "nested deeper than 32"),
    ("sin(" * 60 + "x" + ")" * 60, "nested deeper than 32"),
    ("sin(" * 9 + "x" + ")" * 9, "function calls nested deeper than 8"),
    ("((theta + x + y + m)**64)**64", "exponent 4096 is too large"),
    ("(10**64)**64", "constant larger in magnitude"),
    ("7" * 4000, "numeric literal of 4000 characters"),
    ("exp(exp(exp(100)))", "constant larger in magnitude"),
    ("x*exp(70)", "constant larger in magnitude"),
    ("spow(x, 10**20)", "exponent"),
    ("sqrt(-1)", "complex constant"),
    ("x + (-8)**(1/3)", "complex constant"),
    ("asin(2)*x", "complex constant"),
    ("\ufb01 + x", "NFKC"),
    ("1/(x - x)", "not finite"),
    ("(theta + x + y + m)**64", "expand to more than 10000 terms"),
    ("(x + sin(x) + cos(x) + tan(x) + exp(x) + y)**10*(m + theta + sqrt(m) + log(m))**10",
     "expand to more than 10000 terms"),                     # 3003 * 286 terms
])
def test_listed_hostile_expressions(text, words):
    r = assert_clean(text)
    assert isinstance(r, ModelError) and words in str(r), r


def test_limits_accept_what_they_declare():
    """Exactly at each limit the parser accepts; one past it, it refuses."""
    at_calls = "sin(" * E.MAX_CALL_DEPTH + "x" + ")" * E.MAX_CALL_DEPTH
    assert isinstance(assert_clean(at_calls), sp.Expr)
    assert isinstance(assert_clean("x**" + str(E.MAX_EXPONENT)), sp.Expr)
    assert isinstance(assert_clean("x**" + str(E.MAX_EXPONENT + 1)), ModelError)
    assert assert_clean("x*1e30") == x * sp.Integer(10) ** 30
    assert isinstance(assert_clean("x*1.000001e30"), ModelError)
    n_terms = (E.MAX_TOKENS + 1) // 2                         # a + a + ... with n terms: 2n - 1 tokens
    assert assert_clean("+".join(["x"] * n_terms)) == n_terms * x
    assert isinstance(assert_clean("+".join(["x"] * (n_terms + 1))), ModelError)
    assert assert_clean("(x + y)**64") == (x + y) ** 64                 # 65 terms
    assert assert_clean("(x + 1)**64*(x + 2)**64") == (x + 1) ** 64 * (x + 2) ** 64   # 129 terms in x
    depth_ok = "-(" * (E.MAX_DEPTH // 2 - 1) + "x" + ")" * (E.MAX_DEPTH // 2 - 1)
    assert assert_clean(depth_ok) == (x if (E.MAX_DEPTH // 2 - 1) % 2 == 0 else -x)
