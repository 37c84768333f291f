"""Per-particle Voronoi volumes and volume fractions (paper eq 14), behind a small interface.

A backend takes positions and a box and returns one cell volume per position:

    backend.volumes(positions (n, 3), bounds ((x0, x1), (y0, y1), (z0, z1)),
                    periodic (px, py, pz)) -> (n,) volumes

The engine's box is periodic in y and z and bounded by walls at the inflow and outflow
planes. ``HostVoronoi`` (Voro++ through pyvoro2) is the reference; faster backends are
checked against it. :class:`VoronoiVolumeFraction` is the observer that refreshes
``ParticleState.phi_v`` every N steps and keeps its own timing.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

import numpy as np

PARTICLE_VOLUME = math.pi / 6.0
"""Volume of a unit-diameter sphere (engine units)."""

Bounds = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


class VoronoiBackend(Protocol):
    name: str

    def volumes(self, positions: np.ndarray, bounds: Bounds,
                periodic: tuple[bool, bool, bool] = (False, True, True)) -> np.ndarray: ...


def wrap_into(positions: np.ndarray, bounds: Bounds,
              periodic: tuple[bool, bool, bool]) -> np.ndarray:
    """Wrap periodic coordinates into [lo, hi); non-periodic ones are left as they are."""
    p = np.array(positions, dtype=np.float64, copy=True)
    for a in range(3):
        if periodic[a]:
            lo, hi = bounds[a]
            p[:, a] = lo + np.mod(p[:, a] - lo, hi - lo)
            p[p[:, a] >= hi, a] = lo  # mod can round up to exactly hi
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


class HostVoronoi:
    """Voro++ (via pyvoro2's ``OrthorhombicCell``, per-axis periodic flags) on the host.

    pyvoro2's public ``compute`` spends most of its time (about 2/3 for 150,000 points) in a
    pure-Python scan for coincident generators. ``fast=True`` does that safety check with
    scipy's cKDTree instead (same floor: generators closer than 1e-5 raise) and calls the
    native Voro++ routine that ``compute`` itself dispatches to, asking for volumes only;
    it falls back to the public route if that routine is not there.
    """

    name = "voro++"
    DUPLICATE_DISTANCE = 1e-5  # pyvoro2's backend-safety floor (squared distance 1e-10)

    def __init__(self, block_size: float | None = 2.5, fast: bool = True):
        self.block_size = block_size
        self.fast = fast

    def volumes(self, positions: np.ndarray, bounds: Bounds,
                periodic: tuple[bool, bool, bool] = (False, True, True)) -> np.ndarray:
        p = wrap_into(positions, bounds, periodic)
        n = len(p)
        if n == 0:
            return np.zeros(0)
        check_walls(p, bounds, periodic)
        for a in range(3):
            if not periodic[a]:
                lo, hi = bounds[a]
                # Voro++ wants [lo, hi) (and drops a point within rounding of hi): a particle
                # on the far wall moves in by 1e-12 of the box length (its cell volume
                # changes by about that relative amount)
                edge = hi - 1e-12 * (hi - lo)
                p[p[:, a] > edge, a] = edge
        bnd = tuple(tuple(map(float, b)) for b in bounds)
        per = tuple(bool(x) for x in periodic)
        if self.fast:
            vol = self._native(p, bnd, per)
            if vol is not None:
                return vol
        import pyvoro2

        dom = pyvoro2.OrthorhombicCell(bounds=bnd, periodic=per)
        cells = pyvoro2.compute(p, domain=dom, block_size=self.block_size,
                                return_vertices=False, return_adjacency=False,
                                return_faces=False, output="cells", include_empty=True)
        vol = np.empty(n)
        for c in cells:
            vol[c["id"]] = c["volume"]
        return vol

    def _native(self, p: np.ndarray, bnd, per) -> np.ndarray | None:
        try:
            from pyvoro2 import _core

            native = _core.compute_box_standard
        except (ImportError, AttributeError):
            return None
        _check_duplicates(p, bnd, per, self.DUPLICATE_DISTANCE)
        n = len(p)
        lengths = [hi - lo for lo, hi in bnd]
        bs = self.block_size or (float(np.prod(lengths)) / n * 5.0) ** (1.0 / 3.0)
        blocks = tuple(max(1, int(length / bs)) for length in lengths)
        try:
            cells = native(np.ascontiguousarray(p, dtype=np.float64),
                           np.arange(n, dtype=np.int32), bnd, blocks, per, 8,
                           (False, False, False))
        except TypeError:  # a pyvoro2 whose private routine changed: take the public route
            return None
        if len(cells) != n:
            return None
        vol = np.empty(n)
        ids = np.fromiter((c["id"] for c in cells), dtype=np.int64, count=n)
        vol[ids] = np.fromiter((c["volume"] for c in cells), dtype=np.float64, count=n)
        return vol


def _check_duplicates(p: np.ndarray, bounds, periodic, distance: float) -> None:
    """Raise ValueError when two generators (periodic images included) nearly coincide."""
    from scipy.spatial import cKDTree

    lo = np.array([b[0] for b in bounds])
    lengths = np.array([b[1] - b[0] for b in bounds])
    q = p - lo
    box = np.where(periodic, lengths, lengths + 4.0 * distance + 1.0)
    q = np.where(periodic, np.mod(q, lengths), q)
    q = np.minimum(q, np.nextafter(box, 0))
    pairs = cKDTree(q, boxsize=box).query_pairs(distance, output_type="ndarray")
    if len(pairs):
        i, j = pairs[0]
        raise ValueError(f"{len(pairs)} pair(s) of Voronoi generators closer than {distance} "
                         f"(e.g. {i} and {j}); Voro++ cannot separate them")


def volume_fraction(volumes: np.ndarray) -> np.ndarray:
    """phi_v = V_p / V_i for unit-diameter spheres."""
    return PARTICLE_VOLUME / volumes


def make_backend(name: str) -> VoronoiBackend:
    """Backend by scene name ('voro++', 'taichi', 'auto')."""
    if name in ("voro++", "auto"):
        # 'auto' picks the Taichi backend once it exists and passes its self-check.
        try:
            if name == "auto":
                from .voronoi_taichi import auto_backend  # noqa: F401  (issue 9)

                return auto_backend()
        except ImportError:
            pass
        return HostVoronoi()
    if name == "taichi":
        from .voronoi_taichi import TaichiVoronoi

        return TaichiVoronoi()
    raise ValueError(f"unknown Voronoi backend {name!r}; choose 'auto', 'voro++' or 'taichi'")


class VoronoiVolumeFraction:
    """Refreshes each particle's Voronoi volume fraction in a :class:`ParticleState`.

    Particles between the walls ``x_in <= x <= x_out`` are tessellated; any outside
    (being inserted upstream, or past the outflow before deletion) get ``outside_value``.
    """

    def __init__(self, backend: VoronoiBackend, x_in: float, x_out: float, width: float,
                 outside_value: float = 0.0):
        self.backend = backend
        half = width / 2.0
        self.bounds: Bounds = ((x_in, x_out), (-half, half), (-half, half))
        self.periodic = (False, True, True)
        self.outside_value = outside_value
        self.calls = 0
        self.seconds = 0.0

    def compute(self, positions: np.ndarray) -> np.ndarray:
        """phi_v for every position (outside_value for those outside the walls)."""
        t0 = time.perf_counter()
        x = positions[:, 0]
        inside = (x >= self.bounds[0][0]) & (x <= self.bounds[0][1])
        phi = np.full(len(positions), self.outside_value)
        if inside.any():
            phi[inside] = volume_fraction(
                self.backend.volumes(positions[inside], self.bounds, self.periodic))
        self.calls += 1
        self.seconds += time.perf_counter() - t0
        return phi

    def refresh(self, state) -> None:
        """Recompute phi_v for the used slots of ``state`` and write it back."""
        n = state.n
        if n == 0:
            return
        pos = state.position.to_numpy()[:n]
        active = state.active.to_numpy()[:n] == 1
        phi = np.full(n, self.outside_value)
        if active.any():
            phi[active] = self.compute(pos[active])
        buf = state.phi_v.to_numpy()
        buf[:n] = phi
        state.phi_v.from_numpy(buf)
