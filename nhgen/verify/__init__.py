"""Verification of generated code: every backend against SymPy's own evaluation
(:mod:`nhgen.verify.compare`), and the C on an emulated ARMv4T (through :mod:`nhgen.toolchain`: qemu-arm and Unicorn)."""
