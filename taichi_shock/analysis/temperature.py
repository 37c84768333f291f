"""Granular temperature (paper section III C, eqs 31-32 as corrected in docs/model.md section 8).

    T_j(x) = < (v_j - <v_j>(x_i))^2 >       ensemble average over the particles of a slab
    T      = (T_1 + T_2 + T_3) / 3
    shares = T_j / (3 T)                     (sum to 1, Fig. 18)

The mean velocity is not a slab constant: behind the shock <v_x> changes by a large fraction of
itself across one 5 d slab, and a slab-constant mean would add (slope * 5 d)^2 / 12 of spurious
"temperature". As the paper does ("an interpolating polynomial"), each component's mean is a
smooth fit of x, here a cubic least-squares B-spline with knots every 1 d (``KNOT_SPACING``),
fitted to all particles of all samples (:class:`MeanProfileFit`), and every particle's
fluctuation is taken about the fit evaluated at its own x. The same fit is used for the
transverse components (their mean is ~0; the fit then costs nothing and treats the three
alike).

Every estimate here reads its particles as *blocks*: a callable returning a fresh iterator of
``(x, velocity)`` arrays, read once per pass (two or three passes), so a run of 10^8 sampled
particle rows is analysed in the memory of one block. The plain functions take the arrays
themselves (one block).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from taichi_shock.analysis.averages import Slabs, _ratio, ratio, slab_sums

KNOT_SPACING = 1.0
"""Default spacing of the spline's interior knots, in d. Behind the shock <v_x> falls by
(rho_e/rho_p)(u0 - ue) while the shock crosses the particle (about 1 d): knots 5 d apart cannot
follow that drop and its misfit leaks into T of the slabs on both sides (and rings upstream);
1 d knots follow it. With millions of particle rows the extra freedom absorbs a negligible part
of the fluctuations (about T * knots per slab / particles per slab)."""

Blocks = Callable[[], Iterable[tuple[np.ndarray, np.ndarray]]]
"""A callable returning a fresh iterator of ``(x (M,), values (M,) or (M, m))`` blocks."""


def _one_block(x: np.ndarray, v: np.ndarray) -> Blocks:
    return lambda: iter([(x, v)])


def _in_slabs(blocks: Blocks, slabs: Slabs) -> Iterator[tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]]:
    """(x, values, slab index) of each block's rows inside the slabs."""
    for x, v in blocks():
        x = np.asarray(x, dtype=float)
        v = np.asarray(v, dtype=float)
        s = slabs.index(x)
        ok = s >= 0
        yield x[ok], v[ok], s[ok]


class MeanProfileFit:
    """Least-squares B-spline of degree ``k`` of the mean of v(x) (one or several components)
    through every particle row, accumulated block by block.

    Interior knots every ``knot_spacing`` d from the first slab edge (``None``: at the slab
    edges), inside the data's x range, dropping any that would leave fewer than
    ``min_points`` rows between consecutive knots (Schoenberg-Whitney). The fit solves the
    normal equations B^T B c = B^T v, summed over the blocks (B-splines on these knots are
    well conditioned; a direct least-squares solve agrees to ~1e-12 of the profile). Falls
    back to a lower degree if the system is singular, and to the mean if the data are too
    few. Each result is held constant beyond the data's x range (no extrapolation).
    """

    def __init__(self, slabs: Slabs, k: int = 3, min_points: int = 8,
                 knot_spacing: float | None = KNOT_SPACING):
        self.k, self.min_points = k, min_points
        if knot_spacing:
            self.candidates = np.arange(slabs.edges[0], slabs.edges[-1] + 0.5 * knot_spacing,
                                        knot_spacing)
        else:
            self.candidates = np.asarray(slabs.edges, dtype=float)

    def fit(self, blocks: Blocks) -> list[Callable]:
        """One callable x -> mean per component of the blocks' values."""
        n, lo, hi, m = 0, np.inf, -np.inf, None
        hist = np.zeros(len(self.candidates) + 1, dtype=np.int64)
        vsum = None
        for x, v in blocks():  # pass 1: the rows' x range and their counts between knots
            x = np.asarray(x, dtype=float)
            v = np.asarray(v, dtype=float).reshape(len(x), -1)
            m = v.shape[1]
            if x.size == 0:
                continue
            n += x.size
            lo, hi = min(lo, float(x.min())), max(hi, float(x.max()))
            hist += np.bincount(np.searchsorted(self.candidates, x, side="right"),
                                minlength=len(hist))
            vsum = v.sum(axis=0) if vsum is None else vsum + v.sum(axis=0)
        if n == 0:
            raise ValueError("no particles to fit a mean profile to")
        if hi - lo <= 0 or n < self.k + 1:
            return [_Constant(c) for c in vsum / n]
        below = np.cumsum(hist)[:-1]  # below[j]: rows with x < candidates[j]
        for deg in range(self.k, -1, -1):
            t = self._knots(below, n, lo, hi, deg, max(self.min_points, deg + 1))
            nc = len(t) - deg - 1
            gram = np.zeros((nc, nc))
            rhs = np.zeros((nc, m))
            for x, v in blocks():  # pass 2: the normal equations
                x = np.asarray(x, dtype=float)
                if x.size == 0:
                    continue
                b = BSpline.design_matrix(x, t, deg)
                gram += (b.T @ b).toarray()
                rhs += b.T @ np.asarray(v, dtype=float).reshape(len(x), -1)
            try:
                coef = cho_solve(cho_factor(gram), rhs)
            except (LinAlgError, ValueError):
                continue
            if not np.all(np.isfinite(coef)):
                continue
            return [_Clamped(BSpline(t, coef[:, j], deg), lo, hi) for j in range(m)]
        raise RuntimeError("could not fit a mean velocity profile")

    def _knots(self, below: np.ndarray, n: int, lo: float, hi: float, k: int,
               min_points: int) -> np.ndarray:
        """Clamped knots on [lo, hi] with interior knots at the candidates inside it."""
        inside = (self.candidates > lo) & (self.candidates < hi)
        kept: list[tuple[float, int]] = []  # (knot, rows with x below it)
        last_below = 0  # no rows below lo
        for e, b in zip(self.candidates[inside], below[inside], strict=True):
            if b - last_below >= min_points and n - b >= min_points:
                kept.append((float(e), int(b)))
                last_below = int(b)
        # the final interval must also be populated: drop trailing knots until it is
        while kept and n - kept[-1][1] < min_points:
            kept.pop()
        knots = [e for e, _ in kept]
        return np.concatenate([[lo] * (k + 1), knots, [hi] * (k + 1)])


