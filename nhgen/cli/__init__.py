"""The ``nhgen`` command line.  Thin: every verb calls a library function.

Verbs and the modules that own them:

* ``init``      nhgen.cli.init           (scaffold a project)
* ``check``     nhgen.analysis_cli       (accessibility rank, Brockett)
* ``derive``    nhgen.cli.derive         (write generated/, ``--check`` for freshness, ``--out DIR``)
* ``verify``    nhgen.cli.derive         (every backend against SymPy, C on emulated ARMv4T)
* ``simulate``  the scenario modules in ``SCENARIO_MODULES``; ``nhgen simulate FILE.toml``
  runs a scenario file (nhgen.sim.generic)
* ``deploy``    nhgen.nxt.cli            (nxtOSEK apps)
* ``link``      nhgen.nxt.cli            (Bluetooth host tool)

``--project DIR`` (before the verb) selects the project; see nhgen.project.

Each owning module has ``register(subparsers)``; ``simulate`` scenarios
register into the ``simulate`` sub-parser via ``register_scenarios(subparsers)``.
A handler is stored as ``set_defaults(func=...)`` and returns the exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import NhgenError

VERB_MODULES = ["nhgen.cli.init", "nhgen.analysis_cli", "nhgen.cli.derive", "nhgen.nxt.cli", "nhgen.vision.cli"]
SCENARIO_MODULES = ["nhgen.sim.usv_scenarios", "nhgen.sim.robot_scenarios", "nhgen.mpc.cli"]


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error convention: one line, exit code 2."""

    def error(self, message):  # pragma: no cover - exercised through the CLI tests
        prog = self.prog.removeprefix("nhgen").strip()
        self.exit(2, f"nhgen: error: {prog + ': ' if prog else ''}{message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nhgen", description="Symbolic model generation for nonholonomic vehicles.")
    parser.add_argument("--version", action="version", version="nhgen " + __import__("nhgen").__version__)
    parser.add_argument("--project", metavar="DIR", default=None,
                        help="the project folder (holds nhgen.toml); default: $NHGEN_PROJECT, else the first "
                             "folder with an nhgen.toml from the working directory up")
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
    from .. import project
    project.use(args.project)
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
