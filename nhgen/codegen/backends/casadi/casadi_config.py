from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CasadiConfig:
    """Choices of the CasADi backend."""

    #: symbolic type of the generated graphs ("SX" or "MX")
    symbol_type: str = "SX"
