"""Re^0.687 of Rowe's drag correction from two small tables, a few ulp from ``pow``.

The quasi-steady drag needs ``Re^0.687`` for every particle at every step; ``pow`` in f64
costs 15-25 ns a call on the CPU, the largest single cost of the gas forces. Here
x = 2^e m (m in [1, 2), read from the bits of x) gives

    x^a = 2^(a e) * m^a,

with 2^(a e) from a table over the exponents met (``E_MIN`` <= e <= ``E_MAX``) and m^a from
a degree-``DEGREE`` Taylor polynomial about the centre c_j of the mantissa interval j of
``INTERVALS`` equal ones: m^a = sum_k A_jk (m - c_j)^k, A_jk = c_j^a binom(a, k) c_j^-k. With
|m - c_j| <= 1/512 the truncation is below 1e-18 relative; both tables are computed in
decimal arithmetic and rounded once to f64, so the result is within a few ulp of the exact
power (checked against NumPy over the whole range, ``tests/test_forces.py``).

Range: x < 2^(E_MAX + 1) = 2048 (Rowe's branch ends at Re = 1000); x < 2^E_MIN gives 0:
there 0.15 x^a < 2^-56, below the rounding of the 1 it is added to. x = 0 gives 0 (as
``pow``), a non-finite x or one beyond the table falls back to ``pow`` (a NaN stays NaN).

The tables are fields of the Taichi runtime, made again after every
:func:`~taichi_shock.engine.backend.init_taichi` (:func:`~taichi_shock.engine.backend.after_init`).
"""

from decimal import Decimal, localcontext
from functools import lru_cache

import numpy as np
import taichi as ti

from taichi_shock.engine.backend import after_init

EXPONENT = 0.687
"""Rowe's exponent: Phi = 1 + 0.15 Re^0.687."""
E_MIN = -80
E_MAX = 10
MANTISSA_BITS = 8
INTERVALS = 1 << MANTISSA_BITS
DEGREE = 5

_MANT = (1 << 52) - 1
_ONE = 1023 << 52


@lru_cache(maxsize=4)
def tables(exponent: float = EXPONENT) -> tuple[np.ndarray, np.ndarray]:
    """(T, A): T[e - E_MIN] = 2^(a e), A[j, k] the Taylor coefficients about c_j (computed
    once a process, ~40 ms; every Taichi runtime copies them into its fields)."""
    a = Decimal(exponent)  # the binary value pow() takes, not the decimal 0.687
    with localcontext() as ctx:
        ctx.prec = 50
        t = np.array([float(Decimal(2) ** (a * e)) for e in range(E_MIN, E_MAX + 1)])
        coef = np.empty((INTERVALS, DEGREE + 1))
        for j in range(INTERVALS):
            c = 1 + (Decimal(j) + Decimal("0.5")) / INTERVALS
            ca = c ** a
            binom = Decimal(1)
            for k in range(DEGREE + 1):
                coef[j, k] = float(ca * binom / c**k)
                binom = binom * (a - k) / (k + 1)
    t.flags.writeable = False  # shared by every caller of the cache
    coef.flags.writeable = False
    return t, coef


class _Tables:
    """The tables as f64 fields of the live runtime."""

    def __init__(self):
        t, coef = tables()
        self.T = ti.field(ti.f64, len(t))
        self.A = ti.field(ti.f64, coef.shape)
        self.T.from_numpy(t)
        self.A.from_numpy(coef)


_TABLES: _Tables | None = None


def _install() -> None:
    global _TABLES
    _TABLES = _Tables()


after_init(_install)


@ti.func
def rowe_power(re):
    """re^0.687 (f64) for 0 <= re < 2048, a few ulp from ``pow`` (see the module)."""
    x = ti.cast(re, ti.f64)
    bits = ti.bit_cast(x, ti.u64)
    e = ti.cast(bits >> ti.u64(52), ti.i32) - 1023
    r = ti.cast(0.0, ti.f64)
    if e > E_MAX:  # beyond the table, inf or NaN
        r = ti.pow(x, EXPONENT)
    elif e >= E_MIN:
        j = ti.cast((bits >> ti.u64(52 - MANTISSA_BITS)) & ti.u64(INTERVALS - 1), ti.i32)
        m = ti.bit_cast((bits & ti.u64(_MANT)) | ti.u64(_ONE), ti.f64)
        s = m - (1.0 + (ti.cast(j, ti.f64) + 0.5) * ti.static(1.0 / INTERVALS))
        p = _TABLES.A[j, DEGREE]
        for k in ti.static(range(DEGREE - 1, -1, -1)):
            p = p * s + _TABLES.A[j, k]
        r = _TABLES.T[e - E_MIN] * p
    return r


__all__ = ["rowe_power", "tables", "EXPONENT", "E_MIN", "E_MAX", "INTERVALS", "DEGREE"]
