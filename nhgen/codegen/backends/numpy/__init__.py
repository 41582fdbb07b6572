"""numpy backend: a scalar module on plain ``math`` and a batched numpy module."""
from .numpy_config import NumpyConfig
from .render import default_config, render
from .. import Backend

BACKEND = Backend("numpy", "numpy", default_config, render, order=0)

__all__ = ["BACKEND", "NumpyConfig", "default_config", "render"]
