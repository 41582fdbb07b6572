"""``nhgen derive`` and ``nhgen verify``: thin verbs over nhgen.derive and nhgen.verify."""
from __future__ import annotations

from ..errors import ArgumentError


def _derive(args) -> int:
    from ..derive import derive

    if not args.models and not args.all and not args.check:
        raise ArgumentError("MODEL", "name at least one model, or use --all")
    if args.out is not None and not args.out.strip():
        raise ArgumentError("--out", "empty path")
    if args.jobs is not None and args.jobs < 1:
        raise ArgumentError("--jobs", "must be at least 1")
    return derive(args.models, all_models=args.all, check=args.check, root=args.out, cache=not args.no_cache,
                  jobs=args.jobs)


def _verify(args) -> int:
    from ..verify.compare import verify_cli

    if not args.models and not args.all:
        raise ArgumentError("MODEL", "name at least one model, or use --all")
    if args.points < 1:
        raise ArgumentError("--points", "must be at least 1")
    return verify_cli(args.models, all_models=args.all, points=args.points, arm=not args.no_arm,
                      seed=args.seed)


def register(subparsers) -> None:
    p = subparsers.add_parser("derive", help="generate numpy, CasADi and C code for the registered laws")
    p.add_argument("models", nargs="*", metavar="MODEL")
    p.add_argument("--all", action="store_true", help="every registered model")
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 naming stale, missing or extra files in generated/")
    p.add_argument("--no-cache", action="store_true",
                   help="derive every bundle, even those whose manifest records unchanged inputs")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write (or check) this folder instead of the project's generated folder")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes for the bundles to derive (default: the usable CPUs, at most 4; "
                        "1 derives in this process; never more than 8 or than the bundles to derive)")
    p.set_defaults(func=_derive)

    v = subparsers.add_parser("verify", help="check every generated backend against SymPy (C also on ARMv4T: qemu, and Unicorn instructions per call; any unaligned access fails)")
    v.add_argument("models", nargs="*", metavar="MODEL")
    v.add_argument("--all", action="store_true", help="every registered model")
    v.add_argument("--points", type=int, default=1000, help="random points per function (default 1000)")
    v.add_argument("--no-arm", action="store_true", help="skip the cross-compiled ARMv4T runs (qemu and Unicorn)")
    v.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    v.set_defaults(func=_verify)
