"""``nhgen check MODEL | --all [--json] [--depth N] [--point x=0,...] [--timeout S]``.

Accessibility, strong accessibility, the rank-drop set, the growth vector and
Brockett's test (``docs/check.md``).  Exit code 0 exactly when every declared
check holds for every model, 1 when one does not, 2 when a model could not be
checked (bad input, limit or timeout); with ``--all`` every model is reported.
"""
from __future__ import annotations

import json
import math
import sys
import time

from .analysis import DEFAULT_TIMEOUT, check_model
from .errors import ArgumentError, NhgenError
from .model import available_models
from .symbolic.lie import MAX_DEPTH


def register(sub):
    p = sub.add_parser("check", help="accessibility, strong accessibility, rank-drop set and Brockett's condition")
    p.add_argument("models", nargs="*", metavar="MODEL", help="model name (models/NAME.toml) or path")
    p.add_argument("--all", action="store_true", help="every model in models/")
    p.add_argument("--json", action="store_true", help="one JSON object per model, one per line")
    p.add_argument("--depth", default=None,
                   help=f"largest bracket depth, 1..{MAX_DEPTH} (default: the model's checks.bracket_depth); "
                        "the search stops earlier at full rank")
    p.add_argument("--point", default=None, metavar="NAME=VALUE,...",
                   help="point of the rank report and of Brockett's test (default: checks.equilibrium); "
                        "inputs default to 0")
    p.add_argument("--timeout", default=None, metavar="SECONDS",
                   help=f"time budget of one model's check (default {DEFAULT_TIMEOUT:g} s)")
    p.set_defaults(func=run)


def _depth(text):
    try:
        d = int(text)
    except ValueError:
        raise ArgumentError("--depth", f"must be a positive integer, got {text!r}") from None
    if d < 1:
        raise ArgumentError("--depth", f"must be a positive integer, got {d}")
    if d > MAX_DEPTH:
        raise ArgumentError("--depth", f"at most {MAX_DEPTH} (the search stops at full rank), got {d}")
    return d


def _timeout(text):
    try:
        t = float(text)
    except ValueError:
        raise ArgumentError("--timeout", f"must be a number of seconds, got {text!r}") from None
    if not math.isfinite(t) or t <= 0:
        raise ArgumentError("--timeout", f"must be a positive number of seconds, got {text!r}")
    return t


def _point(text):
    out = {}
    for part in text.split(","):
        name, sep, val = part.partition("=")
        name = name.strip()
        if not sep or not name.isidentifier():
            raise ArgumentError("--point", f"expected NAME=VALUE,..., got {text!r}")
        try:
            v = float(val)
        except ValueError:
            raise ArgumentError("--point", f"{name}: {val.strip()!r} is not a number") from None
        if not math.isfinite(v):
            raise ArgumentError("--point", f"{name}: must be finite, got {val.strip()!r}")
        out[name] = v
    return out


def _verdict(got: bool | None, declared, yes: str, no: str, none: str = "no verdict") -> str:
    word = {True: yes, False: no}.get(got, none)
    if declared is None:
        return word
    if got == declared:
        return f"{word} (as declared)"
    return f"{word} (declared: {yes if declared else no})"


