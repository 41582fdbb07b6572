"""Render the scalar and batched numpy modules of a bundle."""
from __future__ import annotations

import sympy as sp

from ...expr import FlatFunction, spec_guards
from ...render import header_lines, jinja_env
from ....spec.ir import Bundle
from .numpy_code_printer import BatchPrinter, ScalarPrinter
from .numpy_config import NumpyConfig


def py_tuple(items) -> str:
    items = list(items)
    return "(" + items[0] + ",)" if len(items) == 1 else "(" + ", ".join(items) + ")"


def default_config() -> NumpyConfig:
    return NumpyConfig()


def _arg_names(f: FlatFunction) -> list[str]:
    return [a.name for a in f.inputs]


def _scalar_body(f: FlatFunction, cfg: NumpyConfig) -> dict:
    pr = ScalarPrinter(f.names)
    lit = pr._lit
    unpack = []
    for a in f.inputs:
        names = [f.names[s] for s in a.symbols]
        if len(names) == 1:
            unpack.append(f"{names[0]}, = {a.name}")
        elif names:
            unpack.append(f"{', '.join(names)} = {a.name}")
    insyms = [f.names[s] for s in f.spec.input_symbols]
    body = []
    for s in f.statements:
        if s.is_guard:
            d, eps = s.expr.args
            t = pr._print(s.target)
            e = pr._print(eps)
            body.append(f"{t} = {pr._print(d)}")
            body.append(f"if not (abs({t}) >= {e}):  # guard: |d| < eps")
            body.append(f"    {t} = {e} if {t} >= 0.0 else -{e}")
            body.append(f"    status = {1}")
        else:
            body.append(f"{pr._print(s.target)} = {pr._print(s.expr)}")
    outs = []
    for j, o in enumerate(f.outputs):
        for k, e in enumerate(o.exprs):
            outs.append((f"_o{j}_{k}", pr._print(e)))
    fallback = "(" + ", ".join(py_tuple(lit(v) for v in o.fallback) for o in f.outputs) + ", 2)"
    ret = ", ".join(py_tuple(f"_o{j}_{k}" for k in range(len(o.exprs))) for j, o in enumerate(f.outputs))
    return dict(
        unpack=unpack,
        in_check=" + ".join(f"0.0*{n}" for n in insyms) or "0.0",
        body=body,
        outs=outs,
        out_check=" + ".join(f"0.0*{n}" for n, _ in outs) or "0.0",
        fallback=fallback,
        ret=ret,
    )


def _batch_body(f: FlatFunction, cfg: NumpyConfig) -> dict:
    pr = BatchPrinter(f.names)
    lit = pr._lit
    conv, unpack = [], []
    for i, a in enumerate(f.inputs):
        conv.append((f"_a{i}", a.name, len(a.symbols)))
        # components first and contiguous: every operation then runs on unit-stride arrays
        unpack.append(f"_c{i} = numpy.ascontiguousarray(numpy.moveaxis(_a{i}, -1, 0))")
        for k, s in enumerate(a.symbols):
            unpack.append(f"{f.names[s]} = _c{i}[{k}]")
    body = []
    for s in f.statements:
        if s.is_guard:
            d, eps = s.expr.args
            t = pr._print(s.target)
            e = pr._print(eps)
            body.append(f"{t} = {pr._print(d)}")
            body.append(f"_m = ~(numpy.abs({t}) >= {e})  # guard: |d| < eps")
            body.append(f"{t} = numpy.where(_m, numpy.where({t} >= 0.0, {e}, -{e}), {t})")
            body.append("status |= _m")
        else:
            body.append(f"{pr._print(s.target)} = {pr._print(s.expr)}")
    outs = []
    for j, o in enumerate(f.outputs):
        outs.append(dict(
            var=f"_o{j}", n=len(o.exprs), exprs=[pr._print(e) for e in o.exprs],
            fallback="[" + ", ".join(lit(v) for v in o.fallback) + "]",
        ))
    return dict(conv=conv, unpack=unpack, body=body, outs=outs)


def _function_context(f: FlatFunction) -> dict:
    return dict(
        name=f.name,
        doc=" ".join(f.spec.doc.split()),
        args=_arg_names(f),
        inputs=[(a.name, [s.name for s in a.symbols], a.doc) for a in f.inputs],
        outputs=[(o.spec.name, list(o.spec.names) or [f"{o.spec.name}[{k}]" for k in range(len(o.exprs))],
                  o.spec.doc, list(o.fallback)) for o in f.outputs],
        guards=[(sp.sstr(g.args[0], full_prec=False), sp.sstr(g.args[1], full_prec=False)) for g in spec_guards(f.spec)],
        ops=f.op_count(),
    )


def render(bundle: Bundle, flats: list[FlatFunction], cfg: NumpyConfig, manifest: dict) -> dict[str, str]:
    env = jinja_env()
    files = {}
    base = f"{bundle.model}/numpy/{bundle.name}"
    funcs = [dict(_function_context(f), scalar=_scalar_body(f, cfg), batch=_batch_body(f, cfg)) for f in flats]
    common = dict(bundle=bundle, functions=funcs, names=[f.name for f in flats], manifest=manifest)
    if cfg.scalar:
        files[base + ".py"] = env.get_template("numpy/scalar.py.jinja").render(
            header=header_lines(bundle, flats, "Scalar Python (math) module"), **common)
    if cfg.batch:
        files[base + "_batch.py"] = env.get_template("numpy/batch.py.jinja").render(
            header=header_lines(bundle, flats, "Batched numpy module"), **common)
    return files
