"""Constants of the integer ``pow`` of nh_math.h: x^y = 2^(y log2 x) in fixed point.

Computed here (mpmath, 60 digits: deterministic) and printed into both nh_math.h and its
float32 mirror, so the C and the mirror use the same integers.

* log2: x = 2^k z with z in [OFF, 2 OFF), OFF = 0x3f330000 (0.699...); 16 subintervals of z
  by the bit pattern; per interval ``INVC`` ~ 1/c (Q30, c its midpoint) and ``LOGC`` =
  -log2(INVC / 2^30) (Q31).  t = z INVC - 1 is exact in 64 bits, |t| < 0.033;
  log2(1 + t) = t p(t), p of degree ``LOG_DEGREE`` (Chebyshev fit, Q30 coefficients).
* exp2: P = y log2 x in Q32 = n + j/16 + h, 0 <= h < 1/16; 2^(j/16) from ``EXP2T`` (Q31) and
  2^h = 1 + h q(h), q of degree ``EXP_DEGREE`` (Chebyshev fit, Q30 coefficients).
"""
from __future__ import annotations

import struct
from functools import lru_cache

import mpmath

OFF = 0x3F330000
LOG_DEGREE = 4
EXP_DEGREE = 2


def _f(bits: int):
    return mpmath.mpf(struct.unpack("<f", struct.pack("<I", bits))[0])


def _fit(f, a, b, degree):
    """Chebyshev-node fit of f on [a, b] (mpmath.chebyfit), lowest order first."""
    coeffs = mpmath.chebyfit(f, [a, b], degree + 1)
    return list(reversed(coeffs))


@lru_cache(maxsize=1)
def tables() -> dict:
    with mpmath.workdps(60):
        invc, logc = [], []
        tlo, thi = mpmath.mpf(0), mpmath.mpf(0)
        for i in range(16):
            lo = _f(OFF + (i << 19))
            hi = _f(OFF + ((i + 1) << 19))
            c = (lo + hi) / 2
            ic = int(mpmath.nint(2**30 / c))
            invc.append(ic)
            logc.append(int(mpmath.nint(-mpmath.log(mpmath.mpf(ic) / 2**30, 2) * 2**31)))
            tlo = min(tlo, lo * ic / 2**30 - 1)
            thi = max(thi, hi * ic / 2**30 - 1)

        def p(t):
            return mpmath.log(1 + t, 2) / t if t != 0 else 1 / mpmath.log(2)

        logp = [int(mpmath.nint(c * 2**30)) for c in _fit(p, tlo, thi, LOG_DEGREE)]
        exp2t = [int(mpmath.nint(mpmath.power(2, mpmath.mpf(j) / 16) * 2**31)) for j in range(16)]

        def q(h):
            return (mpmath.power(2, h) - 1) / h if h != 0 else mpmath.log(2)

        expp = [int(mpmath.nint(c * 2**30)) for c in _fit(q, mpmath.mpf(0), mpmath.mpf(1) / 16, EXP_DEGREE)]
    return dict(off=OFF, invc=invc, logc=logc, logp=logp, exp2t=exp2t, expp=expp,
                t_range=(float(tlo), float(thi)))


#: sin/cos: polynomial degrees in z = r^2, r in [-pi/4, pi/4] (Q31 coefficients)
SIN_DEGREE = 3
COS_DEGREE = 4
#: the integer sincos applies for 2^-12 <= |x| < 2^7
SINCOS_MAX = 128.0


@lru_cache(maxsize=1)
def sincos_tables() -> dict:
    """Constants of the integer sincos of nh_math.h.

    x = n pi/2 + r with r exact to ~2^-87 (pi/2 in Q55 as a 64-bit high part and a 32-bit low
    part); sin r = r (1 + z S(z)), cos r = 1 + z C(z), z = r^2, S and C fitted on
    [0, (pi/4 + 2^-20)^2] (Chebyshev, mpmath), coefficients in Q31."""
    with mpmath.workdps(60):
        pio2 = mpmath.pi / 2 * mpmath.mpf(2) ** 55
        p_hi = int(mpmath.floor(pio2))
        p_lo = int(mpmath.floor((pio2 - p_hi) * mpmath.mpf(2) ** 32))
        two_over_pi = int(mpmath.nint(2 / mpmath.pi * mpmath.mpf(2) ** 30))
        zmax = (mpmath.pi / 4 + mpmath.mpf(2) ** -20) ** 2

        def s(z):
            if z == 0:
                return mpmath.mpf(-1) / 6
            r = mpmath.sqrt(z)
            return (mpmath.sin(r) / r - 1) / z

        def c(z):
            if z == 0:
                return mpmath.mpf(-1) / 2
            return (mpmath.cos(mpmath.sqrt(z)) - 1) / z

        sinp = [int(mpmath.nint(v * 2**31)) for v in _fit(s, mpmath.mpf(0), zmax, SIN_DEGREE)]
        cosp = [int(mpmath.nint(v * 2**31)) for v in _fit(c, mpmath.mpf(0), zmax, COS_DEGREE)]
    return dict(p_hi=p_hi, p_lo=p_lo, two_over_pi=two_over_pi, sinp=sinp, cosp=cosp)
