"""Tree walks done once per distinct subexpression (the derive-time fast path).

A derived law is a tree in which the same subexpressions recur many times (the chain rule of
the trajectory and estimator Jacobians): ``reference/limit_cycle_reference`` has 153,891 tree
nodes but only 809 distinct ones.  ``sympy.cse`` itself walks the distinct nodes only, but its
``"basic"`` preprocessing (``cse_opts.sub_pre`` and ``factor_terms``) walks the whole tree, and
``factor_terms`` calls ``as_content_primitive``, itself a full recursion, at every level of it;
so do ``free_symbols``, ``atoms`` and ``preorder_traversal``.

Here the same operations visit every distinct node once: :func:`basic_optimizations` (inside
:func:`memoised`) is SymPy's ``"basic"`` list with the same SymPy functions called on the same
arguments in the same order, each result kept in a table keyed by the (structurally compared)
node; :func:`atoms`, :func:`xreplace` and :func:`free_symbols` return what the SymPy methods of
those names return.  The CSE result is the one ``sympy.cse(optimizations="basic")`` gives
(``tests/test_derive_speed.py`` compares the two; ``bench/bench_derive.py`` compares the whole
CSE of every registered function).
"""
from __future__ import annotations

import contextlib

import sympy as sp
import sympy.core.sorting as _sorting
from sympy.core.exprtools import _keep_coeff, gcd_terms
from sympy.core.sorting import default_sort_key
from sympy.simplify import cse_opts

from ..spec.walk import atoms, free_symbols  # noqa: F401  (walks of distinct nodes)

#: the classes whose ``as_content_primitive`` recurses into their arguments
_CONTENT_CLASSES = (sp.Add, sp.Mul, sp.Pow)


@contextlib.contextmanager
def memoised():
    """Within the block, two pure SymPy helpers that recurse over the whole tree remember their
    results per node: ``as_content_primitive`` of :data:`_CONTENT_CLASSES` (called by
    ``factor_terms`` at every level) and ``sympy.core.sorting._node_count`` (the first key of
    ``ordered``, which ``cse`` and ``gcd_terms`` use to sort arguments).  The originals are
    restored on leaving, also on an exception.  Yields the optimisation list for ``sympy.cse``."""
    table: dict = {}
    saved = {cls: cls.__dict__["as_content_primitive"] for cls in _CONTENT_CLASSES}
    count = _sorting._node_count
    counts: dict = {}

    def wrap(orig):
        def as_content_primitive(self, radical=False, clear=True):
            key = (self, radical, clear)
            r = table.get(key)
            if r is None:
                r = table[key] = orig(self, radical=radical, clear=clear)
            return r
        return as_content_primitive

    def node_count(e):
        r = counts.get(e)
        if r is None:
            r = counts[e] = count(e)
        return r

    for cls, orig in saved.items():
        setattr(cls, "as_content_primitive", wrap(orig))
    _sorting._node_count = node_count
    try:
        yield basic_optimizations()
    finally:
        for cls, orig in saved.items():
            setattr(cls, "as_content_primitive", orig)
        _sorting._node_count = count


@contextlib.contextmanager
def ordered_terms():
    """Within the block, ``Expr.as_ordered_terms`` (the printers' sort of every sum, asked again
    by each backend for the same statements) remembers its result per sum and order; callers get
    a fresh list.  The original method is restored on leaving, also on an exception."""
    orig = sp.Expr.__dict__["as_ordered_terms"]
    table: dict = {}

    def as_ordered_terms(self, order=None, data=False):
        if data:
            return orig(self, order=order, data=data)
        key = (self, order)
        r = table.get(key)
        if r is None:
            r = table[key] = tuple(orig(self, order=order))
        return list(r)

    sp.Expr.as_ordered_terms = as_ordered_terms
    try:
        yield
    finally:
        sp.Expr.as_ordered_terms = orig


def xreplace(expr, rule: dict, memo: dict):
    """``expr.xreplace(rule)`` (SymPy's ``Basic._xreplace``), each distinct node rebuilt once."""
    return _xreplace(expr, rule, memo)[0]


