"""``nhgen check MODEL | --all [--json] [--depth N]``: the rank condition and Brockett's test."""
from __future__ import annotations

import json
import sys

from .analysis import check_model
from .errors import ArgumentError
from .model import available_models


def register(sub):
    p = sub.add_parser("check", help="Lie-bracket accessibility (rank condition) and Brockett's condition")
    p.add_argument("models", nargs="*", metavar="MODEL", help="model name (models/NAME.toml) or path")
    p.add_argument("--all", action="store_true", help="every model in models/")
    p.add_argument("--json", action="store_true", help="one JSON object per model, one per line")
    p.add_argument("--depth", type=int, default=None, help="bracket depth (default: the model's checks.bracket_depth)")
    p.set_defaults(func=run)


def _table(rec) -> str:
    rows = [
        ("model", f"{rec['model']} ({rec['system']}{', ' + rec['variant'] if rec['variant'] else ''})"),
        ("state dimension", rec["state_dimension"]),
        ("bracket depth", rec["bracket_depth"]),
        ("accessibility rank", f"{rec['accessibility_rank']}  ({'accessible' if rec['accessible'] else 'NOT accessible'})"),
        ("spanning fields", ", ".join(rec["brackets"])),
        ("determinant", rec["determinant"] if rec["determinant"] is not None else "-"),
        ("rank drops where", "; ".join(rec["rank_drop_set"])
         or ("nowhere the fields are defined" if rec["fields_undefined_where"]
             else "nowhere (determinant has no state-dependent factor)")),
        ("fields undefined", "; ".join(rec["fields_undefined_where"]) or "-"),
        ("Brockett necessary", {True: "holds", False: "FAILS", None: "inconclusive"}[rec["brockett_necessary_condition"]]
         + f"  ({rec['brockett_reason']})"),
        ("result", "ok" if rec["ok"] else "FAILED: " + "; ".join(rec["failures"])),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


def run(args) -> int:
    if args.depth is not None and args.depth < 1:
        raise ArgumentError("--depth", f"must be a positive integer, got {args.depth}")
    names = list(args.models)
    if args.all:
        if names:
            raise ArgumentError("--all", "give either model names or --all, not both")
        names = available_models()
    if not names:
        raise ArgumentError("MODEL", "name at least one model, or use --all")
    records = [check_model(n, args.depth) for n in names]
    for rec in records:
        if args.json:
            print(json.dumps(rec, sort_keys=True))
        else:
            print(_table(rec))
            print()
    sys.stdout.flush()
    return 0 if all(r["ok"] for r in records) else 1
