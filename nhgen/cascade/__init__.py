"""Predictive sliding-mode cascade (thesis Chapter 5): see :mod:`nhgen.cascade.core` and docs/cascade.md."""
from .core import OBJECTIVES, TARGETS, Cascade, rollout, search_bounds, setup, simulate

__all__ = ["OBJECTIVES", "TARGETS", "Cascade", "rollout", "search_bounds", "setup", "simulate"]
