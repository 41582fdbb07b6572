"""nhgen: symbolic model generation for nonholonomic and underactuated vehicles.

Pipeline: models/*.toml -> nhgen.model -> nhgen.symbolic -> nhgen.codegen ->
generated/ -> nhgen.verify, with nhgen.sim and nhgen.nxt consuming the
generated code.  See docs/architecture.md.
"""
from pathlib import Path

__version__ = "0.1.0"

#: Root of the checkout (models/, templates/, generated/ live here).
ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = ROOT / "models"
TEMPLATES_DIR = ROOT / "templates"
GENERATED_DIR = ROOT / "generated"
