"""Declarative models: parse and validate ``models/*.toml`` into SymPy objects."""
from .load import (Model, Parameter, Transform, Variable, available_models, load_model,  # noqa: F401
                   read_toml, resolve_model_path)
from .expr import parse_expr  # noqa: F401
