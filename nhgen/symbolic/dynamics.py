"""Dynamics in state-space form, and time budgets for the symbolic steps.

A model's equations ``xdot = rhs(x, u)`` are split into the control-affine
form ``xdot = f(x) + sum_i g_i(x) u_i`` when the right-hand side is affine in
the inputs (checked symbolically: the second derivatives in ``u`` vanish).

Symbolic steps that can blow up on short input (``sp.simplify`` of 60 nested
``sin``, a Groebner basis of a large system) run under a time budget:

* :func:`time_budget` sets a hard deadline for a whole job (``nhgen check
  --timeout``); when it passes, :class:`BudgetExceeded` is raised naming the
  step that was running (see :func:`step`).
* :func:`bounded_simplify` gives each simplification a short soft budget; when
  it passes, the expression is kept as it is (it is still exact, only longer).

The deadlines are enforced with ``SIGALRM`` in the main thread (SymPy is pure
Python, so the alarm interrupts it), and by cooperative checks at every
:func:`step` elsewhere.
"""
from __future__ import annotations

import contextlib
import itertools
import signal
import threading
import time
from dataclasses import dataclass

import sympy as sp

from ..errors import ModelError, NhgenError

#: Soft budget of one simplification, in seconds.
SIMPLIFY_SECONDS = 2.0


class BudgetExceeded(NhgenError):
    """A symbolic job ran past its declared time budget; names the step."""


class _Expired(BaseException):
    """Raised by the alarm; a BaseException so that no ``except Exception`` in SymPy swallows it."""

    def __init__(self, token):
        super().__init__(token)
        self.token = token


@dataclass
class _Deadline:
    token: int
    at: float
    hard: bool
    label: str = ""
    step: str = "start"
    seconds: float = 0.0
    done: bool = False


_stack: list[_Deadline] = []
_tokens = itertools.count(1)
_saved_handler = None


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")


def _handler(signum, frame):  # noqa: ARG001 - signal signature
    now = time.monotonic()
    due = [d for d in _stack if d.at <= now and not d.done]
    if not due:
        _arm()
        return
    first = min(due, key=lambda d: d.at)
    # Re-arm shortly: should anything swallow the exception, it is raised again.
    signal.setitimer(signal.ITIMER_REAL, 0.2)
    raise _Expired(first.token)


def _arm():
    if not _main_thread():
        return
    if not _stack:
        signal.setitimer(signal.ITIMER_REAL, 0)
        return
    live = [d.at for d in _stack if not d.done]
    if not live:
        signal.setitimer(signal.ITIMER_REAL, 0)
        return
    delay = max(min(live) - time.monotonic(), 1e-3)
    signal.setitimer(signal.ITIMER_REAL, delay)


@contextlib.contextmanager
def _deadline(seconds: float, hard: bool, label: str = ""):
    global _saved_handler
    d = _Deadline(next(_tokens), time.monotonic() + seconds, hard, label, "start", seconds)
    use_signal = _main_thread()
    if use_signal and not _stack:
        _saved_handler = signal.signal(signal.SIGALRM, _handler)
    _stack.append(d)
    if use_signal:
        _arm()
    try:
        yield d
    finally:
        d.done = True
        _stack.remove(d)
        if use_signal:
            if _stack:
                _arm()
            else:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, _saved_handler or signal.SIG_DFL)


def _timeout_error(d: _Deadline) -> BudgetExceeded:
    return BudgetExceeded(f"{d.label}: timed out after {d.seconds:g} s in step '{d.step}' "
                          "(raise --timeout, or lower --depth)")


@contextlib.contextmanager
def time_budget(seconds: float | None, label: str):
    """Hard deadline for a whole job; :class:`BudgetExceeded` names the running step."""
    if seconds is None:
        yield None
        return
    with _deadline(seconds, True, label) as d:
        try:
            yield d
        except _Expired as exc:
            if exc.token == d.token:
                raise _timeout_error(d) from None
            raise


def _hard():
    return next((d for d in reversed(_stack) if d.hard), None)


def step(name: str) -> None:
    """Name the step now running (for the timeout message) and check the deadline cooperatively."""
    for d in _stack:
        if d.hard:
            d.step = name
            if time.monotonic() > d.at:
                raise _timeout_error(d)


def remaining() -> float | None:
    d = _hard()
    return None if d is None else d.at - time.monotonic()


def bounded(fn, fallback, seconds: float = SIMPLIFY_SECONDS):
    """``fn()`` under a soft budget; ``fallback()`` if it runs out.  A hard deadline still propagates."""
    if not _main_thread():
        return fn()
    with _deadline(seconds, False) as d:
        try:
            return fn()
        except _Expired as exc:
            d.done = True
            if exc.token != d.token:
                raise
    return fallback()


def bounded_simplify(expr, seconds: float = SIMPLIFY_SECONDS):
    """``sp.simplify`` with a soft budget: the unsimplified (exact) expression if it runs out."""
    expr = sp.sympify(expr)
    if expr.is_Atom or expr.is_number and expr.is_Rational:
        return expr
    return bounded(lambda: sp.simplify(expr), lambda: expr, seconds)


def is_zero(expr) -> bool | None:
    """Exact zero test: True, False, or None when it could not be decided in the budget."""
    expr = sp.sympify(expr)
    if expr == 0:
        return True
    s = bounded_simplify(expr)
    if s == 0:
        return True
    z = s.is_zero
    if z is not None:
        return z
    return None


@dataclass(frozen=True)
class ControlAffineSystem:
    """``xdot = drift + sum_i fields[i] * inputs[i]`` over ``states``."""

    name: str
    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    drift: sp.Matrix
    fields: tuple[sp.Matrix, ...]

    @property
    def dimension(self) -> int:
        return len(self.states)

    def rhs(self) -> sp.Matrix:
        out = self.drift
        for g, u in zip(self.fields, self.inputs):
            out = out + g * u
        return out


def control_affine(name, rhs: sp.Matrix, states, inputs, file=None, keys=None) -> ControlAffineSystem:
    """Split ``rhs(x, u)`` into drift and input fields; error if not affine in ``u``.

    With ``file`` and ``keys`` (one per row, e.g. ``equations.vx``) the error names
    the file and the key of the offending equation.
    """
    rhs = sp.Matrix(rhs)
    inputs = tuple(inputs)
    fields = []
    for u in inputs:
        g = rhs.diff(u)
        for v in inputs:
            for row, e in enumerate(g.diff(v)):
                if is_zero(e) is not True:
                    msg = (f"the dynamics are not affine in the input {u} "
                           f"(d2/d{u}d{v} = {sp.sstr(bounded_simplify(e))}; no form xdot = f(x) + g(x) u)")
                    if file is not None:
                        key = keys[row] if keys else None
                        raise ModelError(file, key, msg)
                    raise NhgenError(f"{name}: {msg}")
        fields.append(g.applyfunc(bounded_simplify))
    drift = rhs.subs({u: 0 for u in inputs}).applyfunc(bounded_simplify)
    return ControlAffineSystem(name, tuple(states), inputs, drift, tuple(fields))


def model_system(model) -> ControlAffineSystem:
    """The model's own equations (3.1)-(3.6) or (2.2) in control-affine form."""
    keys = [f"equations.{s.name}" for s in model.states]
    return control_affine(model.name, model.rhs, tuple(model.x), tuple(model.u), model.path, keys)
