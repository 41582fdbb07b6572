"""Figures of the scenarios: :mod:`.usv` (Chapter 3) and :mod:`.robot` (Chapter 2)."""
