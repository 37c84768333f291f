"""The 3Gamma reference's hard-sphere fluids: periodic-cube samples and their structure.

The 3Gamma parameters delta(phi), m(phi) (paper eqs 35-36, docs/model.md) are fitted to the
Voronoi volumes of equilibrium hard-sphere fluids. This module makes those fluids with the
project's one hard-sphere Monte Carlo chain (:func:`taichi_shock.domain.hard_spheres.mc_sweeps`,
on the periodic cube) and measures them:

* :func:`random_configuration` places N unit-diameter spheres in a periodic cube by random
  sequential addition (a valid start at low phi, then equilibrated by Monte Carlo).
* :class:`HardSphereMC` holds one cube's configuration and runs the chain on it;
  :meth:`HardSphereMC.compress_to` raises phi in small steps: rescale the box, push the few
  overlapping pairs apart, relax with MC sweeps; equilibration afterwards erases the route.
* :func:`contact_value` measures g(r -> d+) from pair distances, against
  :func:`~taichi_shock.domain.hard_spheres.carnahan_starling_contact`.
* :func:`bond_order` computes Steinhardt q6 and the ten Wolde-Frenkel solid-like fraction;
  :func:`is_crystalline` is the rejection test for metastable fluids at phi >= 0.494.
* :func:`voronoi_volumes` tessellates a periodic box with the engine's Voro++ binding.

Lengths are in particle diameters d; the box is the cube [0, L)^3, periodic on all axes.
Pure NumPy/SciPy: importing this module does not import Taichi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from taichi_shock.domain.hard_spheres import (
    MIN_DISTANCE,
    SPHERE_VOLUME,
    Slab,
    SweepStats,
    carnahan_starling_contact,
    mc_sweeps,
    random_sequential_addition,
)
from taichi_shock.engine.geometry import Box, minimum_image, wrap_interval

__all__ = ["SPHERE_VOLUME", "FREEZING_PHI", "CRYSTAL_SOLID_FRACTION", "SweepStats",
           "HardSphereMC", "BondOrder", "box_length", "random_configuration",
           "nearest_distances", "count_overlaps", "carnahan_starling_contact",
           "pair_distances", "radial_distribution", "contact_value", "bond_order",
           "is_crystalline", "fcc_lattice", "voronoi_volumes"]

FREEZING_PHI = 0.494
"""Hard-sphere freezing volume fraction; above it a fluid sample is metastable."""


def box_length(n: int, phi: float) -> float:
    """Side of the periodic cube holding n unit spheres at volume fraction phi."""
    return (n * SPHERE_VOLUME / phi) ** (1.0 / 3.0)


def _wrap(p: np.ndarray, box: float) -> np.ndarray:
    """Positions wrapped into the periodic cube [0, box)^3."""
    return wrap_interval(p, 0.0, box)


def _minimum_image(d: np.ndarray, box: float) -> np.ndarray:
    """Separations in the periodic cube of side ``box``, minimum image."""
    return minimum_image(d, Box.periodic_cube(box))


def random_configuration(n: int, phi: float, rng: np.random.Generator
                         ) -> tuple[np.ndarray, float]:
    """N non-overlapping unit spheres at phi by random sequential addition (phi <~ 0.25).

    :func:`~taichi_shock.domain.hard_spheres.random_sequential_addition` in the periodic
    cube. Returns (positions (n, 3) in [0, L), L).
    """
    box = box_length(n, phi)
    pos = random_sequential_addition(n, Slab.cube(box), np.zeros((0, 3)), rng)
    return _wrap(pos, box), box


def nearest_distances(positions: np.ndarray, box: float) -> np.ndarray:
    """Distance from each sphere to its nearest neighbour (minimum image)."""
    tree = cKDTree(_wrap(np.asarray(positions, float), box), boxsize=box)
    d, _ = tree.query(_wrap(np.asarray(positions, float), box), k=2)
    return d[:, 1]


def count_overlaps(positions: np.ndarray, box: float, diameter: float = 1.0) -> int:
    """Number of pairs closer than one diameter (0 for a valid configuration)."""
    tree = cKDTree(_wrap(np.asarray(positions, float), box), boxsize=box)
    pairs = tree.query_pairs(diameter * (1.0 - 1e-12), output_type="ndarray")
    return int(len(pairs))


class HardSphereMC:
    """Metropolis Monte Carlo of unit hard spheres in a periodic cube: the project's chain
    (:func:`~taichi_shock.domain.hard_spheres.mc_sweeps` on :meth:`Slab.cube
    <taichi_shock.domain.hard_spheres.Slab.cube>`), with this cube's state between calls.

    ``step`` is the half-width of the uniform trial displacement (per axis), in d, carried
    (and, with ``adapt``, tuned) between calls. ``backend``: of the chain, ``"numpy"`` or
    ``"taichi"`` (an initialised CPU runtime). ``stats`` counts the plain sweeps' trial moves.
    """

    def __init__(self, positions: np.ndarray, box: float, rng: np.random.Generator,
                 step: float = 0.1, backend: str = "numpy"):
        self.box = float(box)
        self.pos = _wrap(np.array(positions, dtype=np.float64), self.box)
        self.rng = rng
        self.step = float(step)
        self.backend = backend
        self.stats = SweepStats()
        if count_overlaps(self.pos, self.box):
            raise ValueError("the starting configuration has overlapping spheres")

    @property
    def n(self) -> int:
        return len(self.pos)

    @property
    def phi(self) -> float:
        return self.n * SPHERE_VOLUME / self.box ** 3

    def run(self, sweeps: int, adapt: bool = False, target: float = 0.4) -> float:
        """Run sweeps (every second one a jump to a random place in the particle's cell);
        with ``adapt`` tune ``step`` towards the target acceptance (use only while
        equilibrating). Returns the acceptance of this call's plain sweeps."""
        if sweeps <= 0:
            return 0.0
        att, acc = self.stats.attempted, self.stats.accepted
        self.pos, self.step, _ = mc_sweeps(self.pos, np.zeros((0, 3)), Slab.cube(self.box),
                                           int(sweeps), self.rng, step=self.step,
                                           adapt=adapt, target=target, backend=self.backend,
                                           tally=self.stats)
        tried = self.stats.attempted - att
        return (self.stats.accepted - acc) / tried if tried else 0.0

    def sweep(self) -> float:
        """One plain MC sweep; returns its acceptance fraction."""
        return self.run(1)

    def compress_to(self, phi: float, rate: float = 0.01, sweeps_between: int = 4,
                    max_push: int = 500) -> int:
        """Raise the volume fraction to ``phi``; returns the rounds used.

        Each round shrinks box and positions by a volume-fraction step of at most ``rate``
        (relative), pushes the few pairs that now overlap apart along their line of centres
        until none is left (a route, not a dynamics: it only needs to end valid), then runs
        ``sweeps_between`` adaptive MC sweeps. Equilibrate with :meth:`run` afterwards.
        """
        target_box = box_length(self.n, phi)
        rounds = 0
        while self.box > target_box * (1.0 + 1e-12):
            rounds += 1
            new_box = max(target_box, self.box / (1.0 + rate) ** (1.0 / 3.0))
            s = new_box / self.box
            self.pos = _wrap(self.pos * s, new_box)
            self.box = new_box
            self._push_apart(max_push)
            self.run(sweeps_between, adapt=True)
        self.box = target_box if rounds else self.box
        return rounds

    def _push_apart(self, max_iter: int, margin: float = 0.02) -> None:
        for _ in range(max_iter):
            tree = cKDTree(self.pos, boxsize=self.box)
            pairs = tree.query_pairs(MIN_DISTANCE, output_type="ndarray")
            if len(pairs) == 0:
                return
            d = _minimum_image(self.pos[pairs[:, 1]] - self.pos[pairs[:, 0]], self.box)
            r = np.sqrt((d * d).sum(axis=1))
            u = d / np.maximum(r, 1e-12)[:, None]
            push = 0.5 * (1.0 + margin - r)[:, None] * u
            disp = np.zeros_like(self.pos)
            np.add.at(disp, pairs[:, 1], push)
            np.add.at(disp, pairs[:, 0], -push)
            self.pos = _wrap(self.pos + disp, self.box)
        raise RuntimeError("could not remove overlaps after compression; lower the rate")


# ---------------------------------------------------------------------------------------------
# structure: g(contact) and bond-orientational order


def pair_distances(positions: np.ndarray, box: float, r_max: float) -> np.ndarray:
    """All pair distances below r_max (minimum image), each pair once."""
    p = _wrap(np.asarray(positions, float), box)
    tree = cKDTree(p, boxsize=box)
    pairs = tree.query_pairs(r_max, output_type="ndarray")
    d = _minimum_image(p[pairs[:, 0]] - p[pairs[:, 1]], box)
    return np.sqrt((d * d).sum(axis=1))


def radial_distribution(positions: np.ndarray, box: float, r_max: float = 2.5,
                        dr: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """g(r) at bin centres (r in d) from one configuration."""
    n = len(positions)
    r = pair_distances(positions, box, r_max)
    edges = np.arange(0.0, r_max + 0.5 * dr, dr)
    h, _ = np.histogram(r, bins=edges)
    shell = 4.0 / 3.0 * np.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    ideal = 0.5 * n * (n - 1) / box ** 3 * shell
    return 0.5 * (edges[1:] + edges[:-1]), h / ideal


def contact_value(configurations: list[np.ndarray], box: float, width: float = 0.06,
                  bins: int = 12) -> tuple[float, float]:
    """g(d+) and its standard error, from configurations in the same box.

    g(r) is histogrammed on [d, d + width) and ln g fitted by a straight line in r (weighted by
    the Poisson counts), extrapolated to r = d. The error is the spread between the
    configurations divided by sqrt(number of configurations).
    """
    edges = 1.0 + np.linspace(0.0, width, bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    shell = 4.0 / 3.0 * np.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    per = []
    tot = np.zeros(bins)
    for p in configurations:
        n = len(p)
        h, _ = np.histogram(pair_distances(p, box, edges[-1]), bins=edges)
        tot += h
        per.append(h / (0.5 * n * (n - 1) / box ** 3 * shell))

    def extrapolate(g, counts):
        ok = counts > 0
        if ok.sum() < 3:
            return float("nan")
        coef = np.polyfit(centres[ok] - 1.0, np.log(g[ok]), 1, w=np.sqrt(counts[ok]))
        return float(np.exp(coef[1]))

    n = len(configurations[0])
    ideal = len(configurations) * 0.5 * n * (n - 1) / box ** 3 * shell
    g0 = extrapolate(tot / ideal, tot)
    if len(per) > 1:
        each = []
        for g in per:
            each.append(extrapolate(g, g * ideal / len(configurations)))
        err = float(np.nanstd(each, ddof=1) / math.sqrt(len(each)))
    else:
        err = float("nan")
    return g0, err


def _spherical_harmonics_6(unit: np.ndarray) -> np.ndarray:
    """Y_6m(r_hat) for m = -6..6, shape (len(unit), 13), complex."""
    from scipy import special

    theta = np.arccos(np.clip(unit[:, 2], -1.0, 1.0))
    phi_az = np.arctan2(unit[:, 1], unit[:, 0])
    ms = np.arange(-6, 7)
    if hasattr(special, "sph_harm_y"):
        return special.sph_harm_y(6, ms[None, :], theta[:, None], phi_az[:, None])
    return special.sph_harm(ms[None, :], 6, phi_az[:, None], theta[:, None])  # pragma: no cover


@dataclass(frozen=True)
class BondOrder:
    q6_global: float
    """|sum over all bonds of Y_6m| normalised: ~N_b^-1/2 in a fluid, 0.575 in FCC."""
    q6_mean: float
    """Mean of the per-particle q6."""
    solid_fraction: float
    """Fraction of solid-like spheres (>= 7 neighbours with normalised q6 dot product > 0.7)."""


def bond_order(positions: np.ndarray, box: float, r_cut: float = 1.4,
               dot_threshold: float = 0.7, min_connections: int = 7) -> BondOrder:
    """Steinhardt q6 order and the ten Wolde-Frenkel solid-like fraction.

    Neighbours are spheres closer than ``r_cut`` (1.4 d: the first minimum of g(r) in the dense
    fluid). A sphere is solid-like when at least ``min_connections`` of its neighbours j have
    Re(q6(i).q6(j)*) / (|q6(i)| |q6(j)|) > ``dot_threshold``.
    """
    p = _wrap(np.asarray(positions, float), box)
    n = len(p)
    tree = cKDTree(p, boxsize=box)
    pairs = tree.query_pairs(r_cut, output_type="ndarray")
    d = _minimum_image(p[pairs[:, 1]] - p[pairs[:, 0]], box)
    unit = d / np.linalg.norm(d, axis=1)[:, None]
    y = _spherical_harmonics_6(unit)
    # Y_lm(-r) = (-1)^l Y_lm(r) = Y_lm(r) for l = 6: both ends of a bond get the same term
    qlm = np.zeros((n, 13), dtype=complex)
    np.add.at(qlm, pairs[:, 0], y)
    np.add.at(qlm, pairs[:, 1], y)
    nb = np.bincount(pairs.ravel(), minlength=n).astype(float)
    has = nb > 0
    qlm[has] /= nb[has, None]
    norm = np.sqrt((np.abs(qlm) ** 2).sum(axis=1))
    q6 = np.sqrt(4.0 * np.pi / 13.0) * norm
    qhat = np.zeros_like(qlm)
    qhat[has] = qlm[has] / norm[has, None]
    dots = np.real((qhat[pairs[:, 0]] * np.conj(qhat[pairs[:, 1]])).sum(axis=1))
    strong = dots > dot_threshold
    conn = np.bincount(pairs[strong].ravel(), minlength=n)
    total = y.sum(axis=0) / max(len(pairs), 1)
    q6_global = float(np.sqrt(4.0 * np.pi / 13.0 * (np.abs(total) ** 2).sum()))
    return BondOrder(q6_global=q6_global, q6_mean=float(q6[has].mean()) if has.any() else 0.0,
                     solid_fraction=float(np.mean(conn >= min_connections)))


CRYSTAL_SOLID_FRACTION = 0.2
"""Rejection threshold on the solid-like fraction. An equilibrium fluid at phi <= 0.55 has a
few per cent solid-like spheres (thermal fluctuations); FCC/HCP/random-stacked crystal has
nearly all of them; a growing nucleus raises the fraction well past 0.2 before the sample looks
ordered in g(r)."""


def is_crystalline(order: BondOrder, threshold: float = CRYSTAL_SOLID_FRACTION) -> bool:
    """True when a sample has crystallised (solid-like fraction above ``threshold``)."""
    return order.solid_fraction > threshold


def fcc_lattice(cells: int, phi: float) -> tuple[np.ndarray, float]:
    """An FCC crystal of 4 cells^3 unit spheres at volume fraction phi (a test reference)."""
    n = 4 * cells ** 3
    box = box_length(n, phi)
    a = box / cells
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*(np.arange(cells),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    pos = ((g[:, None, :] + basis[None, :, :]).reshape(-1, 3) + 0.25) * a
    return _wrap(pos, box), box


# ---------------------------------------------------------------------------------------------
# Voronoi volumes in the periodic box


def voronoi_volumes(positions: np.ndarray, box: float) -> np.ndarray:
    """Voronoi cell volumes (d^3) in the periodic cube, through the engine's Voro++ binding."""
    from taichi_shock.domain.voronoi.host import HostVoronoi

    b = (0.0, float(box))
    return HostVoronoi().volumes(_wrap(np.asarray(positions, float), box), (b, b, b),
                                 periodic=(True, True, True))
