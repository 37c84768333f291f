"""The 3Gamma distribution of Voronoi free volumes (paper eqs 34-39, docs/model.md section 7).

Free volume: V_f = V - V_p 3 sqrt(2)/pi, the Voronoi volume in excess of the FCC cell. Here
free volumes are measured in units of the particle volume V_p, x = V_f / V_p, so that

    <x> = 1/phi - 3 sqrt(2)/pi                                        (eq 34, exact: the
                                                                        cells tile the box)
    f(x) = delta alpha^(m/delta^2) / Gamma(m/delta^2) x^(m/delta - 1) exp(-alpha x^delta)  (35)
    alpha = [Gamma((m + delta)/delta^2) / (Gamma(m/delta^2) <x>)]^delta                    (36)
    <x^n> = Gamma((m + n delta)/delta^2) / (Gamma(m/delta^2) alpha^(n/delta))              (37)
    <phi_v^n> = int_0^inf (x + 3 sqrt(2)/pi)^-n f(x) dx                                    (39)

With k = m/delta^2, T = alpha x^delta is Gamma(k, 1) distributed; the cdf is the regularised
incomplete gamma P(k, alpha x^delta) and eq 39 is integrated numerically over T.

delta(phi) and m(phi) come from the project's own equilibrium hard-sphere fluids (the Kumar &
Kumaran 2005 table is not at hand): ``tools/fit_three_gamma.py`` generates them
(:mod:`.hard_spheres`), fits by maximum likelihood with alpha fixed by the mean
(:func:`fit_three_gamma`), and writes ``taichi_shock/data/three_gamma_fit.json``, read by
:class:`ThreeGammaTable`. :func:`wave_average_pdf` is the travelling-wave model (eq 38,
Fig. 13). ``taichi-shock threegamma --phi PHI`` prints the parameters at one phi.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
from scipy import integrate, optimize, special, stats

FCC_VOLUME = 3.0 * math.sqrt(2.0) / math.pi
"""Smallest (FCC) Voronoi volume in units of V_p: 3 sqrt(2)/pi = 1.3505."""

TABLE_RESOURCE = "three_gamma_fit.json"


def mean_free_volume(phi: float | np.ndarray) -> float | np.ndarray:
    """<V_f>/V_p at mean volume fraction phi (eq 34 with <V> = V_p/phi)."""
    return 1.0 / np.asarray(phi, dtype=float) - FCC_VOLUME


def free_volume(volume_over_vp: np.ndarray) -> np.ndarray:
    """V_f / V_p from Voronoi volumes in units of V_p."""
    return np.asarray(volume_over_vp, dtype=float) - FCC_VOLUME


def alpha_from_mean(delta: float, m: float, mean: float) -> float:
    """Eq 36: the alpha that gives the 3Gamma the mean ``mean``."""
    k = m / delta ** 2
    return float(np.exp(delta * (special.gammaln(k + 1.0 / delta) - special.gammaln(k)
                                 - np.log(mean))))


@dataclass(frozen=True)
class ThreeGamma:
    """The 3Gamma density of x = V_f / V_p (or of any positive variable, for the shape)."""

    delta: float
    m: float
    alpha: float

    @classmethod
    def from_mean(cls, delta: float, m: float, mean: float) -> ThreeGamma:
        """delta, m and the mean <x> (alpha by eq 36)."""
        return cls(float(delta), float(m), alpha_from_mean(delta, m, mean))

    @classmethod
    def at_phi(cls, delta: float, m: float, phi: float) -> ThreeGamma:
        """delta, m and the mean volume fraction (alpha from <V_f> = V_p (1/phi - 3 sqrt2/pi))."""
        return cls.from_mean(delta, m, float(mean_free_volume(phi)))

    @property
    def k(self) -> float:
        """Shape of the Gamma variable alpha x^delta: m / delta^2."""
        return self.m / self.delta ** 2

    # density ------------------------------------------------------------------------------
    def logpdf(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        out = np.full(x.shape, -np.inf)
        pos = x > 0
        lx = np.log(x[pos])
        out[pos] = (np.log(self.delta) + self.k * np.log(self.alpha) - special.gammaln(self.k)
                    + (self.m / self.delta - 1.0) * lx - self.alpha * np.exp(self.delta * lx))
        return out

    def pdf(self, x: np.ndarray) -> np.ndarray:
        """Eq 35."""
        return np.exp(self.logpdf(x))

    def cdf(self, x: np.ndarray) -> np.ndarray:
        x = np.clip(np.asarray(x, dtype=float), 0.0, None)
        return special.gammainc(self.k, self.alpha * x ** self.delta)

    def ppf(self, q: np.ndarray) -> np.ndarray:
        t = special.gammaincinv(self.k, np.asarray(q, dtype=float))
        return (t / self.alpha) ** (1.0 / self.delta)

    def rvs(self, size, rng: np.random.Generator) -> np.ndarray:
        return (rng.gamma(self.k, 1.0, size=size) / self.alpha) ** (1.0 / self.delta)

    # moments ------------------------------------------------------------------------------
    def moment(self, n: float) -> float:
        """Eq 37: <x^n>."""
        k = self.k
        return float(np.exp(special.gammaln(k + n / self.delta) - special.gammaln(k)
                            - (n / self.delta) * np.log(self.alpha)))

    @property
    def mean(self) -> float:
        return self.moment(1)

    @property
    def var(self) -> float:
        return self.moment(2) - self.moment(1) ** 2

    def expect(self, func) -> float:
        """<func(x)> by quadrature over the Gamma variable T = alpha x^delta."""
        k = self.k
        lo = special.gammaincinv(k, 1e-15)
        hi = special.gammainccinv(k, 1e-15)
        mode = max(k - 1.0, lo)

        def integrand(t):
            return func((t / self.alpha) ** (1.0 / self.delta)) * stats.gamma.pdf(t, k)

        pts = [p for p in (mode, k) if lo < p < hi]
        val, _ = integrate.quad(integrand, lo, hi, points=pts or None, limit=200,
                                epsabs=0.0, epsrel=1e-11)
        return float(val)

    def phi_v_moment(self, n: int) -> float:
        """Eq 39: <phi_v^n> = <(x + 3 sqrt2/pi)^-n>, x in units of V_p."""
        return self.expect(lambda x: (x + FCC_VOLUME) ** (-n))

    @property
    def phi_v_mean(self) -> float:
        return self.phi_v_moment(1)

    @property
    def phi_v_var(self) -> float:
        m1 = self.phi_v_moment(1)
        return self.phi_v_moment(2) - m1 * m1

    def volume_pdf(self, v_over_vp: np.ndarray) -> np.ndarray:
        """Density of the Voronoi volume V/V_p (shifted by the FCC volume)."""
        return self.pdf(np.asarray(v_over_vp, dtype=float) - FCC_VOLUME)


# ---------------------------------------------------------------------------------------------
# maximum-likelihood fit with alpha tied to the mean


@dataclass(frozen=True)
class Fit:
    dist: ThreeGamma
    n: int
    dropped: int
    """Samples with x <= 0 (cells below the FCC volume: possible, since the regular
    dodecahedron is smaller, but very rare) left out of the likelihood."""
    loglike: float
    on_bound: bool = False


FIT_BOUNDS = [(math.log(0.1), math.log(20.0)), (math.log(0.1), math.log(1e4))]
"""Bounds on (ln delta, ln m): delta -> 0 is the log-normal limit (k = m/delta^2 -> inf), an
edge a noisy small sample can run into; a fit on a bound is flagged by ``Fit.on_bound``."""


def fit_three_gamma(x: np.ndarray, mean: float | None = None) -> Fit:
    """Maximum-likelihood delta, m with alpha fixed by eq 36 to ``mean`` (default: the sample
    mean, which for Voronoi cells of a periodic box is exact, the cells tile the box).

    The likelihood is scale-free in delta and m, so the fit runs on x / mean.
    """
    x = np.asarray(x, dtype=float).ravel()
    mean = float(x.mean()) if mean is None else float(mean)
    keep = x > 0
    ly = np.log(x[keep] / mean)
    mly = float(ly.mean())
    y = x[keep] / mean
    v = float(y.var())

    def nll(theta):
        d, m = np.exp(theta)
        k = m / (d * d)
        lna = d * (special.gammaln(k + 1.0 / d) - special.gammaln(k))
        ll = (np.log(d) + k * lna - special.gammaln(k) + (k * d - 1.0) * mly
              - np.exp(lna) * np.mean(np.exp(d * ly)))
        return -ll if np.isfinite(ll) else 1e300

    k0 = 1.0 / max(v, 1e-6)  # delta = 1: a Gamma with the sample's variance
    best = None
    for d0 in (1.0, 1.5, 0.7):
        res = optimize.minimize(nll, np.log([d0, k0 * d0 * d0]), method="Nelder-Mead",
                                bounds=FIT_BOUNDS,
                                options={"xatol": 1e-8, "fatol": 1e-12, "maxiter": 4000})
        if best is None or res.fun < best.fun:
            best = res
    d, m = np.exp(best.x)
    on_bound = any(min(abs(t - lo), abs(t - hi)) < 1e-6
                   for t, (lo, hi) in zip(best.x, FIT_BOUNDS, strict=True))
    return Fit(ThreeGamma.from_mean(d, m, mean), int(keep.sum()), int((~keep).sum()),
               float(-best.fun * keep.sum()), bool(on_bound))


def _binned_loglike(dist: ThreeGamma, edges: np.ndarray, weights: np.ndarray) -> float:
    """Multinomial log-likelihood per datum of binned data: ``weights`` (summing to 1) of the
    bins between consecutive ``edges`` (0 and inf at the ends)."""
    p = np.diff(dist.cdf(edges))
    p[-1] = 1.0 - dist.cdf(edges[-2])
    if np.any(p <= 0):
        return -np.inf
    return float(np.sum(weights * np.log(p)))


def _exact_loglike(dist: ThreeGamma, x: np.ndarray) -> float:
    return float(np.mean(dist.logpdf(x)))


def _phi_v_mean_var_fast(dist: ThreeGamma, nodes: int = 800) -> tuple[float, float]:
    """<phi_v> and var(phi_v) (eq 39) by the trapezoid rule in s = ln(T/k), T = alpha x^delta
    Gamma(k) distributed: the integrand is analytic and decays exponentially both ways, so the
    rule converges exponentially (1e-10 relative against the adaptive quadrature for
    0.5 < k < 1e3). Falls back to :meth:`ThreeGamma.phi_v_moment` where the nodes do not
    carry the whole density."""
    k = dist.k
    sw = 50.0
    lo = -sw / k - 1.5 * math.sqrt(2 * sw / k)
    hi = math.log1p(1.5 * math.sqrt(2 * sw / k) + sw / k)
    for n in (nodes, 8 * nodes):
        s = np.linspace(lo, hi, n)
        w = np.exp(k * math.log(k) + k * s - k * np.exp(s) - special.gammaln(k)) * (s[1] - s[0])
        if abs(w.sum() - 1.0) <= 1e-10:
            break
    else:
        m1 = dist.phi_v_moment(1)
        return m1, dist.phi_v_moment(2) - m1 * m1
    p = 1.0 / ((k * np.exp(s) / dist.alpha) ** (1.0 / dist.delta) + FCC_VOLUME)
    m1 = float(np.sum(w * p))
    return m1, float(np.sum(w * p * p)) - m1 * m1


def m_for_variance(delta: float, var_phi_v: float, mean: float) -> float | None:
    """The m at which the 3Gamma of mean free volume ``mean`` (alpha by eq 36) has the variance
    ``var_phi_v`` of phi_v (eq 39); None if no m in the fit's bounds reaches it. At fixed delta
    a larger m narrows the distribution, so var(phi_v) falls monotonically with m."""
    lo, hi = math.log(1.0), math.log(300.0)  # hard spheres and Poisson cells: m of 5 to 25

    def g(lnm):
        dist = ThreeGamma.from_mean(delta, math.exp(lnm), mean)
        return _phi_v_mean_var_fast(dist)[1] / var_phi_v - 1.0

    g_lo, g_hi = g(lo), g(hi)
    if g_lo * g_hi > 0:
        return None
    return math.exp(optimize.brentq(g, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=200))


@dataclass(frozen=True)
class ConstrainedFit:
    dist: ThreeGamma
    loglike: float
    """log-likelihood per datum (exact, or multinomial over the quantile bins)."""
    on_bound: bool = False


def fit_three_gamma_moments(mean: float, var_phi_v: float, x: np.ndarray | None = None,
                            quantiles: np.ndarray | None = None) -> ConstrainedFit:
    """3Gamma that reproduces a sample's mean free volume (alpha by eq 36) and its variance of
    phi_v (eq 39) exactly; the remaining freedom (delta, with m then fixed by the variance) by
    maximum likelihood along that curve.

    The likelihood is the exact one of the free volumes ``x`` (V_f/V_p), or, from a summary,
    the multinomial one of the equal-probability bins between ``quantiles`` of x/<x> (the
    stored 99 percentiles: 100 bins of 1 % each). eq 39's <phi_v> is then left free; it comes
    within a few 1e-4 of the sample's (the table's check).
    """
    if (x is None) == (quantiles is None):
        raise ValueError("give the free volumes x or the quantiles of x/<x>, not both")
    mean = float(mean)
    if x is not None:
        xs = np.asarray(x, dtype=float).ravel()
        xs = xs[xs > 0]

        def loglike(dist):
            return _exact_loglike(dist, xs)
    else:
        q = np.asarray(quantiles, dtype=float) * mean
        edges = np.concatenate([[0.0], q, [np.inf]])
        weights = np.full(len(q) + 1, 1.0 / (len(q) + 1))

        def loglike(dist):
            return _binned_loglike(dist, edges, weights)

    def profile(lnd):
        d = math.exp(lnd)
        m = m_for_variance(d, var_phi_v, mean)
        if m is None:
            return 1e300, None
        dist = ThreeGamma.from_mean(d, m, mean)
        ll = loglike(dist)
        return (-ll if np.isfinite(ll) else 1e300), dist

    lo, hi = math.log(0.25), math.log(4.0)
    grid = np.linspace(lo, hi, 21)
    vals = [profile(t)[0] for t in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = optimize.minimize_scalar(lambda t: profile(t)[0], bounds=(a, b), method="bounded",
                                   options={"xatol": 1e-7})
    best = res.x if res.fun <= vals[i] else grid[i]
    nll, dist = profile(best)
    if dist is None:
        raise RuntimeError("no 3Gamma reproduces this variance of phi_v")
    on_bound = min(abs(best - lo), abs(best - hi)) < 1e-4
    return ConstrainedFit(dist, float(-nll), bool(on_bound))


def ks_distance(x: np.ndarray, dist: ThreeGamma) -> float:
    """Kolmogorov-Smirnov distance between the sample's cdf and the 3Gamma's."""
    xs = np.sort(np.asarray(x, dtype=float))
    n = xs.size
    f = dist.cdf(xs)
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - f), np.max(f - (i - 1) / n)))


# ---------------------------------------------------------------------------------------------
# the fitted table (package data)


class PhiOutOfRange(ValueError):
    pass


class ThreeGammaTable:
    """delta(phi), m(phi) from the shipped fit; interpolated by PCHIP (in delta and ln m).

    The phi = 0 row is the Poisson-Voronoi fit (the phi -> 0 limit, where V_f -> V); rows at
    phi > 0 are equilibrium hard-sphere fluids. Valid for 0 < phi <= the largest tabulated phi.
    """

    def __init__(self, data: dict):
        from scipy.interpolate import PchipInterpolator

        self.data = data
        rows = sorted(data["rows"], key=lambda r: r["phi"])
        poisson = data.get("poisson")
        phis = [r["phi"] for r in rows]
        deltas = [r["delta"] for r in rows]
        ms = [r["m"] for r in rows]
        if poisson is not None and phis[0] > 0:
            phis.insert(0, 0.0)
            deltas.insert(0, poisson["delta"])
            ms.insert(0, poisson["m"])
        self.phi = np.array(phis)
        self.delta_values = np.array(deltas)
        self.m_values = np.array(ms)
        self.rows = rows
        self.phi_max = float(self.phi[-1])
        bad = [r["phi"] for r in rows if not r.get("equilibrium_ok", True)]
        self.unrelaxed_from = float(min(bad)) if bad else None
        """The first row the generator flagged as not fully relaxed (g(d+) off Carnahan-Starling),
        or None. Such rows are used; :meth:`relaxed` says where they matter."""
        self._delta = PchipInterpolator(self.phi, self.delta_values)
        self._lnm = PchipInterpolator(self.phi, np.log(self.m_values))

    @classmethod
    def from_file(cls, path) -> ThreeGammaTable:
        with open(path) as fh:
            return cls(json.load(fh))

    def check_phi(self, phi: float) -> float:
        phi = float(phi)
        if not math.isfinite(phi) or phi <= 0.0 or phi > self.phi_max + 1e-12:
            raise PhiOutOfRange(f"phi = {phi:g} is outside the fitted range 0 < phi <= "
                                f"{self.phi_max:g} (equilibrium hard-sphere fluid)")
        return phi

    def relaxed(self, phi: float) -> bool:
        """False where phi is beyond the last row below the first flagged one (interpolation
        there leans on a not fully relaxed row)."""
        if self.unrelaxed_from is None:
            return True
        below = self.phi[self.phi < self.unrelaxed_from]
        return bool(float(phi) <= (below[-1] if below.size else 0.0))

    def delta(self, phi):
        return self._delta(phi)

    def m(self, phi):
        return np.exp(self._lnm(phi))

    def distribution(self, phi: float) -> ThreeGamma:
        """The 3Gamma of V_f / V_p at mean volume fraction phi."""
        phi = self.check_phi(phi)
        return ThreeGamma.at_phi(float(self.delta(phi)), float(self.m(phi)), phi)

    def var_phi_v(self, phi) -> np.ndarray:
        """Variance of phi_v (eq 39) at each phi."""
        phi = np.atleast_1d(np.asarray(phi, dtype=float))
        return np.array([self.distribution(p).phi_v_var for p in phi])


@lru_cache(maxsize=1)
def load_table() -> ThreeGammaTable:
    """The shipped table (``taichi_shock/data/three_gamma_fit.json``)."""
    text = resources.files("taichi_shock").joinpath("data", TABLE_RESOURCE).read_text()
    return ThreeGammaTable(json.loads(text))


# ---------------------------------------------------------------------------------------------
# travelling-wave model (eq 38, Fig. 13)


def wave_average_pdf(x: np.ndarray, phi_mean: float, amplitude: float,
                     table: ThreeGammaTable | None = None, weighting: str = "particles",
                     phases: int = 128) -> np.ndarray:
    """3Gamma density of x = V_f/V_p averaged over one wavelength of
    phi(xi) = phi_mean + A sin(2 pi xi) (eq 38), each phase with its own delta, m, alpha.

    ``weighting="particles"`` (default) weights each phase by its number of particles
    (proportional to phi(xi)): that is the histogram of all particles' cells, the quantity the
    DEM histograms measure, and its mean Voronoi volume stays V_p/phi_mean exactly.
    ``weighting="uniform"`` is the plain average over x that the paper's text describes.
    """
    table = table or load_table()
    if amplitude < 0 or phi_mean - amplitude <= 0 or phi_mean + amplitude > table.phi_max:
        raise PhiOutOfRange(f"phi_mean +- A = {phi_mean:g} +- {amplitude:g} leaves "
                            f"(0, {table.phi_max:g}]")
    xi = (np.arange(phases) + 0.5) / phases  # midpoint rule: exact for trigonometric sums
    phis = phi_mean + amplitude * np.sin(2.0 * np.pi * xi)
    if weighting == "particles":
        w = phis / phis.sum()
    elif weighting == "uniform":
        w = np.full(phases, 1.0 / phases)
    else:
        raise ValueError("weighting must be 'particles' or 'uniform'")
    x = np.asarray(x, dtype=float)
    out = np.zeros(x.shape)
    for p, wi in zip(phis, w, strict=True):
        out += wi * table.distribution(float(p)).pdf(x)
    return out


# ---------------------------------------------------------------------------------------------
# CLI: taichi-shock threegamma --phi PHI [--json]


def summary(phi: float, table: ThreeGammaTable | None = None) -> dict:
    table = table or load_table()
    g = table.distribution(phi)
    return {"phi": float(phi), "delta": g.delta, "m": g.m, "alpha": g.alpha,
            "mean_vf": g.mean, "var_vf": g.var, "mean_phi_v": g.phi_v_mean,
            "var_phi_v": g.phi_v_var, "relaxed": table.relaxed(phi)}


def wave_summary(phi: float, amplitude: float, table: ThreeGammaTable | None = None,
                 weighting: str = "particles") -> dict:
    """Mean and variance of V_f/V_p under the wave-averaged density (quadrature)."""
    table = table or load_table()
    top = table.distribution(max(phi - amplitude, 1e-6)).ppf(1.0 - 1e-12)
    x = np.linspace(0.0, float(top), 20001)
    f = wave_average_pdf(x, phi, amplitude, table, weighting)
    norm = integrate.trapezoid(f, x)
    mean = integrate.trapezoid(x * f, x) / norm
    var = integrate.trapezoid((x - mean) ** 2 * f, x) / norm
    return {"amplitude": float(amplitude), "weighting": weighting, "mean_vf": float(mean),
            "var_vf": float(var)}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "threegamma", help="3Gamma Voronoi free-volume parameters at a mean volume fraction")
    p.add_argument("--phi", type=float, required=True,
                   help="mean volume fraction (0 < phi <= the largest tabulated phi)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--wave", type=float, nargs="+", metavar="A", default=None,
                   help="travelling-wave amplitudes (eq 38): also print each averaged 3Gamma's "
                        "mean and variance of V_f/V_p")
    p.add_argument("--weighting", choices=("particles", "uniform"), default="particles",
                   help="how phases of the wave are weighted (default: by particle number)")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="with --wave: draw the averaged densities (Fig. 13) to this file")
    p.set_defaults(func=cmd_threegamma)


def cmd_threegamma(args) -> int:
    try:
        table = load_table()
        d = summary(table.check_phi(args.phi), table)
        if args.wave:
            d["wave"] = [wave_summary(args.phi, a, table, args.weighting) for a in args.wave]
            if args.plot:
                from taichi_shock.analysis.plots import wave_model_figure

                wave_model_figure(args.phi, args.wave, args.plot, args.weighting)
    except PhiOutOfRange as exc:
        print(f"taichi-shock threegamma: {exc}", file=sys.stderr)
        return 2
    except (OSError, KeyError, ValueError) as exc:
        print(f"taichi-shock threegamma: cannot read the 3Gamma table: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(d))
        return 0
    print(f"3Gamma Voronoi free volume at phi = {d['phi']:g} "
          "(V_f = V - 3 sqrt(2)/pi V_p, in units of V_p)")
    rows = [("delta", "shape exponent delta"), ("m", "shape parameter m"),
            ("alpha", "scale alpha (eq 36, V_f in units of V_p)"),
            ("mean_vf", "mean free volume <V_f>/V_p = 1/phi - 3 sqrt(2)/pi"),
            ("var_vf", "variance of V_f/V_p (eq 37)"),
            ("mean_phi_v", "mean Voronoi volume fraction <phi_v> (eq 39)"),
            ("var_phi_v", "variance of phi_v (eq 39)")]
    for key, label in rows:
        print(f"  {key:<11} {d[key]:.6g}   {label}")
    if not d["relaxed"]:
        print(f"  note: rows from phi = {table.unrelaxed_from:g} are metastable fluid not fully "
              "relaxed (g(d+) above Carnahan-Starling); see docs/analysis.md")
    for w in d.get("wave", []):
        print(f"  wave A = {w['amplitude']:g} ({w['weighting']}): <V_f/V_p> = {w['mean_vf']:.6g},"
              f" var(V_f/V_p) = {w['var_vf']:.6g}")
    if args.wave and args.plot:
        print(f"  wrote {args.plot}")
    return 0
