from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CConfig:
    """Choices of the C backend.

    The scalar type is ``float`` and the elementary functions are nhgen's own
    (``generated/c_common/nh_math.h``), so that the float32 mirror
    ``<bundle>_f32.py`` is bit-exact with the C on any IEEE single-precision
    target (libgcc soft-float on the NXT, SSE on a host).
    """

    scalar: str = "float"
    literal_suffix: str = "F"
    prefix: str = "nh"
    #: also emit the numpy float32 mirror of the C code
    mirror: bool = True
