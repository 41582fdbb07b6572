"""The leaf of nhgen: the intermediate representation every stage shares.

Nothing here imports another nhgen package.  It holds

* the IR handed from derivation to code generation (:mod:`.ir`):
  ``Argument``, ``Output``, ``FunctionSpec``, ``Bundle`` and the status codes;
* the special functions with defined singular behaviour (:mod:`.functions`):
  ``sat``, ``spow``, ``guard``;
* the bundle manifest format (:mod:`.manifest`), the self-description every
  generated bundle carries.  :mod:`.manifest` does not import SymPy, so that
  :mod:`nhgen.runtime` can read manifests without it; the names below are
  therefore imported lazily.
"""
_LAZY = {
    "guard": "functions", "guards_in": "functions", "sat": "functions", "spow": "functions", "unguard": "functions",
    "STATUS_NONFINITE": "ir", "STATUS_OK": "ir", "STATUS_SINGULAR": "ir", "Argument": "ir", "Bundle": "ir",
    "FunctionSpec": "ir", "Output": "ir",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(name)
