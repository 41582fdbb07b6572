"""Symbolic analysis in SymPy: dynamics, PFL, Lie brackets, SMC laws, trajectory ODEs."""
