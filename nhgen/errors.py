"""User-facing errors.

Every error a user can cause (bad model file, bad argument, unreachable
setpoint, ...) is raised as an :class:`NhgenError`.  The CLI prints it as one
line, ``nhgen: error: <message>``, and exits with code 2; no traceback.
"""
from __future__ import annotations


def one_line(text) -> str:
    """``text`` with every non-printable character (newline, escape, ...) shown as its escape,
    so that an error quoting a hostile key or value stays one line."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


class NhgenError(Exception):
    """An error caused by user input; printed as one line, exit code 2."""

    exit_code = 2


class ModelError(NhgenError):
    """A malformed model or controller file.  Always names the file and the key."""

    def __init__(self, file, key: str | None, message: str):
        self.file = str(file)
        self.key = key
        self.message = message
        where = f"{self.file}: {key}" if key else self.file
        super().__init__(one_line(f"{where}: {message}"))


class ArgumentError(NhgenError):
    """A bad command-line or API argument.  Names the argument."""

    def __init__(self, argument: str, message: str):
        self.argument = argument
        super().__init__(one_line(f"{argument}: {message}"))


class SimulationError(NhgenError):
    """A simulation that diverged or entered a singular set; says when and where."""
