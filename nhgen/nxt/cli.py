"""CLI verbs ``deploy nxt``, ``link`` and ``run usv-cascade`` (thin wrappers over deploy_nxt, Link and
nhgen.nxt.cascade_link)."""
from __future__ import annotations

import math
import sys
import time

from ..errors import ArgumentError
from .deploy import deploy_nxt
from . import link as link_mod
from .link import Link, LinkError, format_telemetry, load_manifest
from .protocol import F32_MAX


def _deploy_nxt(args) -> int:
    res = deploy_nxt(args.app, args.out, dry_run=args.dry_run, upload=args.upload, period_ms=args.period,
                     generated=args.generated, nxtosek=args.nxtosek, start=args.start)
    print(f"wrote nxtOSEK app {res.app.name} to {res.out} ({len(res.files)} files: {', '.join(res.files)})")
    if res.timing:
        t = res.timing
        print(f"control step ({t['memory']}, ARM7TDMI cycle timings, {t['cpu_hz'] / 1e6:g} MHz):")
        for mode, c in t["cycles"].items():
            print(f"  mode {mode:10s} {t['instructions'][mode]['max']:7d} instructions {c['max']:7d} cycles "
                  f"{c['time_us']:8.1f} us = {c['utilisation']:6.2%} of {res.app.period_ms} ms")
        c = t["comm_task"]
        print(f"  Comm task: {c['worst_cycles']} cycles at most ({c['step_cycles']} for a step with telemetry + "
              f"{c['packets']} x {c['packet_cycles']} per frame) = {c['time_us']:.1f} us = {c['utilisation']:.2%} of "
              f"{res.app.comm_period_ms} ms")
    else:
        print("control step timing not measured (needs arm-none-eabi-gcc, unicorn, pyelftools)")
    if res.stacks:
        print("task stacks (worst path from -fstack-usage and the call graph, plus the ARM7 port's "
              "interrupt frames):")
        for s in res.stacks:
            print(f"  {s['task']:10s} worst {s['worst']:5d} B of STACKSIZE {s['stack']:5d} B "
                  f"(margin {s['margin']:.0%}; {s['path']})")
    elif res.stack_note:
        print(f"task stacks not proven: {res.stack_note}")
    print(f"build: {res.build_note}")
    if res.built:
        sz = res.sizes
        print(f"built {res.built}: {sz['rxe']} B .rxe; RAM {sz['ram']} B of {sz['ram_limit']} B "
              f"(text {sz['text']}, data {sz['data']}, bss {sz['bss']}, stacks included)")
    if res.uploaded:
        print(f"uploaded {res.built.name}")
    if res.next_steps:
        print("next:")
        for s in res.next_steps:
            print(f"  {s}")
    return 0


def _parse_sets(items) -> dict[str, float]:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            v = float(value)
        except ValueError:
            v = math.nan
        if not sep or not name or not math.isfinite(v):
            raise ArgumentError("--set", f"{item!r}: expected NAME=VALUE with a finite number")
        if abs(v) > F32_MAX:
            raise ArgumentError("--set", f"{item!r}: {v:g} does not fit a float32 (|value| <= {F32_MAX:.7g})")
        out[name] = v
    return out


def _parse_command(text):
    if text is None:
        return None
    mode, _, vals = text.partition("=")
    try:
        values = [float(v) for v in vals.split(",")] if vals else []
    except ValueError:
        raise ArgumentError("--command", f"{text!r}: expected MODE=v1,v2,...") from None
    return mode, values


def _check_link_numbers(args) -> None:
    """Every numeric option of `nhgen link`: finite and in range (one-line error, exit 2)."""
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ArgumentError("--duration", f"{args.duration!r}: must be a finite number of seconds > 0")
    if not (math.isfinite(args.interval) and 0 < args.interval <= args.duration):
        raise ArgumentError("--interval", f"{args.interval!r}: must be a finite number of seconds, > 0 and "
                                          "at most --duration")
    if command_values := (_parse_command(args.command) or (None, []))[1]:
        if not all(math.isfinite(v) for v in command_values):
            raise ArgumentError("--command", f"{args.command!r}: the values must be finite")
        if any(abs(v) > F32_MAX for v in command_values):
            raise ArgumentError("--command", f"{args.command!r}: a value does not fit a float32 "
                                             f"(|value| <= {F32_MAX:.7g})")


