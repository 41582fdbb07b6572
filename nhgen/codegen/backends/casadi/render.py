"""Render the CasADi module of a bundle."""
from __future__ import annotations

from ...expr import FlatFunction
from ...render import header_lines, jinja_env
from ....spec.ir import Bundle
from ..numpy.render import _function_context
from .casadi_code_printer import CasadiPrinter
from .casadi_config import CasadiConfig


def default_config() -> CasadiConfig:
    return CasadiConfig()


def _body(f: FlatFunction) -> dict:
    pr = CasadiPrinter(f.names)
    syms, unpack = [], []
    for i, a in enumerate(f.inputs):
        syms.append((f"_a{i}", a.name, len(a.symbols)))
        for k, s in enumerate(a.symbols):
            unpack.append(f"{f.names[s]} = _a{i}[{k}]")
    body = []
    for s in f.statements:
        t = pr._print(s.target)
        if s.is_guard:
            d, eps = s.expr.args
            e = pr._print(eps)
            body.append(f"{t} = {pr._print(d)}")
            body.append(f"_c = ca.fabs({t}) >= {e}  # guard: |d| >= eps")
            body.append(f"{t} = ca.if_else(_c, {t}, ca.if_else({t} >= 0.0, {e}, -{e}))")
            body.append("_singular = ca.logic_or(_singular, ca.logic_not(_c))")
        else:
            body.append(f"{t} = {pr._print(s.expr)}")
    outs = []
    for j, o in enumerate(f.outputs):
        outs.append(dict(var=f"_o{j}", name=o.spec.name, exprs=[pr._print(e) for e in o.exprs],
                         fallback="[" + ", ".join(pr._lit(v) for v in o.fallback) + "]"))
    return dict(syms=syms, unpack=unpack, body=body, outs=outs)


def render(bundle: Bundle, flats: list[FlatFunction], cfg: CasadiConfig, manifest: dict) -> dict[str, str]:
    env = jinja_env()
    funcs = [dict(_function_context(f), ca=_body(f)) for f in flats]
    text = env.get_template("casadi/module.py.jinja").render(
        header=header_lines(bundle, flats, "CasADi module"), bundle=bundle, functions=funcs,
        names=[f.name for f in flats], symbol_type=cfg.symbol_type, manifest=manifest)
    return {f"{bundle.model}/casadi/{bundle.name}.py": text}
