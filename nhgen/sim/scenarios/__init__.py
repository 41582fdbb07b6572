"""The thesis scenarios of ``nhgen simulate``: :mod:`.usv` (usv-setpoint, usv-track) and
:mod:`.robot` (robot-track, robot-coordinate, robot-avoid)."""


def register_scenarios(subparsers) -> None:
    """Register every thesis scenario into the ``simulate`` sub-parser."""
    from . import robot, usv
    usv.register_scenarios(subparsers)
    robot.register_scenarios(subparsers)
