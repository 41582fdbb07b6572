"""One folder per target language: a code printer, a config dataclass and a ``render``.

Every backend consumes the same :class:`nhgen.codegen.expr.FlatFunction` list
(CSE and guard extraction already done) and prints it with its templates under
``templates/<lang>/``.  Adding a language means adding a folder here and a
templates folder; :func:`nhgen.codegen.render.render_bundle` lists the backends.
"""