def _link(args) -> int:
    _check_link_numbers(args)
    manifest = load_manifest(args.manifest or args.app)
    if args.interval * 1000.0 >= manifest["link_timeout_ms"]:
        raise ArgumentError("--interval", f"{args.interval:g} s: must be below the app's link timeout "
                                          f"({manifest['link_timeout_ms']} ms), or the NXT stops the motors")
    sets = _parse_sets(args.set)
    command = _parse_command(args.command)
    # the factory is looked up at call time, so a test can hand the CLI any port
    link = Link(args.port, manifest, port_factory=link_mod.default_port_factory,
                hello_timeout=min(1.0, args.duration))
    if sets:
        link.param_updates(sets)  # validate names before touching the port
    if command:
        mode = next((m for m in manifest["modes"] if m["name"] == command[0]), None)
        if mode is None or len(mode["sets"]) != len(command[1]):
            raise ArgumentError("--command", f"{args.command!r} does not match the app's modes: "
                                + ", ".join(f"{m['name']}={','.join(m['sets'])}" for m in manifest["modes"]))
    link.open()
    try:
        if sets:
            seq = link.set_params(sets)
            print(f"parameters {', '.join(f'{k}={v:g}' for k, v in sets.items())} confirmed (seq {seq})")
        t_end = time.monotonic() + args.duration
        last_send = last_print = 0.0
        while time.monotonic() < t_end:
            now = time.monotonic()
            try:
                if now - last_send >= args.interval:
                    if command:
                        link.command(*command)
                    else:
                        link.heartbeat()
                    last_send = now
                for t in link.poll():
                    if now - last_print >= 0.2:
                        print(format_telemetry(t), flush=True)
                        last_print = now
            except LinkError as exc:
                print(f"link lost ({exc}); reconnecting", file=sys.stderr)
                link.reconnect()
            time.sleep(0.005)
        if command and not args.keep_running:
            link.stop()
    finally:
        link.close()
    heard = len(link.telemetry)
    print(f"telemetry frames {heard}, gaps {link.gaps} missing in {len(link.gap_events)} places, "
          f"bad frames {link.bad_frames}, garbage bytes skipped {link.decoder.resyncs}, "
          f"reconnects {link.reconnects}, messages sent {len(link.sent)}")
    if heard == 0:
        what = "only garbage" if (link.bad_frames or link.decoder.resyncs) else "nothing"
        print(f"nhgen: link: heard {what} from the NXT in {args.duration:g} s (no valid telemetry frame) "
              f"on {args.port}", file=sys.stderr)
        return 1
    return 0


def register(subparsers) -> None:
    dep = subparsers.add_parser("deploy", help="turn derived laws into a target application")
    dsub = dep.add_subparsers(dest="target", metavar="TARGET", parser_class=type(dep))
    dsub.required = True
    nxt = dsub.add_parser("nxt", help="an nxtOSEK application for the LEGO NXT")
    nxt.add_argument("--app", required=True, help="robot, usv, or a path to an app description .toml")
    nxt.add_argument("--out", required=True, help="output directory of the app")
    nxt.add_argument("--dry-run", action="store_true", help="write the app, print the build and upload commands")
    nxt.add_argument("--upload", action="store_true", help="after `make all`, send the .rxe over USB (nxt-python)")
    nxt.add_argument("--period", type=int, default=None, metavar="MS", help="control period (default from the app)")
    nxt.add_argument("--generated", default=None, metavar="DIR", help="generated code tree (default generated/)")
    nxt.add_argument("--nxtosek", default=None, metavar="DIR",
                     help="nxtOSEK tree to build against (default $NXTOSEK); without one no build runs")
    nxt.add_argument("--start", choices=("run-button", "auto"), default=None,
                     help="start-up: wait for the RUN button (nxtOSEK's default) or start the tasks at once "
                          "(default from the app description)")
    nxt.set_defaults(func=_deploy_nxt)

    ln = subparsers.add_parser("link", help="live telemetry and parameter updates over the NXT Bluetooth link")
    ln.add_argument("--port", required=True, metavar="URL", help="pyserial URL: /dev/rfcomm0, socket://host:port, ...")
    ln.add_argument("--app", default="robot", help="app whose message layout to use (default robot)")
    ln.add_argument("--manifest", default=None, help="nhgen_app.json of a deployed app (overrides --app)")
    ln.add_argument("--set", action="append", metavar="NAME=VALUE", help="parameter update, repeatable")
    ln.add_argument("--command", default=None, metavar="MODE=V1,V2", help="command to stream, e.g. onboard=0.5,0.3")
    ln.add_argument("--duration", type=float, default=10.0, metavar="S", help="how long to run (default 10 s)")
    ln.add_argument("--interval", type=float, default=0.05, metavar="S",
                    help="command/heartbeat interval, below the NXT's link timeout (default 0.05 s)")
    ln.add_argument("--keep-running", action="store_true", help="do not send STOP at the end")
    ln.set_defaults(func=_link)
    register_run_cascade(subparsers)


