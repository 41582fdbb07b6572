"""Earlier import path of the Chapter 3 scenarios: :mod:`nhgen.sim.scenarios.usv`."""
from .scenarios.usv import *  # noqa: F401,F403
from .scenarios.usv import __all__  # noqa: F401
