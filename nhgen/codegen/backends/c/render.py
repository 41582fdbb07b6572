"""Render one header and one source per bundle, the shared nh_math.h, and the float32 mirror."""
from __future__ import annotations

import re
import textwrap

from ...expr import FlatFunction, identifier, sincos_pair
from ...render import header_lines, jinja_env
from ....spec.ir import Bundle
from ..numpy.render import _function_context
from .c_code_printer import MirrorPrinter, NhCPrinter
from . import pow_tables
from .c_config import CConfig

COMMON_DIR = "c_common"


def default_config() -> CConfig:
    return CConfig()


def c_ident(name: str) -> str:
    return re.sub(r"[^0-9A-Za-z_]", "_", name)


def c_names(bundle: Bundle, cfg: CConfig | None = None) -> dict:
    """Names of the C entities of a bundle (also used by the harness and the bench)."""
    cfg = cfg or CConfig()
    m, b = c_ident(bundle.model), c_ident(bundle.name)
    return dict(
        params_t=f"{cfg.prefix}_{m}_{b}_params_t",
        guard=f"NH_{m.upper()}_{b.upper()}_H",
        functions={f.name: f"{cfg.prefix}_{m}_{c_ident(f.name)}" for f in bundle.functions},
        hybrid_step=f"{cfg.prefix}_{m}_{b}_hybrid_step",
    )


def param_fields(bundle: Bundle) -> dict:
    """Parameter symbol -> struct field, over every parameter argument of the bundle (in order)."""
    fields: dict = {}
    used: set[str] = set()
    for f in bundle.functions:
        for a in f.inputs:
            if not a.is_parameters:
                continue
            for s in a.symbols:
                if s in fields:
                    continue
                base = identifier(s.name)
                name, k = base, 1
                while name in used:
                    name, k = f"{base}_{k}", k + 1
                used.add(name)
                fields[s] = name
    return fields


def out_name(f: FlatFunction, o) -> str:
    """C name of an output array: the output's name, suffixed if an input argument has it."""
    clash = {a.name for a in f.inputs} | set(f.names.values())
    return o.spec.name + "_out" if o.spec.name in clash else o.spec.name


def _wrap_and(items: list[str], indent: str) -> str:
    text = " & ".join(items)
    return "\n".join(textwrap.wrap(text, 96, subsequent_indent=indent, break_long_words=False,
                                   break_on_hyphens=False))


