"""numpy backend: a scalar module on plain ``math`` and a batched numpy module."""
from .numpy_config import NumpyConfig
from .render import default_config, render

__all__ = ["NumpyConfig", "default_config", "render"]
