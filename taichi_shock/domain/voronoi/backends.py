"""The Voronoi backend interface: bounds, the protocol, input checks, phi_v, choosing by name.

A backend takes positions and a box and returns one cell volume per position:

    backend.volumes(positions (n, 3), bounds ((x0, x1), (y0, y1), (z0, z1)),
                    periodic (px, py, pz), subset=None) -> (n,) volumes

The engine's box is periodic in y and z and bounded by walls at the inflow and outflow
planes. :class:`~taichi_shock.domain.voronoi.host.HostVoronoi` (Voro++ through pyvoro2) is
the reference; :class:`~taichi_shock.domain.voronoi.taichi_cells.TaichiVoronoi` is checked
against it. The refresh policy that keeps ``ParticleState.phi_v`` up to date is
:mod:`taichi_shock.domain.voronoi.refresh`.
"""

from typing import Protocol

import numpy as np

from taichi_shock.engine.geometry import SPHERE_VOLUME, wrap_interval

Bounds = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


class VoronoiBackend(Protocol):
    name: str

    def volumes(self, positions: np.ndarray, bounds: Bounds,
                periodic: tuple[bool, bool, bool] = (False, True, True),
                subset: np.ndarray | None = None) -> np.ndarray: ...


def wrap_into(positions: np.ndarray, bounds: Bounds,
              periodic: tuple[bool, bool, bool]) -> np.ndarray:
    """Wrap periodic coordinates into [lo, hi); non-periodic ones are left as they are.

    Returns f64 positions: ``positions`` itself when it is f64 and already wrapped (the
    usual case: the engine wraps at every drift), else a new array. Do not write to it."""
    p = np.asarray(positions, dtype=np.float64)
    copied = p is not positions and not np.may_share_memory(p, positions)
    for a in range(3):
        if periodic[a]:
            lo, hi = bounds[a]
            col = p[:, a]
            if len(col) == 0 or (col.min() >= lo and col.max() < hi):
                continue  # the wrap would leave every value as it is
            if not copied:
                p = p.copy()
                copied = True
            p[:, a] = wrap_interval(p[:, a], lo, hi)
    return p


def check_walls(p: np.ndarray, bounds: Bounds, periodic: tuple[bool, bool, bool]) -> None:
    """Raise ValueError if a position lies outside a wall (a non-periodic bound)."""
    for a in range(3):
        if not periodic[a]:
            lo, hi = bounds[a]
            if p[:, a].min() < lo or p[:, a].max() > hi:
                raise ValueError(f"positions outside the walls on axis {'xyz'[a]}: "
                                 f"[{p[:, a].min():.6g}, {p[:, a].max():.6g}] not in "
                                 f"[{lo}, {hi}]")


def volume_fraction(volumes: np.ndarray) -> np.ndarray:
    """phi_v = V_p / V_i for unit-diameter spheres."""
    return SPHERE_VOLUME / volumes


def make_backend(name: str) -> VoronoiBackend:
    """Backend by scene name: 'voro++' (the host), 'taichi', or 'auto' (the Taichi backend
    where it passes its self-check on the live runtime, else the host)."""
    if name == "voro++":
        from taichi_shock.domain.voronoi.host import HostVoronoi

        return HostVoronoi()
    if name == "auto":
        from taichi_shock.domain.voronoi.taichi_cells import auto_backend

        return auto_backend()
    if name == "taichi":
        from taichi_shock.domain.voronoi.taichi_cells import TaichiVoronoi

        return TaichiVoronoi()
    raise ValueError(f"unknown Voronoi backend {name!r}; choose 'auto', 'voro++' or 'taichi'")
