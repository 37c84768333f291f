"""Periodic geometry: the box, wrapping into it and the minimum image (NumPy; no Taichi).

The kernels' own forms (the cell list's image shifts, the integrator's wrap) live with
their kernels and compute the same thing; everything on the host (Voronoi, insertion,
analysis, tests) uses these.
"""

import math
from dataclasses import dataclass

import numpy as np

SPHERE_VOLUME = math.pi / 6.0
"""Volume of a unit-diameter sphere (d = 1): a particle's volume in engine units."""


@dataclass(frozen=True)
class Box:
    """Simulation box: bounds per axis and which axes are periodic.

    Open axes use the bounds only to lay out the cells (particles outside are clamped into
    the edge cells).
    """

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    periodic: tuple[bool, bool, bool]

    def __post_init__(self):
        object.__setattr__(self, "lower", tuple(float(v) for v in self.lower))
        object.__setattr__(self, "upper", tuple(float(v) for v in self.upper))
        object.__setattr__(self, "periodic", tuple(bool(v) for v in self.periodic))
        if len(self.lower) != 3 or len(self.upper) != 3 or len(self.periodic) != 3:
            raise ValueError("Box needs 3 lower bounds, 3 upper bounds and 3 periodic flags")
        for a in range(3):
            if not self.upper[a] > self.lower[a]:
                raise ValueError(f"Box axis {a}: upper {self.upper[a]} <= lower {self.lower[a]}")

    @property
    def lengths(self) -> tuple[float, float, float]:
        return tuple(u - lo for u, lo in zip(self.upper, self.lower, strict=True))

    @classmethod
    def periodic_cube(cls, length: float) -> "Box":
        return cls((0.0, 0.0, 0.0), (length,) * 3, (True, True, True))

    @classmethod
    def channel(cls, x_lo: float, x_hi: float, width: float) -> "Box":
        """The shock runs' box: open x over [x_lo, x_hi], periodic y and z over [0, width)."""
        return cls((x_lo, 0.0, 0.0), (x_hi, width, width), (False, True, True))


def wrap(positions: np.ndarray, box: Box) -> np.ndarray:
    """Positions (..., 3) with each periodic axis mapped into ``[lower, upper)`` (a copy)."""
    p = np.array(positions, dtype=np.float64, copy=True)
    for a in range(3):
        if box.periodic[a]:
            lo, length = box.lower[a], box.lengths[a]
            p[..., a] = lo + np.mod(p[..., a] - lo, length)
    return p


def wrap_interval(values, lower: float, upper: float) -> np.ndarray:
    """Values (any shape) of one periodic axis mapped into ``[lower, upper)`` (a new f64
    array): ``lower + mod(values - lower, upper - lower)``, where mod's rare round-up onto
    ``upper`` itself is put back to ``lower``."""
    v = lower + np.mod(np.asarray(values, dtype=np.float64) - lower, upper - lower)
    return np.where(v >= upper, lower, v)


def minimum_image(d: np.ndarray, box: Box) -> np.ndarray:
    """NumPy minimum-image correction of separation vectors ``d`` (..., 3)."""
    d = np.array(d, dtype=np.float64, copy=True)
    for a in range(3):
        if box.periodic[a]:
            L = box.lengths[a]
            d[..., a] -= L * np.round(d[..., a] / L)
    return d


def brute_force_pairs(positions: np.ndarray, box: Box, cutoff: float) -> set[tuple[int, int]]:
    """All pairs i < j closer than ``cutoff`` (minimum image), O(N^2); the reference for tests."""
    x = np.asarray(positions, dtype=np.float64)
    d = minimum_image(x[:, None, :] - x[None, :, :], box)
    r2 = np.einsum("ijk,ijk->ij", d, d)
    i, j = np.nonzero(np.triu(r2 < cutoff * cutoff, k=1))
    return set(zip(i.tolist(), j.tolist(), strict=True))
