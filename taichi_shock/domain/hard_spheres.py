"""Equilibrium hard-sphere fluids: the one Monte Carlo chain (NumPy or Taichi) and its checks.

Two users: the inflow boundary samples its upstream material slab by slab (below), and the
analysis makes the periodic-cube fluids of the 3Gamma reference
(:mod:`taichi_shock.analysis.hard_spheres`); both run :func:`mc_sweeps` on a :class:`Slab`
(a cube is a slab periodic along x, :meth:`Slab.cube`).

The upstream bed is generated slab by slab ("batches") by sequential conditional sampling of
the hard-sphere fluid, which is a Markov random field of range d: given the particles whose
centres lie within d of a region, the inside of the region is independent of everything else.
A batch occupying ``[x_lo, x_hi)`` (periodic in y and z) is therefore sampled from the
hard-sphere Gibbs measure conditioned on

* the **fixed layer**: the already generated particles with centres in ``[x_hi, x_hi + 1)``
  (they are held fixed, so the seam has the equilibrium two-sided structure), and
* an **image layer** standing in for the material that does not exist yet upstream: the fixed
  layer mirrored about the plane ``x = x_lo - 0 (x -> x_lo - (x - x_hi))`` and shifted by a
  random offset in y and z. The image is a bulk-like layer with the right statistics facing the
  batch; it is never inserted, so nothing repeats.

With fluid on both sides there is no free surface, hence no wall layering (no dense sheet at a
seam, no gap). The number of particles in a batch is fixed during the sampling (canonical in
the slab), drawn beforehand so that the long-run mean is exactly phi0 (fractional remainder
carried) with, by default, the equilibrium count fluctuation Var N = <N> S(0) (Carnahan-
Starling compressibility), so density fluctuations longer than a batch are those of the
equilibrium fluid as well.

Sampling is random sequential addition (a valid, overlap-free start) followed by Metropolis
Monte Carlo sweeps with the fixed and image layers held still. The Monte Carlo is vectorised by
a checkerboard of cells (width >= d): the grid is shifted at random every sweep, one particle
per cell of one of the 8 parity classes is moved per pass and moves that leave their cell are
rejected, so the moves of one pass are a cell width (>= d) apart and cannot interact; the pass
equals a sequential one and detailed balance holds. Sweeps alternate small uniform
displacements (adaptive step) with uniform jumps to a random place in the particle's cell;
the jumps relax the near-contact deficit of random sequential addition (g(d+) = 1.11 instead
of 1.30 at phi = 0.1) within ~10 sweeps.

Also here: the equilibrium references used to validate the generated structure
(:func:`percus_yevick_rdf`, :func:`carnahan_starling_contact`, :func:`cs_structure_factor_zero`).
Lengths in particle diameters d; importing this module does not import Taichi (the Taichi
form of the chain, :mod:`taichi_shock.domain.hard_spheres_taichi`, is imported on use).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from taichi_shock.engine.geometry import SPHERE_VOLUME, Box, minimum_image, wrap_interval

__all__ = ["SPHERE_VOLUME", "MIN_DISTANCE", "MC_BACKENDS", "Slab", "SweepStats",
           "carnahan_starling_contact", "cs_structure_factor_zero", "percus_yevick_contact",
           "percus_yevick_rdf", "random_sequential_addition", "mc_sweeps", "mirror_image",
           "sample_slab", "minimum_pair_distance", "slab_pair_counts", "rdf_from_counts",
           "bin_average", "contact_value_fit"]

MIN_DISTANCE = 1.0 + 1e-9
"""Centre distance every generated pair keeps (a hair above d, so rounding never overlaps)."""

_CELL_MIN = 1.0 + 1e-6  # checkerboard cell width: > MIN_DISTANCE with room for rounding

MC_BACKENDS = ("numpy", "taichi", "taichi-parallel")
"""Implementations of the Monte Carlo sweeps (:func:`mc_sweeps`)."""


# ---------------------------------------------------------------------------------------------
# equilibrium hard-sphere references


def carnahan_starling_contact(phi):
    """Carnahan-Starling contact value g(d+) = (1 - phi/2) / (1 - phi)^3."""
    phi = np.asarray(phi, dtype=float)
    return (1.0 - 0.5 * phi) / (1.0 - phi) ** 3


def cs_structure_factor_zero(phi):
    """S(k -> 0) = kT (d rho / d P) of the Carnahan-Starling fluid:
    (1 - phi)^4 / (1 + 4 phi + 4 phi^2 - 4 phi^3 + phi^4)."""
    phi = np.asarray(phi, dtype=float)
    return (1.0 - phi) ** 4 / (1.0 + 4 * phi + 4 * phi**2 - 4 * phi**3 + phi**4)


def percus_yevick_contact(phi):
    """Percus-Yevick (virial route) contact value (1 + phi/2) / (1 - phi)^2."""
    phi = np.asarray(phi, dtype=float)
    return (1.0 + 0.5 * phi) / (1.0 - phi) ** 2


def _py_c_coefficients(phi: float) -> tuple[float, float, float]:
    """PY direct correlation c(r) = -(a + b r + c r^3) for r < d (Wertheim, Thiele 1963)."""
    den = (1.0 - phi) ** 4
    a = (1.0 + 2.0 * phi) ** 2 / den
    b = -6.0 * phi * (1.0 + 0.5 * phi) ** 2 / den
    return a, b, 0.5 * phi * a


def _py_c_hat(k: np.ndarray, phi: float) -> np.ndarray:
    """Fourier transform c^(k) = 4 pi int_0^1 r^2 c(r) sin(kr)/(kr) dr, in closed form
    (Gauss-Legendre quadrature below k = 2, where the closed form cancels badly)."""
    a, b, c = _py_c_coefficients(phi)
    k = np.asarray(k, dtype=float)
    out = np.empty_like(k)
    small = k < 2.0
    if small.any():
        t, w = np.polynomial.legendre.leggauss(64)
        r = 0.5 * (t + 1.0)
        w = 0.5 * w
        cr = -(a + b * r + c * r**3)
        ks = k[small][:, None]
        kr = ks * r[None, :]
        sinc = np.where(kr > 0, np.sin(kr) / np.where(kr > 0, kr, 1.0), 1.0)
        out[small] = 4.0 * np.pi * (sinc * (r**2 * cr * w)[None, :]).sum(axis=1)
    kk = k[~small]
    if kk.size:
        s, co = np.sin(kk), np.cos(kk)
        i1 = (s - kk * co) / kk**2                                   # int r sin
        i2 = (2 * kk * s - (kk**2 - 2) * co - 2) / kk**3             # int r^2 sin
        i4 = ((4 * kk**3 - 24 * kk) * s - (kk**4 - 12 * kk**2 + 24) * co + 24) / kk**5
        out[~small] = -4.0 * np.pi / kk * (a * i1 + b * i2 + c * i4)
    return out


def percus_yevick_rdf(r, phi: float, k_max: float = 200.0, dk: float = 0.03) -> np.ndarray:
    """Percus-Yevick radial distribution g(r) of hard spheres (d = 1) at volume fraction phi.

    Solved numerically from the analytic PY direct correlation function: the indirect
    correlation gamma = h - c is continuous, gamma^(k) = rho c^2 / (1 - rho c), inverted by a
    sine transform (midpoint rule on k in (0, k_max)); g = 1 + gamma for r > d (c = 0 there),
    g = 0 inside the core. With the defaults, within 1e-4 of the converged transform for
    r in [1, 6] at phi <= 0.4 (2e-6 at phi = 0.05); g(1+) = -c(1-) is the PY contact value
    (1 + phi/2)/(1 - phi)^2 to 1e-6.
    """
    if not 0.0 <= phi < 0.5:
        raise ValueError(f"phi must be in [0, 0.5), got {phi}")
    r = np.atleast_1d(np.asarray(r, dtype=float))
    rho = phi / SPHERE_VOLUME
    k = np.arange(0.5 * dk, k_max, dk)  # midpoint rule, k = 0 excluded
    ch = _py_c_hat(k, phi)
    gam_k = rho * ch**2 / (1.0 - rho * ch)
    out = np.zeros_like(r)
    outside = r >= 1.0
    ro = r[outside]
    if ro.size:
        # gamma(r) = 1/(2 pi^2 r) int k gamma^(k) sin(kr) dk, in chunks to bound memory
        g = np.empty_like(ro)
        for s in range(0, ro.size, 256):
            rr = ro[s:s + 256]
            g[s:s + 256] = (np.sin(np.outer(rr, k)) @ (k * gam_k)) * dk / (2 * np.pi**2 * rr)
        out[outside] = 1.0 + g
    return out


# ---------------------------------------------------------------------------------------------
# sampling: placement and Monte Carlo in a slab


class Slab:
    """Geometry of one sampling problem: free particles' x in [x_lo, x_hi) (or x periodic
    over it), y and z periodic over [yz_lo, yz_lo + width) (default: centred on 0).

    The chain works in internal coordinates (:meth:`to_tree_coords`): y, z in [0, W), and x
    in [0, L) when periodic, else as given."""

    def __init__(self, x_lo: float, x_hi: float, width: float, x_periodic: bool,
                 yz_lo: float | None = None):
        self.x_lo, self.x_hi, self.width, self.x_periodic = float(x_lo), float(x_hi), float(
            width), bool(x_periodic)
        self.length = self.x_hi - self.x_lo
        self.yz_lo = -0.5 * self.width if yz_lo is None else float(yz_lo)

    @classmethod
    def cube(cls, length: float) -> Slab:
        """The periodic cube [0, L)^3."""
        return cls(0.0, length, length, x_periodic=True, yz_lo=0.0)

    @property
    def box(self) -> Box:
        """The internal coordinates' box (for the minimum image; x open unless periodic)."""
        return Box((self.x_lo, 0.0, 0.0), (self.x_hi, self.width, self.width),
                   (self.x_periodic, True, True))

    def to_tree_coords(self, p: np.ndarray) -> np.ndarray:
        """Coordinates for :meth:`tree` queries: y, z in [0, W); x in [0, L) if periodic."""
        q = np.array(p, dtype=float).reshape(-1, 3)
        if self.x_periodic:
            q[:, 0] = wrap_interval(q[:, 0] - self.x_lo, 0.0, self.length)
        for c in (1, 2):
            q[:, c] = wrap_interval(q[:, c] - self.yz_lo, 0.0, self.width)
        return q

    def from_tree_coords(self, q: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_tree_coords` (x back from [0, L) when periodic)."""
        out = np.array(q, dtype=float)
        if self.x_periodic:
            out[:, 0] += self.x_lo
        out[:, 1:] += self.yz_lo
        return out

    def tree(self, p: np.ndarray) -> cKDTree:
        """Periodic kd-tree of p (boxsize 0 = open along x unless the slab is periodic)."""
        box_x = self.length if self.x_periodic else 0.0
        return cKDTree(self.to_tree_coords(p), boxsize=[box_x, self.width, self.width])


@dataclass
class SweepStats:
    """Trial moves attempted and accepted (the plain, small-step sweeps of :func:`mc_sweeps`)."""

    attempted: int = 0
    accepted: int = 0

    @property
    def acceptance(self) -> float:
        return self.accepted / self.attempted if self.attempted else 0.0


def random_sequential_addition(n: int, slab: Slab, obstacles: np.ndarray,
                               rng: np.random.Generator, max_rounds: int = 2000) -> np.ndarray:
    """n non-overlapping spheres with centres uniform in the slab, avoiding ``obstacles``.

    Vectorised: candidates are drawn in rounds; those within d of an obstacle or an already
    placed sphere are dropped, and of two conflicting candidates the later one is dropped.
    """
    placed = np.zeros((0, 3))
    accept_rate = 1.0
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    for _ in range(max_rounds):
        need = n - len(placed)
        if need <= 0:
            break
        m = int(min(max(32, 2.0 * need / max(accept_rate, 1e-3)), 200000))
        cand = np.empty((m, 3))
        cand[:, 0] = rng.uniform(slab.x_lo, slab.x_hi, m)
        cand[:, 1:] = rng.uniform(slab.yz_lo, slab.yz_lo + slab.width, (m, 2))
        others = np.concatenate([obstacles, placed])
        if len(others):
            d, _ = slab.tree(others).query(slab.to_tree_coords(cand), k=1,
                                           distance_upper_bound=MIN_DISTANCE)
            cand = cand[~np.isfinite(d) | (d >= MIN_DISTANCE)]
        if len(cand) > 1:
            pairs = slab.tree(cand).query_pairs(MIN_DISTANCE, output_type="ndarray")
            if len(pairs):
                drop = np.zeros(len(cand), dtype=bool)
                drop[np.maximum(pairs[:, 0], pairs[:, 1])] = True
                cand = cand[~drop]
        accept_rate = max(len(cand) / m, 1e-4)
        placed = np.concatenate([placed, cand[:need]])
    if len(placed) < n:
        raise RuntimeError(
            f"random sequential addition placed only {len(placed)} of {n} spheres in "
            f"[{slab.x_lo:g}, {slab.x_hi:g}) x {slab.width:g}^2 (volume fraction too high?)")
    return placed


def _cells(length: float) -> tuple[int, float]:
    """Even number of cells of width >= _CELL_MIN along a periodic length (at least 2)."""
    n = max(2, 2 * int(length // (2 * _CELL_MIN)))
    return n, length / n


def _mc_grid(slab: Slab) -> tuple[int, float, int, float]:
    """The Monte Carlo cell grid of a slab: (nx, sx, ny, sy), counts and widths along x and
    along y = z. Periodic in x: cells across the slab; else cells of width _CELL_MIN over the
    slab and 1 d plus a cell beyond each face (the fixed layers), room for the random shift."""
    ny, sy = _cells(slab.width)
    if slab.x_periodic:
        nx, sx = _cells(slab.length)
    else:
        sx = _CELL_MIN
        nx = int(math.ceil((slab.length + 2.0 + 2.0 * sx) / sx)) + 1
    return nx, sx, ny, sy


def mc_sweeps(free: np.ndarray, fixed: np.ndarray, slab: Slab, sweeps: int,
              rng: np.random.Generator, step: float = 0.3,
              adapt: bool = True, target: float = 0.4,
              jumps: bool = True, backend: str = "numpy",
              tally: SweepStats | None = None) -> tuple[np.ndarray, float, float]:
    """Metropolis hard-sphere Monte Carlo of ``free`` with ``fixed`` held still (checkerboard).

    Free particles stay in the slab (x in [x_lo, x_hi), or x periodic). Returns (positions,
    step, acceptance of the last sweep). ``step`` is the half-width of the uniform cubic trial
    displacement; with ``adapt`` it is nudged between sweeps towards ``target`` acceptance
    (equilibration only: the generated material is what the sweeps leave). With ``jumps``
    every second sweep proposes instead a uniformly random new position inside the
    particle's cell (a symmetric, position-independent proposal: displacements up to a cell
    width, which relaxes the near-contact structure of the random-sequential-addition start
    several times faster than small steps). Overlap tests use a padded cell table of all
    particles, built once a sweep.

    ``backend``: ``"numpy"`` (this function, any arch) or ``"taichi"``: the same chain with a
    random sequential visiting order instead of the checkerboard, as one serial Taichi kernel
    on an initialised CPU runtime (:mod:`taichi_shock.domain.hard_spheres_taichi`, ~16x
    faster at the inflow's sizes), or ``"taichi-parallel"``: this checkerboard on the Taichi
    device, one colour's cells in parallel (any arch, a GPU's; its per-cell draws come from
    a counter-based hash seeded from ``rng``, so it is another chain with the same
    equilibrium). All depend only on ``rng``'s state. ``tally``: the plain sweeps' trial
    moves are added to it.
    """
    if backend not in MC_BACKENDS:
        raise ValueError(f"mc backend must be one of {MC_BACKENDS}, got {backend!r}")
    free = np.array(free, dtype=float).reshape(-1, 3)
    n_free = len(free)
    if n_free == 0 or sweeps <= 0:
        return free, step, float("nan")
    fixed = np.asarray(fixed, dtype=float).reshape(-1, 3)
    if not slab.x_periodic and len(fixed):
        near = (fixed[:, 0] > slab.x_lo - 1.5) & (fixed[:, 0] < slab.x_hi + 1.5)
        fixed = fixed[near]
    # internal coordinates: y, z in [0, W); x in [0, L) when periodic, else as given
    q = slab.to_tree_coords(np.concatenate([free, fixed]))
    if backend in ("taichi", "taichi-parallel"):
        from taichi_shock.domain import hard_spheres_taichi as hst

        run = hst.mc_sweeps_taichi if backend == "taichi" else hst.mc_sweeps_taichi_parallel
        q, step, acc, counts = run(q, n_free, slab, _mc_grid(slab), int(sweeps), rng, step,
                                   adapt, target, jumps, MIN_DISTANCE)
        if tally is not None:
            tally.attempted += counts[0]
            tally.accepted += counts[1]
        return slab.from_tree_coords(q[:n_free]), step, acc
    w = slab.width
    nx, sx, ny, sy = _mc_grid(slab)
    ncell = nx * ny * ny
    box = slab.box
    cid = np.arange(ncell)
    colour_of = ((cid // (ny * ny)) % 2) * 4 + (((cid // ny) % ny) % 2) * 2 + (cid % ny) % 2
    offsets = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    acc = float("nan")
    for sweep in range(int(sweeps)):
        jump = jumps and sweep % 2 == 1
        ox, oy, oz = rng.uniform(0, sx), rng.uniform(0, sy), rng.uniform(0, sy)
        f = q[:n_free]
        if slab.x_periodic:
            ux = np.mod(f[:, 0] - ox, slab.length)
        else:
            ux = f[:, 0] - (slab.x_lo - 1.0 - sx - ox)
        uy = np.mod(f[:, 1] - oy, w)
        uz = np.mod(f[:, 2] - oz, w)
        ix = np.clip((ux // sx).astype(np.int64), 0, nx - 1)
        iy = np.clip((uy // sy).astype(np.int64), 0, ny - 1)
        iz = np.clip((uz // sy).astype(np.int64), 0, ny - 1)
        lx, ly, lz = ux - ix * sx, uy - iy * sy, uz - iz * sy  # position inside the cell
        cell = (ix * ny + iy) * ny + iz
        order = np.argsort(cell, kind="stable")
        counts = np.bincount(cell, minlength=ncell)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        # neighbour table of every particle (free and fixed) on the same grid, built once a
        # sweep: moves stay inside their cell, so the table stays valid for the whole sweep
        aux = q[n_free:]
        if slab.x_periodic:
            aix = (np.mod(aux[:, 0] - ox, slab.length) // sx).astype(np.int64)
        else:
            aix = ((aux[:, 0] - (slab.x_lo - 1.0 - sx - ox)) // sx).astype(np.int64)
        aiy = (np.mod(aux[:, 1] - oy, w) // sy).astype(np.int64)
        aiz = (np.mod(aux[:, 2] - oz, w) // sy).astype(np.int64)
        keep = (aix >= 0) & (aix < nx)
        acell = (np.clip(aix, 0, nx - 1) * ny + np.clip(aiy, 0, ny - 1)) * ny + np.clip(
            aiz, 0, ny - 1)
        all_cell = np.concatenate([cell, acell[keep]])
        all_idx = np.concatenate([np.arange(n_free), n_free + np.nonzero(keep)[0]])
        t_order = np.argsort(all_cell, kind="stable")
        t_counts = np.bincount(all_cell, minlength=ncell)
        t_start = np.concatenate([[0], np.cumsum(t_counts)[:-1]])
        table = np.full((ncell + 1, int(t_counts.max())), -1, dtype=np.int64)
        sc = all_cell[t_order]
        table[sc, np.arange(len(sc)) - t_start[sc]] = all_idx[t_order]
        tried = accepted = 0
        for colour in rng.permutation(8):
            cells = np.nonzero((colour_of == colour) & (counts > 0))[0]
            if cells.size == 0:
                continue
            idx = order[start[cells] + (rng.random(cells.size) * counts[cells]).astype(np.int64)]
            if jump:  # a uniformly random new place in the same cell (symmetric proposal)
                disp = rng.random((idx.size, 3)) * np.array([sx, sy, sy]) - np.stack(
                    [lx[idx], ly[idx], lz[idx]], axis=1)
            else:
                disp = rng.uniform(-step, step, (idx.size, 3))
            nlx, nly, nlz = lx[idx] + disp[:, 0], ly[idx] + disp[:, 1], lz[idx] + disp[:, 2]
            ok = ((nlx >= 0) & (nlx < sx) & (nly >= 0) & (nly < sy) & (nlz >= 0) & (nlz < sy))
            new = q[idx] + disp
            if slab.x_periodic:
                new[:, 0] = wrap_interval(new[:, 0], 0.0, slab.length)
            else:
                ok &= (new[:, 0] >= slab.x_lo) & (new[:, 0] < slab.x_hi)
            tried += idx.size
            if not ok.any():
                continue
            idx, new, disp = idx[ok], new[ok], disp[ok]
            for c in (1, 2):
                new[:, c] = wrap_interval(new[:, c], 0.0, w)
            nbx = ix[idx][:, None] + offsets[None, :, 0]
            nby = np.mod(iy[idx][:, None] + offsets[None, :, 1], ny)
            nbz = np.mod(iz[idx][:, None] + offsets[None, :, 2], ny)
            if slab.x_periodic:
                nb = (np.mod(nbx, nx) * ny + nby) * ny + nbz
            else:
                nb = np.where((nbx >= 0) & (nbx < nx), (nbx * ny + nby) * ny + nbz, ncell)
            members = table[nb].reshape(idx.size, -1)
            valid = (members >= 0) & (members != idx[:, None])
            dd = minimum_image(q[members] - new[:, None, :], box)
            r2 = np.einsum("ijk,ijk->ij", dd, dd)
            good = ~np.any(valid & (r2 < MIN_DISTANCE**2), axis=1)
            idx, new, disp = idx[good], new[good], disp[good]
            q[idx] = new
            lx[idx] += disp[:, 0]
            ly[idx] += disp[:, 1]
            lz[idx] += disp[:, 2]
            accepted += idx.size
        if jump:
            continue
        if tally is not None:
            tally.attempted += tried
            tally.accepted += accepted
        acc = accepted / max(tried, 1)
        if adapt:
            if acc > target + 0.05:
                step = min(step * 1.15, 0.5 * min(sx, sy))
            elif acc < target - 0.05:
                step = max(step / 1.15, 0.02)
    return slab.from_tree_coords(q[:n_free]), step, acc


def mirror_image(layer: np.ndarray, x_hi: float, x_lo: float, width: float,
                 rng: np.random.Generator) -> np.ndarray:
    """The fixed layer (centres in [x_hi, x_hi + 1)) mirrored to face the slab's upstream
    plane x_lo from below (centres in (x_lo - 1, x_lo]), randomly shifted in y and z."""
    img = np.array(layer, dtype=float).reshape(-1, 3)
    img[:, 0] = x_lo - (img[:, 0] - x_hi)
    img[:, 1] += rng.uniform(0, width)
    img[:, 2] += rng.uniform(0, width)
    for c in (1, 2):
        img[:, c] = wrap_interval(img[:, c], -0.5 * width, 0.5 * width)
    return img


def sample_slab(n: int, x_lo: float, x_hi: float, width: float, fixed_layer: np.ndarray | None,
                rng: np.random.Generator, sweeps: int, step: float = 0.3,
                obstacles: np.ndarray | None = None,
                periodic: bool | None = None, backend: str = "numpy") -> tuple[np.ndarray, float]:
    """n equilibrium hard spheres with centres in [x_lo, x_hi) x [-W/2, W/2)^2.

    ``fixed_layer``: the particles with centres in [x_hi, x_hi + 1) (held fixed; mirrored as
    the upstream image). ``periodic`` (default: no fixed layer given) samples the slab
    periodic in x instead (a bulk sample; the fixed layer is then ignored).
    ``obstacles``: further fixed particles to respect (never mirrored). ``backend``: of the
    Monte Carlo sweeps (:func:`mc_sweeps`). Returns (positions, tuned step).
    """
    layer = np.zeros((0, 3)) if fixed_layer is None else np.asarray(
        fixed_layer, dtype=float).reshape(-1, 3)
    extra = np.zeros((0, 3)) if obstacles is None else np.asarray(
        obstacles, dtype=float).reshape(-1, 3)
    if periodic is None:
        periodic = len(layer) == 0
    if periodic and x_hi - x_lo < 2 * _CELL_MIN:
        raise ValueError(f"a periodic slab must be at least {2 * _CELL_MIN:.3f} d long")
    slab = Slab(x_lo, x_hi, width, x_periodic=periodic)
    fixed = np.zeros((0, 3)) if periodic else np.concatenate(
        [layer, mirror_image(layer, x_hi, x_lo, width, rng)])
    fixed = np.concatenate([fixed, extra])
    pos = random_sequential_addition(n, slab, fixed, rng)
    pos, step, _ = mc_sweeps(pos, fixed, slab, sweeps, rng, step=step, backend=backend)
    return pos, step


def minimum_pair_distance(positions: np.ndarray, width: float) -> float:
    """Smallest centre distance (y, z periodic, x open); inf for fewer than two particles."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return math.inf
    lo, hi = p[:, 0].min(), p[:, 0].max()
    slab = Slab(lo, hi + 1.0, width, x_periodic=False)
    tree = slab.tree(p)
    d, _ = tree.query(slab.to_tree_coords(p), k=2)
    return float(d[:, 1].min())


# ---------------------------------------------------------------------------------------------
# structure of a slab of material (y, z periodic, x open): the checks of the inserted fluid


def slab_pair_counts(positions: np.ndarray, width: float, x_lo: float, x_hi: float,
                     edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Pair-distance histogram of the material with x in [x_lo, x_hi).

    Reference particles are those at least ``edges[-1]`` from both x ends (their shells lie
    wholly inside), partners are all particles. Returns (counts per bin, number of reference
    particles, number density of the region) with counts as (sum of weights, sum of squared
    weights): a pair with both ends reference particles counts twice.
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    p = p[(p[:, 0] >= x_lo) & (p[:, 0] < x_hi)]
    r_max = float(edges[-1])
    if r_max > 0.5 * width:
        raise ValueError(f"r_max = {r_max} exceeds half the width {0.5 * width}")
    rho = len(p) / ((x_hi - x_lo) * width**2)
    ref = (p[:, 0] >= x_lo + r_max) & (p[:, 0] < x_hi - r_max)
    slab = Slab(x_lo, x_hi, width, x_periodic=False)
    tree = slab.tree(p)
    q = slab.to_tree_coords(p)
    pairs = tree.query_pairs(r_max, output_type="ndarray")
    if len(pairs) == 0:
        z = np.zeros(len(edges) - 1)
        return (z, z.copy()), int(ref.sum()), rho
    d = minimum_image(q[pairs[:, 0]] - q[pairs[:, 1]], slab.box)
    r = np.sqrt((d * d).sum(axis=1))
    # each pair counts once for each end that is a reference particle
    wgt = ref[pairs[:, 0]].astype(float) + ref[pairs[:, 1]].astype(float)
    h, _ = np.histogram(r, bins=edges, weights=wgt)
    h2, _ = np.histogram(r, bins=edges, weights=wgt * wgt)
    return (h, h2), int(ref.sum()), rho


def rdf_from_counts(counts, n_ref: int, rho: float,
                    edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g(r) in each bin and its (Poisson) standard error, from :func:`slab_pair_counts`'
    (sum of weights, sum of squared weights); counts from several samples may be summed."""
    h, h2 = counts
    shell = 4.0 / 3.0 * np.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    ideal = n_ref * rho * shell
    return h / ideal, np.sqrt(np.maximum(h2, 1.0)) / ideal


def bin_average(fn, edges: np.ndarray, sub: int = 16) -> np.ndarray:
    """Shell-volume-weighted average of fn(r) over each bin (to compare with histograms);
    fn is called once, on every sub-point of every bin."""
    edges = np.asarray(edges, dtype=float)
    u = (np.arange(sub) + 0.5) / sub
    r = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * u[None, :]
    w = r * r
    f = np.asarray(fn(r.ravel()), dtype=float).reshape(r.shape)
    return (f * w).sum(axis=1) / w.sum(axis=1)


def contact_value_fit(g: np.ndarray, err: np.ndarray, edges: np.ndarray,
                      r_fit: float = 1.15) -> tuple[float, float]:
    """g(d+) by a weighted straight-line fit of ln g(r) over the bins in [d, r_fit),
    extrapolated to r = d. Returns (value, standard error). Bias on the PY g(r) itself with
    0.025 d bins: below 0.06 % for phi <= 0.3 (a straight line in g is biased low by the
    curvature: -1.5 % at phi = 0.3)."""
    c = 0.5 * (edges[1:] + edges[:-1])
    sel = (edges[:-1] >= 1.0 - 1e-12) & (edges[1:] <= r_fit + 1e-12) & (g > 0)
    x, y, s = c[sel] - 1.0, np.log(g[sel]), err[sel] / g[sel]
    w = 1.0 / s**2
    a = np.array([[w.sum(), (w * x).sum()], [(w * x).sum(), (w * x * x).sum()]])
    b = np.array([(w * y).sum(), (w * x * y).sum()])
    cov = np.linalg.inv(a)
    coef = cov @ b
    value = math.exp(coef[0])
    return float(value), float(value * math.sqrt(cov[0, 0]))
