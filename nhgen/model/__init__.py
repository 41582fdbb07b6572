"""Declarative models: parse and validate ``models/*.toml`` into SymPy objects.

The names below are imported lazily, so that a light loader in this package
(one that needs no SymPy) can be imported by the runtime without SymPy.
"""
_LAZY = {
    "Model": "load", "Parameter": "load", "Transform": "load", "Variable": "load", "available_models": "load",
    "load_model": "load", "read_toml": "load", "resolve_model_path": "load", "parse_expr": "expr",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(name)
