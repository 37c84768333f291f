"""Plane and ensemble averages in streamwise slabs (paper section III A-B, eqs 25-30).

The domain [x_in, x_out] is cut into slabs 5 d wide (:class:`Slabs`). Samples are stored as in
the run file's ``/samples`` group: all sampled particles concatenated, sample l owning rows
``offset[l]:offset[l+1]``.

* plane average (eq 25): over the particles in a slab at one time -> shape (L, n_slabs)
* ensemble average (eq 26): over slabs and all L times, sum over particles / total count
* volume fraction by counting (eq 27): phi_plane = V_p N_l / V_slab, <phi> = V_p <N> / V_slab
* volume fraction from Voronoi volumes (eq 28), for comparison only
* Voronoi volume fraction: ensemble mean and variance about it (eqs 29-30)

Slabs with no particles give NaN (never a silent zero). Lengths in d, V_p = pi/6 d^3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from taichi_shock.engine.geometry import SPHERE_VOLUME as PARTICLE_VOLUME

SLAB_WIDTH = 5.0
"""The paper's slab width, in particle diameters."""


@dataclass(frozen=True)
class Slabs:
    """Streamwise slabs: ``edges`` (n+1,) in d, transverse cross-section ``area`` in d^2."""

    edges: np.ndarray
    area: float

    @classmethod
    def uniform(cls, x_in: float, x_out: float, area: float,
                width: float = SLAB_WIDTH) -> Slabs:
        """Slabs of ``width`` from x_in; the last one is cut at x_out if it does not fit."""
        if not x_out > x_in or width <= 0 or area <= 0:
            raise ValueError(f"bad slabs: x in [{x_in}, {x_out}], width {width}, area {area}")
        n = max(1, int(math.ceil((x_out - x_in) / width - 1e-9)))
        edges = x_in + width * np.arange(n + 1, dtype=float)
        edges[-1] = x_out
        return cls(edges, float(area))

    @property
    def n(self) -> int:
        return len(self.edges) - 1

    @property
    def centres(self) -> np.ndarray:
        return 0.5 * (self.edges[1:] + self.edges[:-1])

    @property
    def widths(self) -> np.ndarray:
        return np.diff(self.edges)

    @property
    def volumes(self) -> np.ndarray:
        return self.widths * self.area

    def index(self, x: np.ndarray) -> np.ndarray:
        """Slab of each x; -1 outside [edges[0], edges[-1]] (x_out itself is in the last)."""
        x = np.asarray(x, dtype=float)
        i = np.searchsorted(self.edges, x, side="right") - 1
        i[x == self.edges[-1]] = self.n - 1
        i[(x < self.edges[0]) | (x > self.edges[-1])] = -1
        return i


def sample_index(offset: np.ndarray) -> np.ndarray:
    """Sample number of each row from the offsets (L+1,)."""
    offset = np.asarray(offset, dtype=np.int64)
    return np.repeat(np.arange(len(offset) - 1), np.diff(offset))


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.full(np.shape(num), np.nan)
    np.divide(num, den, out=out, where=den > 0)
    return out


def slab_counts(x: np.ndarray, offset: np.ndarray, slabs: Slabs) -> np.ndarray:
    """N_l per slab and sample, shape (L, n_slabs)."""
    s = slabs.index(x)
    l = sample_index(offset)
    ok = s >= 0
    L = len(offset) - 1
    return np.bincount(l[ok] * slabs.n + s[ok], minlength=L * slabs.n).reshape(L, slabs.n)


def plane_average(values: np.ndarray, x: np.ndarray, offset: np.ndarray,
                  slabs: Slabs) -> np.ndarray:
    """Eq 25: mean of ``values`` over the particles of each slab at each sample time.

    ``values`` (M,) or (M, k); returns (L, n_slabs) or (L, n_slabs, k), NaN where empty.
    """
    v = np.asarray(values, dtype=float)
    s = slabs.index(x)
    l = sample_index(offset)
    ok = s >= 0
    L = len(offset) - 1
    key = l[ok] * slabs.n + s[ok]
    cnt = np.bincount(key, minlength=L * slabs.n).reshape(L, slabs.n)
    if v.ndim == 1:
        tot = np.bincount(key, weights=v[ok], minlength=L * slabs.n).reshape(L, slabs.n)
        return _ratio(tot, cnt)
    out = np.empty((L, slabs.n, v.shape[1]))
    for j in range(v.shape[1]):
        tot = np.bincount(key, weights=v[ok, j], minlength=L * slabs.n).reshape(L, slabs.n)
        out[:, :, j] = _ratio(tot, cnt)
    return out