# ---------------------------------------------------------------------- nhgen run usv-cascade
def _cascade_plot(report, ser, path):
    from ..sim.output import new_figure, save_figure
    import numpy as np

    fig, ax = new_figure(2, 2, figsize=(12.0, 8.0))
    a = ax[0][0]
    a.plot(ser["x"][:, 0], ser["x"][:, 1], label="boat path (host plant, law on the NXT)")
    a.plot(ser["target"][:, 0], ser["target"][:, 1], ":", color="k", label="target")
    a.set_xlabel("x (m)"); a.set_ylabel("y (m)"); a.set_aspect("equal", adjustable="datalim")
    a.set_title(report["scenario"])
    a = ax[0][1]
    a.semilogy(ser["t"], np.maximum(ser["e"], 1e-9), label="|e|")
    a.axhline(ser["eps"], color="k", ls=":", label=f"tube {ser['eps']:g} m")
    a.set_xlabel("time (s)"); a.set_ylabel("distance to the target (m, floor 1e-9)"); a.set_title("tracking error")
    a = ax[1][0]
    a.step(ser["t"], ser["u"][:, 0], where="post", label="f (N), from the NXT")
    a.step(ser["t"], ser["u"][:, 1], where="post", label="T (N m), from the NXT")
    a.set_xlabel("time (s)"); a.set_ylabel("input (N, N m)"); a.set_title("inputs")
    a = ax[1][1]
    ev = report["parameter_evolution"]
    t_end = float(ser["t"][-1]) + report["control_period_s"]
    for n in ser["tuned"]:     # each set held until the next update, the last to the end of the run
        v = np.array(ev[n] + ev[n][-1:]) / ser["nominal"][n]
        a.step(ev["t"] + [t_end], v, where="post", label=f"{n} / {ser['nominal'][n]:g}")
    a.set_yscale("log")
    a.set_xlabel("time (s)"); a.set_ylabel("parameter / nominal (1)"); a.set_title("parameter updates sent")
    for row in ax:
        for a in row:
            a.grid(True, alpha=0.3)
            a.legend(loc="best", fontsize="small")
    save_figure(fig, path)


