"""Walks of an expression that visit each distinct subexpression once.

A derived law is a tree in which the same subexpressions recur many times (the chain rule):
``reference/limit_cycle_reference`` has 153,891 tree nodes but 809 distinct ones.  SymPy's
``free_symbols`` and ``atoms`` walk the tree; these return the same sets walking the distinct
nodes only.
"""
from __future__ import annotations

import sympy as sp


def _own_free_symbols(cls) -> bool:
    """Whether instances of ``cls`` define ``free_symbols`` other than as the union over args."""
    for k in cls.__mro__:
        if "free_symbols" in k.__dict__:
            return k is not sp.Basic
    return True


def free_symbols(*exprs) -> set:
    """The union of ``e.free_symbols`` over ``exprs``, each distinct node visited once (nodes
    with their own rule, such as symbols or bound variables, are asked directly)."""
    memo: dict = {}
    own: dict = {}

    def fs(e):
        r = memo.get(e)
        if r is None:
            cls = type(e)
            if cls not in own:
                own[cls] = _own_free_symbols(cls)
            r = e.free_symbols if own[cls] else set().union(*[fs(a) for a in e.args])
            memo[e] = r
        return r

    return set().union(*[fs(sp.sympify(e)) for e in exprs])


def atoms(expr, cls) -> set:
    """``expr.atoms(cls)``: the distinct subexpressions of type ``cls``, each node visited once."""
    seen: set = set()
    found: set = set()
    stack = [expr]
    while stack:
        e = stack.pop()
        if e in seen:
            continue
        seen.add(e)
        if isinstance(e, cls):
            found.add(e)
        if isinstance(e, sp.Basic):
            stack.extend(e.args)
    return found