def smooth_mean_profile(x: np.ndarray, v: np.ndarray, slabs: Slabs, k: int = 3,
                        min_points: int = 8, knot_spacing: float | None = KNOT_SPACING):
    """Least-squares cubic B-spline of v(x) through all particles (:class:`MeanProfileFit`);
    returns a callable x -> mean v."""
    x = np.asarray(x, dtype=float)
    return MeanProfileFit(slabs, k, min_points, knot_spacing).fit(
        _one_block(x, np.asarray(v, dtype=float)))[0]


class _Clamped:
    def __init__(self, spl: BSpline, lo: float, hi: float):
        self.spl, self.lo, self.hi = spl, lo, hi

    def __call__(self, q):
        return self.spl(np.clip(np.asarray(q, dtype=float), self.lo, self.hi))


class _Constant:
    def __init__(self, c: float):
        self.c = float(c)

    def __call__(self, q):
        return np.full(np.shape(q), self.c)


@dataclass(frozen=True)
class GranularTemperature:
    components: np.ndarray
    """T_x, T_y, T_z per slab, shape (n_slabs, 3)."""
    counts: np.ndarray
    """particles per slab, all samples together."""
    mean_fits: tuple
    """the three mean-velocity fits (callables of x)."""

    @property
    def total(self) -> np.ndarray:
        """T = (T_x + T_y + T_z) / 3."""
        return self.components.mean(axis=1)

    @property
    def shares(self) -> np.ndarray:
        """T_j / (3 T), shape (n_slabs, 3); each row sums to 1."""
        return _ratio(self.components, 3.0 * self.total[:, None])


def _slab_means(blocks: Blocks, slabs: Slabs) -> np.ndarray:
    """Ensemble mean of each velocity component per slab, shape (n_slabs, 3)."""
    tot = np.zeros((slabs.n, 3))
    cnt = np.zeros(slabs.n, dtype=np.int64)
    for x, v in blocks():
        t, c = slab_sums(v, x, slabs)
        tot += t
        cnt += c
    return ratio(tot, cnt)


def _slab_lookup(slabs: Slabs, values: np.ndarray) -> Callable:
    def fit(q):
        return values[np.clip(slabs.index(np.asarray(q, float)), 0, slabs.n - 1)]
    return fit


def _about(blocks: Blocks, slabs: Slabs, mean_of: Callable, fits) -> GranularTemperature:
    """T_j per slab: the mean square of v_j - mean_of(j, x, slab) over the blocks' rows."""
    sq = np.zeros((slabs.n, 3))
    cnt = np.zeros(slabs.n, dtype=np.int64)
    for x, v, s in _in_slabs(blocks, slabs):
        cnt += np.bincount(s, minlength=slabs.n)
        for j in range(3):
            sq[:, j] += np.bincount(s, weights=(v[:, j] - mean_of(j, x, s)) ** 2,
                                    minlength=slabs.n)
    return GranularTemperature(_ratio(sq, cnt[:, None].astype(float)), cnt, tuple(fits))


