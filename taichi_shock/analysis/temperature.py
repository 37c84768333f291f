"""Granular temperature (paper section III C, eqs 31-32 as corrected in docs/model.md section 8).

    T_j(x) = < (v_j - <v_j>(x_i))^2 >       ensemble average over the particles of a slab
    T      = (T_1 + T_2 + T_3) / 3
    shares = T_j / (3 T)                     (sum to 1, Fig. 18)

The mean velocity is not a slab constant: behind the shock <v_x> changes by a large fraction of
itself across one 5 d slab, and a slab-constant mean would add (slope * 5 d)^2 / 12 of spurious
"temperature". As the paper does ("an interpolating polynomial"), each component's mean is a
smooth fit of x, here a cubic least-squares B-spline with knots every 1 d (``KNOT_SPACING``),
fitted to all particles of all samples (:func:`smooth_mean_profile`), and every particle's
fluctuation is taken about the fit evaluated at its own x. The same fit is used for the
transverse components (their mean is ~0; the fit then costs nothing and treats the three
alike).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_lsq_spline

from taichi_shock.analysis.averages import Slabs, _ratio

KNOT_SPACING = 1.0
"""Default spacing of the spline's interior knots, in d. Behind the shock <v_x> falls by
(rho_e/rho_p)(u0 - ue) while the shock crosses the particle (about 1 d): knots 5 d apart cannot
follow that drop and its misfit leaks into T of the slabs on both sides (and rings upstream);
1 d knots follow it. With millions of particle rows the extra freedom absorbs a negligible part
of the fluctuations (about T * knots per slab / particles per slab)."""


def _knots(xs: np.ndarray, candidates: np.ndarray, k: int, min_points: int) -> np.ndarray:
    """Clamped knots on [xs[0], xs[-1]] with interior knots at the candidates, dropping any
    that would leave fewer than ``min_points`` data between consecutive knots
    (Schoenberg-Whitney)."""
    lo, hi = xs[0], xs[-1]
    cand = candidates[(candidates > lo) & (candidates < hi)]
    kept = []
    last = lo
    for e in cand:
        n_left = np.searchsorted(xs, e) - np.searchsorted(xs, last)
        n_right = len(xs) - np.searchsorted(xs, e)
        if n_left >= min_points and n_right >= min_points:
            kept.append(e)
            last = e
    # the final interval must also be populated: drop trailing knots until it is
    while kept and len(xs) - np.searchsorted(xs, kept[-1]) < min_points:
        kept.pop()
    return np.concatenate([[lo] * (k + 1), kept, [hi] * (k + 1)])


def smooth_mean_profile(x: np.ndarray, v: np.ndarray, slabs: Slabs, k: int = 3,
                        min_points: int = 8, knot_spacing: float | None = KNOT_SPACING):
    """Least-squares cubic B-spline of v(x) through all particles, interior knots every
    ``knot_spacing`` d from the first slab edge (``None``: at the slab edges).

    Returns a callable x -> mean v; outside the data's x range it is held constant at the end
    values (no extrapolation). Falls back to lower degree if the data are too few.
    """
    x = np.asarray(x, dtype=float)
    v = np.asarray(v, dtype=float)
    order = np.argsort(x, kind="stable")
    xs, vs = x[order], v[order]
    if xs.size == 0:
        raise ValueError("no particles to fit a mean profile to")
    if xs[-1] - xs[0] <= 0 or xs.size < k + 1:
        c = float(vs.mean())
        return lambda q: np.full(np.shape(q), c)
    if knot_spacing:
        cand = np.arange(slabs.edges[0], slabs.edges[-1] + 0.5 * knot_spacing, knot_spacing)
    else:
        cand = slabs.edges
    for deg in range(k, -1, -1):
        t = _knots(xs, cand, deg, max(min_points, deg + 1))
        try:
            spl = make_lsq_spline(xs, vs, t, k=deg)
        except (np.linalg.LinAlgError, ValueError):
            continue
        lo, hi = xs[0], xs[-1]
        return _Clamped(spl, lo, hi)
    raise RuntimeError("could not fit a mean velocity profile")


class _Clamped:
    def __init__(self, spl: BSpline, lo: float, hi: float):
        self.spl, self.lo, self.hi = spl, lo, hi

    def __call__(self, q):
        return self.spl(np.clip(np.asarray(q, dtype=float), self.lo, self.hi))


@dataclass(frozen=True)
class GranularTemperature:
    components: np.ndarray
    """T_x, T_y, T_z per slab, shape (n_slabs, 3)."""
    counts: np.ndarray
    """particles per slab, all samples together."""
    mean_fits: tuple
    """the three smooth mean-velocity fits (callables of x)."""

    @property
    def total(self) -> np.ndarray:
        """T = (T_x + T_y + T_z) / 3."""
        return self.components.mean(axis=1)

    @property
    def shares(self) -> np.ndarray:
        """T_j / (3 T), shape (n_slabs, 3); each row sums to 1."""
        return _ratio(self.components, 3.0 * self.total[:, None])


def granular_temperature(x: np.ndarray, velocity: np.ndarray, slabs: Slabs,
                         smooth: bool = True,
                         knot_spacing: float | None = KNOT_SPACING) -> GranularTemperature:
    """Ensemble granular temperature per slab about the smooth mean profile (or, with
    ``smooth=False``, about the slab ensemble mean: the naive estimate, for comparison)."""
    x = np.asarray(x, dtype=float)
    vel = np.asarray(velocity, dtype=float)
    s = slabs.index(x)
    ok = s >= 0
    x, vel, s = x[ok], vel[ok], s[ok]
    cnt = np.bincount(s, minlength=slabs.n)
    comps = np.empty((slabs.n, 3))
    fits = []
    for j in range(3):
        if smooth:
            fit = smooth_mean_profile(x, vel[:, j], slabs, knot_spacing=knot_spacing)
            mean_i = fit(x)
        else:
            mean_slab = _ratio(np.bincount(s, weights=vel[:, j], minlength=slabs.n), cnt)
            mean_i = mean_slab[s]

            def fit(q, m=mean_slab):
                return m[np.clip(slabs.index(np.asarray(q, float)), 0, slabs.n - 1)]
        fits.append(fit)
        comps[:, j] = _ratio(np.bincount(s, weights=(vel[:, j] - mean_i) ** 2,
                                         minlength=slabs.n), cnt)
    return GranularTemperature(comps, cnt, tuple(fits))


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


def paper_temperature(x: np.ndarray, velocity: np.ndarray, slabs: Slabs) -> GranularTemperature:
    """Granular temperature as the paper defines it (eqs 31-32, section III C): T_1 about an
    interpolating polynomial fitted slab by slab to the ensemble-averaged <v_x>(x)
    (:func:`slab_polynomial_mean`), evaluated at each particle's x; T_2 and T_3 about the slab
    ensemble means of v_y and v_z. The project's default, :func:`granular_temperature`,
    detrends all three by a 1 d-knot spline instead; the two differ where <v_x> changes
    within a slab faster than a quadratic through the slab means follows (at the shock)."""
    x = np.asarray(x, dtype=float)
    vel = np.asarray(velocity, dtype=float)
    s = slabs.index(x)
    ok = s >= 0
    x, vel, s = x[ok], vel[ok], s[ok]
    cnt = np.bincount(s, minlength=slabs.n)
    means = [_ratio(np.bincount(s, weights=vel[:, j], minlength=slabs.n), cnt) for j in range(3)]
    poly = slab_polynomial_mean(slabs.centres, means[0])
    comps = np.empty((slabs.n, 3))
    fits = []
    for j in range(3):
        if j == 0:
            mean_i = poly(x, s)

            def fit(q, p=poly):
                q = np.asarray(q, dtype=float)
                return p(q, np.clip(slabs.index(q), 0, slabs.n - 1))
        else:
            mean_i = means[j][s]

            def fit(q, m=means[j]):
                return m[np.clip(slabs.index(np.asarray(q, float)), 0, slabs.n - 1)]
        fits.append(fit)
        comps[:, j] = _ratio(np.bincount(s, weights=(vel[:, j] - mean_i) ** 2,
                                         minlength=slabs.n), cnt)
    return GranularTemperature(comps, cnt, tuple(fits))