def _c_function(f: FlatFunction, bundle: Bundle, cfg: CConfig, fields: dict, names: dict) -> dict:
    pr = NhCPrinter(f.names)
    params = []
    locals_ = []
    for a in f.inputs:
        if a.is_parameters:
            params.append(f"const {names['params_t']} *{a.name}")
            for s in a.symbols:
                locals_.append(f"const float {f.names[s]} = {a.name}->{fields[s]};")
        else:
            params.append(f"const float {a.name}[{len(a.symbols)}]")
            for k, s in enumerate(a.symbols):
                locals_.append(f"const float {f.names[s]} = {a.name}[{k}];")
    for o in f.outputs:
        params.append(f"float {out_name(f, o)}[{len(o.exprs)}]")
    body = []
    st = f.statements
    for k, s in enumerate(st):
        t = pr._print(s.target)
        if k > 0 and sincos_pair(st, k - 1):
            continue
        if sincos_pair(st, k):
            c = pr._print(st[k + 1].target)
            body.append(f"float {t}, {c};")
            body.append(f"nh_sincosf({pr._print(s.expr.args[0])}, &{t}, &{c});")
        elif s.is_guard:
            d, eps = s.expr.args
            body.append(f"const float {t} = nh_guardf({pr._print(d)}, {pr._print(eps)}, &status);")
        else:
            body.append(f"const float {t} = {pr._print(s.expr)};")
    outs, checks, fallback = [], [], []
    for o in f.outputs:
        for k, e in enumerate(o.exprs):
            on = out_name(f, o)
            outs.append(f"{on}[{k}] = {pr._print(e)};")
            checks.append(f"nh_isfinitef({on}[{k}])")
            fallback.append(f"{on}[{k}] = {pr._lit(o.fallback[k])};")
    in_checks = [f"nh_isfinitef({f.names[s]})" for s in f.spec.input_symbols]
    # the host row loop of <bundle>_batch.c: one pointer and one row step per input,
    # dense output rows (see templates/c/batch.c.jinja)
    bsig, bcall = [], []
    for a in f.inputs:
        t = names["params_t"] if a.is_parameters else "float"
        bsig += [f"const {t} *{a.name}", f"ptrdiff_t {a.name}_step"]
        bcall.append(f"{a.name} + nh_i * {a.name}_step")
    # the same loop over double rows with any row and column strides (numpy views, no copy):
    # each row is rounded to float (as numpy's astype) into locals, then the same function
    dsig, ddecl, dload, dcall = [], [], [], []
    for a in f.inputs:
        dsig += [f"const double *{a.name}", f"ptrdiff_t {a.name}_rs", f"ptrdiff_t {a.name}_cs"]
        loc = f"nh_x_{a.name}"
        if a.is_parameters:
            ddecl.append(f"{names['params_t']} {loc};")
            dload += [f"{loc}.{fields[sym]} = (float){a.name}[nh_i * {a.name}_rs + {k} * {a.name}_cs];"
                      for k, sym in enumerate(a.symbols)]
            dcall.append(f"&{loc}")
        else:
            ddecl.append(f"float {loc}[{len(a.symbols)}];")
            dload += [f"{loc}[{k}] = (float){a.name}[nh_i * {a.name}_rs + {k} * {a.name}_cs];"
                      for k in range(len(a.symbols))]
            dcall.append(loc)
    for o in f.outputs:
        bsig.append(f"float *{out_name(f, o)}")
        bcall.append(f"{out_name(f, o)} + nh_i * {len(o.exprs)}")
        dsig.append(f"float *{out_name(f, o)}")
        dcall.append(f"{out_name(f, o)} + nh_i * {len(o.exprs)}")
    return dict(
        batch64_signature=",\n    ".join(dsig), batch64_locals=ddecl, batch64_loads=dload,
        batch64_call=",\n            ".join(dcall),
        batch_signature=",\n    ".join(bsig),
        batch_call=",\n            ".join(bcall),
        cname=names["functions"][f.name],
        signature=",\n    ".join(params),
        locals=locals_, body=body, outs=outs,
        finite=_wrap_and(in_checks + checks, " " * 12),
        fallback=fallback,
    )


def _mirror_function(f: FlatFunction) -> dict:
    pr = MirrorPrinter(f.names)
    conv, unpack = [], []
    for i, a in enumerate(f.inputs):
        conv.append((f"_a{i}", a.name, len(a.symbols)))
        for k, s in enumerate(a.symbols):
            unpack.append(f"{f.names[s]} = _a{i}[..., {k}]")
    body = []
    st = f.statements
    for k, s in enumerate(st):
        t = pr._print(s.target)
        if k > 0 and sincos_pair(st, k - 1):
            continue
        if sincos_pair(st, k):
            body.append(f"{t}, {pr._print(st[k + 1].target)} = nh_sincosf({pr._print(s.expr.args[0])})")
        elif s.is_guard:
            d, eps = s.expr.args
            body.append(f"{t}, _m = nh_guardf({pr._print(d)}, {pr._print(eps)})")
            body.append("status = numpy.where(_m, STATUS_SINGULAR, status)")
        else:
            body.append(f"{t} = {pr._print(s.expr)}")
    outs = []
    for j, o in enumerate(f.outputs):
        outs.append(dict(var=f"_o{j}", n=len(o.exprs), exprs=[pr._print(e) for e in o.exprs],
                         fallback="[" + ", ".join(repr(float(v)) for v in o.fallback) + "]"))
    return dict(conv=conv, unpack=unpack, body=body, outs=outs)