def slab_sums(values: np.ndarray, x: np.ndarray,
              slabs: Slabs) -> tuple[np.ndarray, np.ndarray]:
    """(sum of ``values`` per slab, (n_slabs,) or (n_slabs, k); particle count per slab) over
    the rows inside the slabs: the parts of an ensemble average, to add up block by block."""
    v = np.asarray(values, dtype=float)
    s = slabs.index(x)
    ok = s >= 0
    cnt = np.bincount(s[ok], minlength=slabs.n)
    if v.ndim == 1:
        return np.bincount(s[ok], weights=v[ok], minlength=slabs.n), cnt
    return np.stack([np.bincount(s[ok], weights=v[ok, j], minlength=slabs.n)
                     for j in range(v.shape[1])], axis=1), cnt


def ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, NaN where den is 0 (den broadcast against num's trailing axes)."""
    den = np.asarray(den)
    if np.ndim(num) > den.ndim:
        den = den.reshape(den.shape + (1,) * (np.ndim(num) - den.ndim))
    return _ratio(num, np.broadcast_to(den, np.shape(num)))


def ensemble_average(values: np.ndarray, x: np.ndarray, slabs: Slabs) -> np.ndarray:
    """Eq 26: sum over all samples' particles in a slab divided by their total number.

    ``values`` (M,) or (M, k); returns (n_slabs,) or (n_slabs, k), NaN where empty.
    """
    return ratio(*slab_sums(values, x, slabs))


def volume_fractions_of_counts(counts: np.ndarray,
                               slabs: Slabs) -> tuple[np.ndarray, np.ndarray]:
    """Eq 27 from the counts N_l per sample and slab (L, n_slabs): (the plane values
    V_p N_l / V_slab, shape (L, n_slabs); the ensemble <phi> = V_p <N> / V_slab)."""
    return (PARTICLE_VOLUME * counts / slabs.volumes[None, :],
            PARTICLE_VOLUME * counts.mean(axis=0) / slabs.volumes)


def plane_volume_fraction(x: np.ndarray, offset: np.ndarray, slabs: Slabs) -> np.ndarray:
    """Eq 27 (left): V_p N_l / V_slab per sample and slab, shape (L, n_slabs)."""
    return volume_fractions_of_counts(slab_counts(x, offset, slabs), slabs)[0]


def ensemble_volume_fraction(x: np.ndarray, offset: np.ndarray, slabs: Slabs) -> np.ndarray:
    """Eq 27 (right): <phi> = V_p <N> / V_slab, <N> the mean count over the L samples."""
    return volume_fractions_of_counts(slab_counts(x, offset, slabs), slabs)[1]


def harmonic_volume_fraction(phi_v: np.ndarray, x: np.ndarray, slabs: Slabs) -> np.ndarray:
    """Eq 28: (sum N_l) / (sum 1/phi_v) - the Voronoi-volume estimate of <phi>.

    Equal to eq 27 only when the slab's Voronoi cells exactly fill it; kept for comparison.
    """
    inv, cnt = slab_sums(1.0 / np.asarray(phi_v, float), x, slabs)
    return _ratio(cnt.astype(float), inv)


def voronoi_statistics(phi_v: np.ndarray, x: np.ndarray,
                       slabs: Slabs) -> tuple[np.ndarray, np.ndarray]:
    """Eqs 29-30: ensemble mean <phi_v> and variance <phi_v'^2> about it, per slab."""
    phi_v = np.asarray(phi_v, dtype=float)
    mean = ensemble_average(phi_v, x, slabs)
    return mean, ratio(*slab_sums((phi_v - mean[np.clip(slabs.index(x), 0, None)]) ** 2,
                                  x, slabs))
