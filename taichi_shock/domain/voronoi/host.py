"""The host Voronoi backend: Voro++ through pyvoro2, the reference the Taichi one is checked by."""

import numpy as np

from taichi_shock.domain.voronoi.backends import Bounds, check_walls, wrap_into


class HostVoronoi:
    """Voro++ (via pyvoro2's ``OrthorhombicCell``, per-axis periodic flags) on the host.

    pyvoro2's public ``compute`` spends most of its time (about 2/3 for 150,000 points) in a
    pure-Python scan for coincident generators. ``fast=True`` does that safety check with
    scipy's cKDTree instead (same floor: generators closer than 1e-5 raise) and calls the
    native Voro++ routine that ``compute`` itself dispatches to, asking for volumes only;
    it falls back to the public route if that routine is not there.
    """

    name = "voro++"
    fallback_reason: str | None = None
    """Why ``voronoi.backend = auto`` fell back to this backend (None: it was chosen)."""
    DUPLICATE_DISTANCE = 1e-5  # pyvoro2's backend-safety floor (squared distance 1e-10)

    def __init__(self, block_size: float | None = 2.5, fast: bool = True):
        self.block_size = block_size
        self.fast = fast

    def volumes(self, positions: np.ndarray, bounds: Bounds,
                periodic: tuple[bool, bool, bool] = (False, True, True),
                subset: np.ndarray | None = None) -> np.ndarray:
        """Cell volumes of all positions, or of ``positions[subset]`` only (Voro++ builds
        every cell anyway; the Taichi backend builds just the subset)."""
        vol = self._volumes(positions, bounds, periodic)
        return vol if subset is None else vol[np.asarray(subset, dtype=np.int64)]

    def _volumes(self, positions: np.ndarray, bounds: Bounds,
                 periodic: tuple[bool, bool, bool]) -> np.ndarray:
        p = np.array(wrap_into(positions, bounds, periodic))  # its own copy: edited below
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
