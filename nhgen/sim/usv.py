"""Earlier import path of the USV plant: :mod:`nhgen.sim.plants.usv`."""
from .plants.usv import *  # noqa: F401,F403
from .plants.usv import __all__  # noqa: F401