def _xreplace(expr, rule: dict, memo: dict):
    """(result, whether a replacement occurred below), as ``Basic._xreplace``."""
    if expr in rule:
        return rule[expr], True
    r = memo.get(expr)
    if r is not None:
        return r
    r = (expr, False)
    if rule:
        args, changed = [], False
        for a in expr.args:
            if isinstance(a, sp.Basic):
                a, c = _xreplace(a, rule, memo)
                changed |= c
            args.append(a)
        if changed:
            r = (expr.func(*args), True)
    memo[expr] = r
    return r


def sub_pre(e, memo: dict | None = None):
    """``sympy.simplify.cse_opts.sub_pre``: ``y - x`` becomes ``-(x - y)`` where -1 can be
    extracted; the same steps on the distinct nodes (``memo``: each sum's
    ``could_extract_minus_sign`` and negation, shared by the expressions of one CSE)."""
    memo = {} if memo is None else memo

    def minus(a) -> bool:
        r = memo.get((a, "minus"))
        if r is None:
            r = memo[(a, "minus")] = a.could_extract_minus_sign()
        return r

    def neg(a):
        r = memo.get((a, "neg"))
        if r is None:
            r = memo[(a, "neg")] = -a
        return r

    adds = [a for a in atoms(e, sp.Add) if minus(a)]
    reps = {}
    ignore = set()
    for a in adds:
        na = neg(a)
        if na.is_Mul:  # e.g. MatExpr
            ignore.add(a)
            continue
        reps[a] = sp.Mul._from_args([sp.S.NegativeOne, na])
    e = xreplace(e, reps, {})
    if isinstance(e, sp.Basic):
        negs = {}
        for a in sorted(atoms(e, sp.Add), key=default_sort_key):
            if a in ignore:
                continue
            if a in reps:
                negs[a] = reps[a]
            elif minus(a):
                negs[a] = sp.Mul._from_args([sp.S.One, sp.S.NegativeOne, neg(a)])
        e = xreplace(e, negs, {})
    return e


def factor_terms(expr, memo: dict):
    """``sympy.factor_terms(expr)`` with its default flags (as ``cse`` calls it), each distinct
    node transformed once (``memo``: node -> result, shared by the expressions of one CSE)."""
    radical = clear = fraction = False
    sign = True

    def do(expr):
        if not isinstance(expr, sp.Basic) or expr.is_Atom:
            return expr
        r = memo.get(expr)
        if r is not None:
            return r
        if expr.is_Pow or expr.is_Function or not hasattr(expr, "args_cnc"):
            args = expr.args
            newargs = tuple([do(i) for i in args])
            rv = expr if newargs == args else expr.func(*newargs)
        elif isinstance(expr, (sp.Sum, sp.Integral)):
            rv = sp.factor_terms(expr)
        else:
            cont, p = expr.as_content_primitive(radical=radical, clear=clear)
            if p.is_Add:
                list_args = [do(a) for a in sp.Add.make_args(p)]
                # a common negative, which gcd_terms does not remove
                if not any(a.as_coeff_Mul()[0].extract_multiplicatively(-1) is None for a in list_args):
                    cont = -cont
                    list_args = [-a for a in list_args]
                # exp(-(x+2)), which gcd_terms would change to exp(-x-2)
                special = {}
                for i, a in enumerate(list_args):
                    b, e = a.as_base_exp()
                    if e.is_Mul and e != sp.Mul(*e.args):
                        list_args[i] = sp.Dummy()
                        special[list_args[i]] = a
                p = sp.Add._from_args(list_args)
                p = gcd_terms(p, isprimitive=True, clear=clear, fraction=fraction).xreplace(special)
            elif p.args:
                p = p.func(*[do(a) for a in p.args])
            rv = _keep_coeff(cont, p, clear=clear, sign=sign)
        memo[expr] = rv
        return rv

    return do(sp.sympify(expr))


def basic_optimizations() -> list:
    """``sympy.cse``'s ``"basic"`` list, ``[(sub_pre, sub_post), (factor_terms, None)]``, with
    the preprocessors above (one ``factor_terms`` table for all expressions of the call)."""
    signs: dict = {}
    memo: dict = {}
    return [(lambda e: sub_pre(e, signs), cse_opts.sub_post), (lambda e: factor_terms(e, memo), None)]