def render(bundle: Bundle, flats: list[FlatFunction], cfg: CConfig, manifest: dict) -> dict[str, str]:
    env = jinja_env()
    names = c_names(bundle, cfg)
    fields = param_fields(bundle)
    funcs = []
    for f in flats:
        ctx = _function_context(f)
        ctx["c"] = _c_function(f, bundle, cfg, fields, names)
        ctx["mirror"] = _mirror_function(f)
        funcs.append(ctx)
    from .c_code_printer import float32_literal
    params = bundle.parameters
    nominal = dict(zip(params.symbols, params.nominal)) if params is not None and params.nominal else {}
    defaults = [(s, fld, float32_literal(nominal[s]) if s in nominal else "0.0F") for s, fld in fields.items()]
    common = dict(bundle=bundle, functions=funcs, names=names, fields=list(fields.items()), defaults=defaults,
                  manifest=manifest, header=header_lines(bundle, flats, "C (float, ARMv4T-safe) code"))
    base = f"{bundle.model}/c/{bundle.name}"
    files = {
        base + ".h": env.get_template("c/bundle.h.jinja").render(**common),
        base + ".c": env.get_template("c/bundle.c.jinja").render(**common),
        base + "_batch.c": env.get_template("c/batch.c.jinja").render(
            **{**common, "header": header_lines(bundle, flats, "Host batch C (a row loop over the C functions)")}),
    }
    if cfg.mirror:
        common["header"] = header_lines(bundle, flats, "float32 numpy mirror of the C code,")
        common["math_mirror"] = env.get_template("c/nh_math_f32.py.jinja").render(pow=pow_context(), sc=sincos_context())
        files[base + "_f32.py"] = env.get_template("c/mirror.py.jinja").render(**common)
    return files


def model_files(model: str, bundles: list[str]) -> dict[str, str]:
    """One header and one source per model: ``<model>/c/<model>.h`` includes every bundle
    header, ``<model>/c/<model>.c`` is a unity source that includes every bundle ``.c``
    (so a user compiles one file per model; the per-bundle files stay for selective builds).
    Helpers live in ``nh_math.h`` (include-guarded ``static inline``) and every function is
    ``nh_<model>_<fn>``, so one translation unit has no duplicate definitions."""
    env = jinja_env()
    bundles = sorted(bundles)
    if model in bundles:
        raise ValueError(f"model {model}: a bundle named like the model would collide with {model}.h/.c")
    header = [
        f"C (float, ARMv4T-safe) code generated by nhgen for model '{model}', all bundles:",
        "    " + ", ".join(bundles) + ".",
        f"Do not edit: regenerate with `nhgen derive {model}`.",
        f"Build: compile {model}.c alone with -I generated/{model}/c -I generated/{COMMON_DIR} "
        "-ffp-contract=off",
        "(or the per-bundle sources instead, never both into one program).",
    ]
    ctx = dict(model=model, bundles=bundles, header=header, guard=f"NH_{c_ident(model).upper()}_MODEL_H")
    return {
        f"{model}/c/{model}.h": env.get_template("c/model.h.jinja").render(**ctx),
        f"{model}/c/{model}.c": env.get_template("c/model.c.jinja").render(**ctx),
    }


def common_files() -> dict[str, str]:
    env = jinja_env()
    header = [
        "Shared elementary functions generated by nhgen for every C bundle.",
        "Do not edit: regenerate with `nhgen derive --all`.",
    ]
    return {f"{COMMON_DIR}/nh_math.h": env.get_template("c/nh_math.h.jinja").render(header=header, pow=pow_context(),
                                                                                sc=sincos_context())}


def math_mirror_module() -> dict:
    """The float32 mirror of nh_math.h as a namespace (what every ``<bundle>_f32.py`` embeds):
    for tests and the accuracy bench, without a bundle."""
    import numpy

    text = jinja_env().get_template("c/nh_math_f32.py.jinja").render(pow=pow_context(), sc=sincos_context())
    ns: dict = {"numpy": numpy}
    exec(compile(text, "nh_math_f32", "exec"), ns)
    return ns


def sincos_context() -> dict:
    """The integer sincos's constants (``pow_tables.sincos_tables``)."""
    return dict(pow_tables.sincos_tables(), sin_degree=pow_tables.SIN_DEGREE, cos_degree=pow_tables.COS_DEGREE)


def pow_context() -> dict:
    """The integer pow's tables (``pow_tables``), as C rows and as Python lists."""
    t = pow_tables.tables()

    def rows(vals, suffix):
        items = [f"{v}{suffix}," for v in vals]
        return [" ".join(items[i:i + 4]) for i in range(0, len(items), 4)]

    return dict(off=t["off"], log_degree=pow_tables.LOG_DEGREE, exp_degree=pow_tables.EXP_DEGREE,
                invc=rows(t["invc"], "u"), logc=rows(t["logc"], ""), exp2t=rows(t["exp2t"], "u"),
                logp=t["logp"], expp=t["expp"], tables=t)
