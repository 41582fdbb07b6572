"""Verification of generated code: every backend against SymPy's own evaluation
(:mod:`nhgen.verify.compare`), and the C on an emulated ARMv4T (:mod:`nhgen.verify.arm`)."""
