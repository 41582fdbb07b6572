"""Earlier import path of obstacle avoidance: :mod:`nhgen.sim.controllers.avoidance`."""
from .controllers.avoidance import *  # noqa: F401,F403
from .controllers.avoidance import AvoidanceSupervisor, Obstacle, assign_slots, gain_integral, segment_entry  # noqa: F401
