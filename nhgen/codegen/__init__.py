"""Code generation: one simplified, CSE'd function description, one printer per backend.

Pipeline: ``Bundle`` (nhgen.spec.ir) -> :func:`nhgen.codegen.expr.flatten`
(CSE and guard extraction, once) -> backends ``numpy``, ``casadi``, ``c``
(nhgen/codegen/backends/<lang>/, templates under templates/<lang>/) ->
files under ``generated/`` written by ``nhgen derive``.

Files per bundle ``<model>/<bundle>``::

    generated/<model>/numpy/<bundle>.py        scalar, plain math
    generated/<model>/numpy/<bundle>_batch.py  batched, numpy arrays
    generated/<model>/casadi/<bundle>.py       casadi.Function objects
    generated/<model>/c/<bundle>.h, .c         float C for the NXT
    generated/<model>/c/<bundle>_f32.py        float32 numpy mirror of the C (bit-exact)
    generated/c_common/nh_math.h               shared float elementary functions

Calling convention (every backend, every function ``fn`` of a bundle):

* **numpy scalar** (``nhgen.runtime.load_numpy(model, bundle)``)::

      out_1, ..., out_m, status = mod.fn(arg_1, ..., arg_n)

  arguments positional in the order of ``FunctionSpec.inputs``, each a
  sequence of floats in the order of its ``Argument.symbols`` (parameters too,
  in the order of their symbols, see ``Argument.nominal``); each output is a
  tuple of floats in the order of ``Output.exprs``; ``status`` an int.
* **numpy batched** (``nhgen.runtime.load_numpy(model, bundle, batch=True)``): same
  signature; each argument an array of shape ``(N, k)`` or ``(k,)``
  (broadcast to all rows); each output an ndarray ``(N, m)``, ``status`` an
  int64 array ``(N,)``.  (Generally: leading shapes broadcast.)
* **CasADi** (``nhgen.runtime.load_casadi(model, bundle)``): ``mod.fn`` is a
  ``casadi.Function`` with inputs named after the arguments (dense column
  vectors) and outputs named after the outputs plus ``"status"`` last;
  ``mod.build_fn()`` builds a fresh one.
* **C**: ``int nh_<model>_<fn>(const float <arg>[k], ..., const
  nh_<model>_<bundle>_params_t *<params>, ..., float <out>[m], ...)``:
  inputs in spec order (a parameter argument is a pointer to the bundle's
  struct, one ``float`` field per parameter symbol), then outputs; returns the
  status.  Include ``<bundle>.h`` with ``-I generated/c_common``.
* **float32 mirror** (``nhgen.runtime.load_mirror(model, bundle)``): as batched, float32.

Status (``nhgen.spec.ir``): ``0`` ok; ``1`` a guard fired
(``|d| < eps``: the value used was ``+-eps``); ``2`` an input or an output was
NaN/inf, in which case every output is its ``safe`` value (default 0) clamped
to ``[lower, upper]``.  NONFINITE takes precedence over SINGULAR.
"""
from __future__ import annotations
