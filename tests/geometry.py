"""Point sets shared by the Voronoi tests (host and Taichi backends)."""

import numpy as np


def box_volume(bounds):
    return float(np.prod([hi - lo for lo, hi in bounds]))


def uniform(n, bounds, seed):
    """n uniformly random points in the box ``bounds``."""
    rng = np.random.default_rng(seed)
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    return lo + (hi - lo) * rng.random((n, 3))