def temperature_of_blocks(blocks: Blocks, slabs: Slabs, smooth: bool = True,
                          knot_spacing: float | None = KNOT_SPACING) -> GranularTemperature:
    """Ensemble granular temperature per slab about the smooth mean profile (or, with
    ``smooth=False``, about the slab ensemble mean: the naive estimate, for comparison),
    from ``(x, velocity)`` blocks (three passes)."""
    if smooth:
        fits = MeanProfileFit(slabs, knot_spacing=knot_spacing).fit(
            lambda: ((x, v) for x, v, _ in _in_slabs(blocks, slabs)))
        return _about(blocks, slabs, lambda j, x, s: fits[j](x), fits)
    means = _slab_means(blocks, slabs)
    fits = [_slab_lookup(slabs, means[:, j]) for j in range(3)]
    return _about(blocks, slabs, lambda j, x, s: means[s, j], fits)


def granular_temperature(x: np.ndarray, velocity: np.ndarray, slabs: Slabs,
                         smooth: bool = True,
                         knot_spacing: float | None = KNOT_SPACING) -> GranularTemperature:
    """:func:`temperature_of_blocks` of the arrays themselves."""
    return temperature_of_blocks(_one_block(x, velocity), slabs, smooth, knot_spacing)


def temperature_peak(temperature: np.ndarray, centres: np.ndarray,
                     x_min: float = 0.0) -> tuple[float, float]:
    """(T_peak, x_peak) of a profile, searched downstream of ``x_min`` (the shock at 0): the
    scaling of the paper's Figs. 14, 20, 23."""
    t = np.where(np.asarray(centres) >= x_min, temperature, np.nan)
    if np.all(np.isnan(t)):
        return float("nan"), float("nan")
    i = int(np.nanargmax(t))
    return float(temperature[i]), float(centres[i])


def slab_polynomial_mean(centres: np.ndarray, mean: np.ndarray):
    """The paper's detrending (section III C): an interpolating polynomial through the
    ensemble-averaged <v_x> at the slab centres, slab by slab: in each slab the quadratic
    through its own centre value and its two neighbours' (one-sided at the ends, linear where
    only two slabs have data). Returns a callable (x, slab index) -> mean v_x."""
    c = np.asarray(centres, dtype=float)
    m = np.asarray(mean, dtype=float)
    ok = np.nonzero(np.isfinite(m))[0]
    n = len(c)
    coef = np.full((n, 3), np.nan)  # a + b (x - c_i) + q (x - c_i)^2 in slab i
    for i in range(n):
        if ok.size == 0:
            break
        j = int(np.clip(np.searchsorted(ok, i), 0, ok.size - 1))
        lo = int(np.clip(j - 1, 0, max(ok.size - 3, 0)))
        pts = ok[lo:lo + 3]
        x0 = c[pts] - c[i]
        deg = min(2, len(pts) - 1)
        p = np.polyfit(x0, m[pts], deg)  # exact through the points (interpolating)
        coef[i, :] = np.concatenate([np.zeros(2 - deg), p])[::-1]

    def fit(x, slab):
        x = np.asarray(x, dtype=float)
        slab = np.asarray(slab)
        dx = x - c[slab]
        a, b, q = coef[slab, 0], coef[slab, 1], coef[slab, 2]
        return a + b * dx + q * dx * dx

    return fit


def paper_temperature_of_blocks(blocks: Blocks, slabs: Slabs,
                                means: np.ndarray | None = None) -> GranularTemperature:
    """Granular temperature as the paper defines it (eqs 31-32, section III C): T_1 about an
    interpolating polynomial fitted slab by slab to the ensemble-averaged <v_x>(x)
    (:func:`slab_polynomial_mean`), evaluated at each particle's x; T_2 and T_3 about the slab
    ensemble means of v_y and v_z (two passes over the blocks). The project's default,
    :func:`temperature_of_blocks`, detrends all three by a 1 d-knot spline instead; the two
    differ where <v_x> changes within a slab faster than a quadratic through the slab means
    follows (at the shock). ``means``: the slab ensemble means of v (n_slabs, 3), when the
    caller has them already (one pass fewer)."""
    means = _slab_means(blocks, slabs) if means is None else np.asarray(means, dtype=float)
    poly = slab_polynomial_mean(slabs.centres, means[:, 0])

    def fit_x(q):
        q = np.asarray(q, dtype=float)
        return poly(q, np.clip(slabs.index(q), 0, slabs.n - 1))

    fits = [fit_x] + [_slab_lookup(slabs, means[:, j]) for j in (1, 2)]
    return _about(blocks, slabs,
                  lambda j, x, s: poly(x, s) if j == 0 else means[s, j], fits)


def paper_temperature(x: np.ndarray, velocity: np.ndarray, slabs: Slabs) -> GranularTemperature:
    """:func:`paper_temperature_of_blocks` of the arrays themselves."""
    return paper_temperature_of_blocks(_one_block(x, velocity), slabs)