def _table(rec) -> str:
    n = rec["state_dimension"]
    exp = rec.get("expectations", {})

    def declared(key):
        return exp[key]["declared"] if key in exp else None

    acc_decl = declared("expect_accessible")
    if acc_decl is None and "expect_rank" not in exp:
        acc_decl = None
    if rec["rank_drop_set"] or rec["rank_drop_possible"]:
        drop = "; ".join(rec["rank_drop_set"] + [f"possibly {t}" for t in rec["rank_drop_possible"]])
    elif rec["strong_accessibility_rank"] < n:
        drop = f"- (rank {rec['strong_accessibility_rank']} < {n} everywhere)"
    else:
        drop = "nowhere the fields are defined" if rec["fields_undefined_where"] else "nowhere"
    if "expect_rank_drop" in exp:
        drop += " (as declared)" if exp["expect_rank_drop"]["holds"] else \
            f" (declared: {'; '.join(exp['expect_rank_drop']['declared']) or 'nowhere'})"
    growth = ", ".join(map(str, rec["growth"]))
    if rec["degree_of_nonholonomy"]:
        growth += f"  (degree of nonholonomy {rec['degree_of_nonholonomy']})"
    if "expect_growth" in exp:
        growth += " (as declared)" if exp["expect_growth"]["holds"] else \
            f" (declared: {', '.join(map(str, exp['expect_growth']['declared']))})"
    pt = ", ".join(f"{k} = {v:g}" for k, v in rec["point"].items() if k in rec["states"])
    brock = _verdict(rec["brockett_necessary_condition"], declared("expect_brockett"), "holds", "fails")
    rows = [
        ("model", f"{rec['model']} ({rec['system']}{', ' + rec['variant'] if rec['variant'] else ''})"),
        ("state dimension", n),
        ("bracket depth", f"{rec['bracket_depth']} (searched to depth {rec['depth_reached']}, "
                          f"{rec['brackets_evaluated']} brackets)"),
        ("accessibility", f"rank {rec['accessibility_rank']} of {n}: "
         + _verdict(rec["accessible"], acc_decl, "accessible", "NOT accessible")),
        ("strong accessibility", f"rank {rec['strong_accessibility_rank']} of {n}: "
         + _verdict(rec["strongly_accessible"], declared("expect_strongly_accessible"),
                    "strongly accessible", "NOT strongly accessible")),
        ("growth vector", growth),
        ("spanning fields", ", ".join(rec["brackets"]) or "-"),
        ("determinant", rec["determinant"] if rec["determinant"] is not None else "-"),
        ("rank drops where", drop),
        ("fields undefined", "; ".join(rec["fields_undefined_where"]) or "-"),
        ("rank at the point", f"{rec['point_strong_accessibility_rank']} strong, "
                              f"{rec['point_accessibility_rank']} accessibility, at {pt} ({rec['point_from']})"),
        ("nominal parameters", "; ".join(rec["nominal_problems"]) or
         f"fields defined, rank {rec['nominal_accessibility_rank']} (strong {rec['nominal_strong_accessibility_rank']})"),
    ]
    if rec["actuator_map"]:
        a = rec["actuator_map"]
        rows.append(("actuator map", f"{', '.join(a['inputs'])} from {', '.join(a['actuators'])}: "
                                     f"det = {a['determinant']}" + (" (SINGULAR)" if a["singular"] else "")))
    rows += [
        ("Brockett necessary", f"{brock}  ({rec['brockett_reason']})"),
        ("result", "ok" if rec["ok"] else "FAILED: " + "; ".join(rec["failures"])),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


class _Progress:
    """Progress lines on a terminal's stderr, once a check has run for more than a second."""

    def __init__(self, name):
        self.name, self.t0 = name, time.monotonic()
        self.tty = sys.stderr.isatty()

    def __call__(self, msg):
        if self.tty and time.monotonic() - self.t0 > 1.0:
            print(f"nhgen check {self.name}: {msg}", file=sys.stderr, flush=True)


def run(args) -> int:
    depth = None if args.depth is None else _depth(str(args.depth))
    point = None if args.point is None else _point(str(args.point))
    timeout = DEFAULT_TIMEOUT if args.timeout is None else _timeout(str(args.timeout))
    names = list(args.models)
    if args.all:
        if names:
            raise ArgumentError("--all", "give either model names or --all, not both")
        names = available_models()
    if not names:
        raise ArgumentError("MODEL", "name at least one model, or use --all")
    single = len(names) == 1 and not args.all
    codes = []
    for name in names:
        try:
            rec = check_model(name, depth, point, timeout, _Progress(name))
        except NhgenError as exc:
            if single:
                raise
            # --all and lists: report the error and go on with the next model
            print(f"nhgen: error: {exc}", file=sys.stderr, flush=True)
            if args.json:
                print(json.dumps({"model": str(name), "error": str(exc), "ok": False}, sort_keys=True))
            codes.append(exc.exit_code)
            continue
        if args.json:
            print(json.dumps(rec, sort_keys=True))
        else:
            print(_table(rec))
            print()
        sys.stdout.flush()
        codes.append(0 if rec["ok"] else 1)
    return max(codes) if codes else 0
