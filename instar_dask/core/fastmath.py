"""Inverse tangent for the hot loops, to within a couple of ulp of libm but several times
cheaper: the C library's ``atan2`` costs ~35 ns a call here, a third of an atmosphere step.

The approximation is Cephes' ``atan`` (S. L. Moshier, Cephes Math Library 2.8, 2000): a
reduction to |x| <= 0.66, a (4, 5) rational function of x^2, and the low half of pi/4 added
back; documented peak relative error 1.9e-16 on [-10, 10]. tests/core/test_fastmath.py
checks it against ``math.atan2`` over the whole plane.
"""

from __future__ import annotations

import math

from instar_dask.core._jit import njit

_T3P8 = 2.41421356237309504880  # tan(3 pi / 8)
_MOREBITS = 6.123233995736765886130e-17  # pi/2 - float(pi/2)
_P0, _P1, _P2, _P3, _P4 = (-8.750608600031904122785e-1, -1.615753718733365076637e1,
                           -7.500855792314704667340e1, -1.228866684490136173410e2,
                           -6.485021904942025371773e1)
_Q0, _Q1, _Q2, _Q3, _Q4 = (2.485846490142306297962e1, 1.650270098316988542046e2,
                           4.328810604912902668951e2, 4.853903996359136964868e2,
                           1.945506571482613964425e2)


@njit(forceinline=True)
def atan_nonneg(x):
    """atan(x) [rad] for x >= 0 (x = inf gives pi/2)."""
    if x > _T3P8:
        y = 0.5 * math.pi
        more = _MOREBITS
        x = -1.0 / x
    elif x > 0.66:
        y = 0.25 * math.pi
        more = 0.5 * _MOREBITS
        x = (x - 1.0) / (x + 1.0)
    else:
        y = 0.0
        more = 0.0
    z = x * x
    p = (((_P0 * z + _P1) * z + _P2) * z + _P3) * z + _P4
    q = ((((z + _Q0) * z + _Q1) * z + _Q2) * z + _Q3) * z + _Q4
    return y + (x + x * (z * p / q) + more)


@njit(forceinline=True)
def atan2_upper(y, x):
    """atan2(y, x) [rad] in [0, pi] for y >= 0 (e.g. an angle from a norm and a component)."""
    if x > 0.0:
        return atan_nonneg(y / x)
    if x < 0.0:
        return math.pi - atan_nonneg(y / -x)
    if x == 0.0:
        return 0.5 * math.pi if y > 0.0 else (0.0 if y == 0.0 else math.nan)
    return math.nan  # x is NaN
