"""CasADi backend: a Python module building ``casadi.Function`` objects (SX graphs)."""
from .casadi_config import CasadiConfig
from .render import default_config, render
from .. import Backend

BACKEND = Backend("casadi", "casadi", default_config, render, order=1)

__all__ = ["CasadiConfig", "default_config", "render"]
