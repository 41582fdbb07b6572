"""Earlier import path of the Chapter 2 scenarios: :mod:`nhgen.sim.scenarios.robot`."""
from .scenarios.robot import *  # noqa: F401,F403
from .scenarios.robot import (apply_options, register_scenarios, run_avoid, run_coordinate,  # noqa: F401
                              run_track)
