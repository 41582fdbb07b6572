"""The ``nhgen`` command line.  Thin: every verb calls a library function.

Verbs and the modules that own them:

* ``check``     nhgen.analysis_cli       (accessibility rank, Brockett)
* ``derive``    nhgen.codegen.cli        (write generated/, ``--check`` for freshness)
* ``verify``    nhgen.codegen.cli        (every backend against SymPy, C on emulated ARMv4T)
* ``simulate``  nhgen.sim.usv_scenarios, nhgen.sim.robot_scenarios
* ``deploy``    nhgen.nxt.cli            (nxtOSEK apps)
* ``link``      nhgen.nxt.cli            (Bluetooth host tool)

Each owning module has ``register(subparsers)``; ``simulate`` scenarios
register into the ``simulate`` sub-parser via ``register_scenarios(subparsers)``.
A handler is stored as ``set_defaults(func=...)`` and returns the exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import NhgenError

VERB_MODULES = ["nhgen.analysis_cli", "nhgen.codegen.cli", "nhgen.nxt.cli"]
SCENARIO_MODULES = ["nhgen.sim.usv_scenarios", "nhgen.sim.robot_scenarios"]


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error convention: one line, exit code 2."""

    def error(self, message):  # pragma: no cover - exercised through the CLI tests
        prog = self.prog.removeprefix("nhgen").strip()
        self.exit(2, f"nhgen: error: {prog + ': ' if prog else ''}{message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nhgen", description="Symbolic model generation for nonholonomic vehicles.")
    parser.add_argument("--version", action="version", version="nhgen " + __import__("nhgen").__version__)
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    sub.required = True
    for name in VERB_MODULES:
        importlib.import_module(name).register(sub)
    sim = sub.add_parser("simulate", help="closed-loop simulations reproducing the thesis' experiments")
    sim_sub = sim.add_subparsers(dest="scenario", metavar="SCENARIO", parser_class=_Parser)
    sim_sub.required = True
    for name in SCENARIO_MODULES:
        importlib.import_module(name).register_scenarios(sim_sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except NhgenError as exc:
        print(f"nhgen: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("nhgen: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
