"""``nhgen init DIR [--examples]``: scaffold a new project.

Writes ``DIR/nhgen.toml`` and the folders it names.  With ``--examples`` the
thesis vehicles (USV, differential-drive robot, kinematic car), their
controllers, trajectories, scenarios and NXT apps are copied in from the
package, so that ``nhgen derive --all`` and every thesis scenario run there.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import ArgumentError
from ..fileio import atomic_write_tree
from ..project import PROJECT_FILE

TEMPLATE = """\
# nhgen project: see `nhgen --help` and docs/models.md for the file formats.
[project]
name = "{name}"

[paths]
models = "models"                     # vehicle models: models/<name>.toml
controllers = "models/controllers"    # controller files naming a model
trajectories = "models/trajectories"
scenarios = "models/scenarios"        # closed loops for `nhgen simulate FILE`
apps = "models/nxt"                   # NXT app descriptions
generated = "generated"               # written by `nhgen derive`
"""


def init_project(directory: str | Path, examples: bool = False) -> list[Path]:
    root = Path(directory)
    if root.exists() and not root.is_dir():
        raise ArgumentError("DIR", f"{root} exists and is not a directory")
    if (root / PROJECT_FILE).exists():
        raise ArgumentError("DIR", f"{root / PROJECT_FILE} already exists; nothing written")
    files: dict[Path, str] = {root / PROJECT_FILE: TEMPLATE.format(name=root.resolve().name),
                              # the local derive cache is not part of the project
                              root / ".gitignore": "generated/.nhgen-cache.json\n"}
    if examples:
        from ..resources import examples_dir
        src = examples_dir()
        for p in sorted(src.rglob("*")):
            if p.is_file() and p.suffix in (".toml", ".md"):
                files[root / "models" / p.relative_to(src)] = p.read_text(encoding="utf-8")
    atomic_write_tree(files, argument="DIR")
    for sub in ("models/controllers", "models/trajectories", "models/scenarios", "models/nxt", "generated"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    return sorted(files)


def _run(args) -> int:
    written = init_project(args.dir, examples=args.examples)
    print(f"nhgen init: wrote {len(written)} file(s) under {args.dir}"
          + ("; next: `nhgen derive --all`" if args.examples else "; add a model under models/"))
    return 0


def register(sub) -> None:
    p = sub.add_parser("init", help="create a new project folder (nhgen.toml), optionally with the thesis examples")
    p.add_argument("dir", metavar="DIR", help="the new project folder")
    p.add_argument("--examples", action="store_true", help="copy the thesis vehicles, controllers, scenarios and apps")
    p.set_defaults(func=_run)
