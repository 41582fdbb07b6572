from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NumpyConfig:
    """Choices of the numpy backend."""

    #: emit the scalar (``math``) module
    scalar: bool = True
    #: emit the batched (numpy arrays) module ``<bundle>_batch.py``
    batch: bool = True
