"""Earlier import path of the robot simulation: :mod:`nhgen.sim.plants.robot`,
:mod:`nhgen.sim.controllers.reference` and :mod:`nhgen.sim.controllers.laws`."""
from .controllers.laws import LAW_SOURCE, STATUS_NONFINITE, LawFunction, law, law_functions  # noqa: F401
from .controllers.reference import Cycle, Ramp, ReferenceGenerator, Target, ramp_values  # noqa: F401
from .loop import SimResult, format_state, run_zoh, wrap_angle  # noqa: F401
from .plants.robot import RobotConfig, RobotRun, nominal_geometry, simulate_robot  # noqa: F401
