"""nhgen: symbolic model generation for nonholonomic and underactuated vehicles.

Pipeline: models/*.toml -> nhgen.model -> nhgen.symbolic -> nhgen.codegen ->
generated/ -> nhgen.verify, with nhgen.sim and nhgen.nxt consuming the
generated code.  See docs/architecture.md.
"""
import os
from pathlib import Path

__version__ = "0.1.0"

#: Root of the checkout (models/, templates/, generated/ live here).  nhgen runs
#: from a checkout installed with ``pip install -e .``; ``NHGEN_ROOT`` points it
#: at another project tree with the same layout.
ROOT = Path(os.environ.get("NHGEN_ROOT") or Path(__file__).resolve().parent.parent).resolve()
MODELS_DIR = ROOT / "models"
TEMPLATES_DIR = ROOT / "templates"
GENERATED_DIR = ROOT / "generated"