def _run_cascade(args) -> int:
    import tempfile
    from pathlib import Path

    from ..cascade.cli import _integer, _number, parse_bounds
    from ..cascade.core import METHODS, OBJECTIVES, TARGETS
    from ..sim.output import check_output_paths, exit_code, write_json_result
    from .cascade_link import prepare_cascade, run_cascade_link
    from .hostsim import HostSim, LockStepClock, RealTimeClock

    if args.target not in TARGETS:
        raise ArgumentError("--target", f"unknown target {args.target!r} (known: {', '.join(TARGETS)})")
    if args.objective not in OBJECTIVES:
        raise ArgumentError("--objective", f"unknown objective {args.objective!r} for the {args.target} target "
                                           f"(known: {', '.join(OBJECTIVES)})")
    if args.method not in METHODS:
        raise ArgumentError("--method", f"unknown method {args.method!r} (known: {', '.join(METHODS)})")
    horizon = _number(args.horizon, "--horizon")
    period = _number(args.outer_period, "--outer-period")
    iterations = _integer(args.iterations, "--iterations", 1)
    first = _integer(args.first_iterations, "--first-iterations", 1)
    duration = None if args.duration is None else _number(args.duration, "--duration")
    candidates = _integer(args.candidates, "--candidates", 8)
    seed = _integer(args.seed, "--seed", 0)
    bounds = parse_bounds(args.bound)
    if (args.port is None) == (not args.host_sim):
        raise ArgumentError("--port", "give --port URL (a brick) or --host-sim (the app's host build), not both")
    check_output_paths(args)
    quiet = args.quiet or not sys.stderr.isatty()

    def progress(k, n):
        if not quiet and (k % 100 == 0 or k == n):
            print(f"\rnhgen run usv-cascade: {100 * k // n}%", end="" if k < n else "\n", file=sys.stderr)

    app = None
    if args.host_sim:
        from .app import load_app
        # the app with the scenario's 10 ms control period and telemetry after every step
        app = load_app(args.app, period_ms=10, telemetry_period_ms=5)
        manifest = app.manifest()
    else:
        manifest = load_manifest(args.manifest or args.app)
    # every check before a port is opened or anything is built
    prepared = prepare_cascade(manifest, args.target, args.objective, horizon, period, duration, candidates, seed,
                               bounds, lockstep=args.host_sim, method=args.method, iterations=iterations,
                               first_iterations=first)
    sim = None
    with tempfile.TemporaryDirectory(prefix="nhgen-cascade-") as work:
        if args.host_sim:
            sim = HostSim(app, Path(work), prepared["B"].nsteps * prepared["period_ms"] + 1000)
            link = Link(sim.url, manifest, port_factory=sim.port_factory, hello_timeout=0.0)
            clock = LockStepClock(sim)
        else:
            link = Link(args.port, manifest, port_factory=link_mod.default_port_factory)
            clock = RealTimeClock()
        link.open()
        try:
            report, ser = run_cascade_link(link, clock, progress=progress, prepared=prepared)
        finally:
            link.close()
            if sim is not None:
                sim.finish()
    if args.json:
        write_json_result(args.json, report)
    if args.plot:
        _cascade_plot(report, ser, args.plot)
    pe = report["parameter_evolution"]
    print(f"{report['scenario']}: {'converged' if report['converged'] else 'NOT converged'}; ITSE "
          f"{report['itse']:.4g}; final error {report['tracking_error_final_m']:.3g} m; {report['updates']} parameter "
          f"updates ({pe['outcome'].count('applied')} used by the NXT, {len(report['refused_updates'])} refused, "
          f"{report['failed_updates']} failed solves); outer update median {report['solve_time_ms']['median']:.1f} ms; "
          f"telemetry frames {report['link']['telemetry_frames']}, gaps {report['link']['gaps']}")
    for r in report["refused_updates"]:
        print(f"  {r['text']}", file=sys.stderr)
    return exit_code(report["converged"])


def register_run_cascade(subparsers) -> None:
    from ..cascade.core import FIRST_ITERATIONS
    from ..sim.output import add_output_arguments

    p = subparsers.add_parser("run-usv-cascade", help="`nhgen run usv-cascade`: the Chapter 5 cascade on the host, "
                                                      "the tracking law on the NXT, parameter updates over the link")
    g = p.add_argument_group("the board")
    g.add_argument("--port", default=None, metavar="URL", help="pyserial URL of a brick's link (/dev/rfcomm0)")
    g.add_argument("--host-sim", action="store_true",
                   help="the app's host build instead of a brick, in lock step (the same C, over a pty)")
    p.add_argument("--app", default="usv", help="app with a track mode (default usv)")
    p.add_argument("--manifest", default=None, help="nhgen_app.json of a deployed app (overrides --app)")
    p.add_argument("--target", default="line", help="target path (line, circle); default line")
    p.add_argument("--objective", default="itse", help="outer objective (itse, time, energy); default itse")
    p.add_argument("--horizon", default="3.0", help="prediction horizon (s); default 3")
    p.add_argument("--outer-period", default="0.5", help="period of the outer update (s); default 0.5")
    p.add_argument("--duration", default=None, help="run duration (s); default that of the scenario file")
    p.add_argument("--method", default="gn", help="outer solver: gn (Gauss-Newton on the compiled CasADi closed "
                                                  "loop) or es (the candidate search); default gn")
    p.add_argument("--iterations", default="2", help="Gauss-Newton iterations per outer update; default 2")
    p.add_argument("--first-iterations", default=str(FIRST_ITERATIONS),
                   help=f"Gauss-Newton iterations of the first update; default {FIRST_ITERATIONS}")
    p.add_argument("--candidates", default="32", help="candidate parameter sets per update of --method es (8-512); "
                                                      "default 32")
    p.add_argument("--seed", default="0", help="seed of the candidate samples (es); default 0")
    p.add_argument("--bound", action="append", metavar="NAME=LO,HI",
                   help="search interval of a tuned parameter, within the app's bounds")
    add_output_arguments(p)
    p.set_defaults(func=_run_cascade)
