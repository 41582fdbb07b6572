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
* ``run usv-cascade``  nhgen.nxt.cli     (the Chapter 5 cascade over the NXT link)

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

#: verb -> the module whose ``register(subparsers)`` defines it.  Only the module of the verb
#: being run is imported, so that e.g. ``nhgen simulate`` never loads SymPy through ``check``.
VERBS = {
    "init": "nhgen.cli.init",
    "check": "nhgen.analysis_cli",
    "derive": "nhgen.cli.derive",
    "verify": "nhgen.cli.derive",
    "deploy": "nhgen.nxt.cli",
    "link": "nhgen.nxt.cli",
    "run-usv-cascade": "nhgen.nxt.cli",   # `nhgen run usv-cascade` (see _run_cascade_form)
    "camera": "nhgen.vision.cli",
    "run": "nhgen.vision.cli",
    "study": "nhgen.study.cli",
}
#: scenario -> the module whose ``register_scenarios(subparsers)`` defines it.
SCENARIOS = {
    "scenario": "nhgen.sim.generic",
    "usv-setpoint": "nhgen.sim.scenarios.usv",
    "usv-track": "nhgen.sim.scenarios.usv",
    "robot-track": "nhgen.sim.scenarios.robot",
    "robot-coordinate": "nhgen.sim.scenarios.robot",
    "robot-avoid": "nhgen.sim.scenarios.robot",
    "usv-mpc": "nhgen.mpc.cli",
    "usv-mpc-compare": "nhgen.mpc.cli",
    "usv-cascade": "nhgen.cascade.cli",
    "robot-ekf": "nhgen.estimate.cli",
    "usv-ekf": "nhgen.estimate.cli",
}
VERB_MODULES = list(dict.fromkeys(VERBS.values()))
SCENARIO_MODULES = list(dict.fromkeys(SCENARIOS.values()))


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error convention: one line, exit code 2."""

    def error(self, message):  # pragma: no cover - exercised through the CLI tests
        prog = self.prog.removeprefix("nhgen").strip()
        self.exit(2, f"nhgen: error: {prog + ': ' if prog else ''}{message}\n")


def _chosen(argv: list[str] | None) -> tuple[str | None, str | None]:
    """(verb, scenario) named on the command line, if any (options before them skipped)."""
    if argv is None:
        return None, None
    words, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--project":
            skip = True
            continue
        if a.startswith("-"):
            continue
        words.append(a)
        if len(words) == 2:
            break
    verb = words[0] if words else None
    scen = words[1] if verb == "simulate" and len(words) > 1 else None
    return verb, scen


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="nhgen", description="Symbolic model generation for nonholonomic vehicles.")
    parser.add_argument("--version", action="version", version="nhgen " + __import__("nhgen").__version__)
    parser.add_argument("--project", metavar="DIR", default=None,
                        help="the project folder (holds nhgen.toml); default: $NHGEN_PROJECT, else the first "
                             "folder with an nhgen.toml from the working directory up")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    sub.required = True
    verb, scen = _chosen(argv)
    modules = [VERBS[verb]] if verb in VERBS else ([] if verb == "simulate" else VERB_MODULES)
    for name in modules:
        importlib.import_module(name).register(sub)
    sim = sub.add_parser("simulate", help="closed-loop simulations: the thesis' experiments, and any "
                                          "scenario file (nhgen simulate FILE.toml)")
    sim_sub = sim.add_subparsers(dest="scenario", metavar="SCENARIO", parser_class=_Parser)
    sim_sub.required = True
    if verb in (None, "simulate") or verb not in VERBS:
        for name in ([SCENARIOS[scen]] if scen in SCENARIOS else SCENARIO_MODULES):
            importlib.import_module(name).register_scenarios(sim_sub)
    return parser


def _scenario_file_form(argv: list[str]) -> list[str]:
    """``nhgen simulate FILE.toml ...`` is ``nhgen simulate scenario FILE.toml ...``."""
    argv = list(argv)
    for i, a in enumerate(argv):
        if a == "simulate":
            if i + 1 < len(argv) and argv[i + 1].endswith(".toml"):
                argv.insert(i + 1, "scenario")
            break
        if not a.startswith("-") and (i == 0 or argv[i - 1] != "--project"):
            break
    return argv


def _run_cascade_form(argv: list[str]) -> list[str]:
    """``nhgen run usv-cascade ...`` (the cascade over the NXT link, nhgen.nxt.cli) is the verb
    ``run-usv-cascade``; ``nhgen run --calib ...`` stays the camera loop."""
    argv = list(argv)
    for i, a in enumerate(argv):
        if not a.startswith("-") and (i == 0 or argv[i - 1] != "--project"):
            if a == "run" and i + 1 < len(argv) and argv[i + 1] == "usv-cascade":
                argv[i:i + 2] = ["run-usv-cascade"]
            break
    return argv


def main(argv=None) -> int:
    argv = _run_cascade_form(_scenario_file_form(sys.argv[1:] if argv is None else list(argv)))
    parser = build_parser(argv)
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
