"""Earlier import path of the shared loop and output helpers: :mod:`nhgen.sim.loop`, :mod:`nhgen.sim.output`."""
from .loop import (MAX_MEMORY, MAX_STEPS, Progress, SimResult, VelocityEstimator, check_steps, format_state,  # noqa: F401
                   not_reached, reach_time, rms, run_zoh, wrap_angle)
from .output import (add_output_arguments, check_output_paths, exit_code, jsonable, new_figure,  # noqa: F401
                     positive_float, save_figure, write_json_result)
