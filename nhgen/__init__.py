"""nhgen: symbolic model generation for nonholonomic and underactuated vehicles.

Pipeline: models/*.toml -> nhgen.model -> nhgen.symbolic -> nhgen.codegen ->
generated/ -> nhgen.verify, with nhgen.sim and nhgen.nxt consuming the
generated code.  See docs/architecture.md.
"""
__version__ = "0.1.0"

# The project (models, generated code) is found at run time: nhgen.project.
# The templates and example models are package data: nhgen.resources.
