"""The 3Gamma distribution (eqs 34-39), its maximum-likelihood fit, the shipped delta(phi), m(phi)
table and the travelling-wave model (eq 38)."""

import math

import numpy as np
import pytest
from scipy import integrate

from taichi_shock.analysis import hard_spheres as hs
from taichi_shock.analysis.three_gamma import (
    FCC_VOLUME,
    PhiOutOfRange,
    ThreeGamma,
    fit_three_gamma,
    ks_distance,
    load_table,
    mean_free_volume,
    wave_average_pdf,
)

SHAPES = [(1.17, 5.6), (0.6, 9.0), (0.54, 13.0), (1.5, 20.0), (2.5, 60.0)]


def quad(f, g):
    lo, hi = g.ppf(1e-14), g.ppf(1 - 1e-14)
    return integrate.quad(f, lo, hi, points=[g.ppf(0.5)], limit=400, epsabs=0,
                          epsrel=1e-11)[0]


@pytest.mark.parametrize("delta,m", SHAPES)
def test_normalised_mean_and_moments_against_quadrature(delta, m):
    phi = 0.3
    g = ThreeGamma.at_phi(delta, m, phi)
    assert quad(g.pdf, g) == pytest.approx(1.0, abs=1e-9)
    # eq 36 gives the mean free volume of eq 34, in units of V_p
    assert g.mean == pytest.approx(1 / phi - 3 * math.sqrt(2) / math.pi, rel=1e-12)
    assert quad(lambda x: x * g.pdf(x), g) == pytest.approx(g.mean, rel=1e-9)
    for n in (2, 3, 4):  # eq 37
        assert g.moment(n) == pytest.approx(quad(lambda x, n=n: x ** n * g.pdf(x), g), rel=1e-8)
    # cdf is the integral of the pdf
    x = g.ppf(0.3)
    assert g.cdf(x) == pytest.approx(0.3, abs=1e-12)
    assert integrate.quad(g.pdf, 0, x, limit=200)[0] == pytest.approx(0.3, abs=1e-8)
    # eq 39 against a direct quadrature in x
    for n in (1, 2):
        direct = quad(lambda x, n=n: (x + FCC_VOLUME) ** (-n) * g.pdf(x), g)
        assert g.phi_v_moment(n) == pytest.approx(direct, rel=1e-9)


def test_eq39_against_sampling():
    g = ThreeGamma.at_phi(0.6, 9.0, 0.1)
    x = g.rvs(400_000, np.random.default_rng(0))
    pv = 1 / (x + FCC_VOLUME)
    assert g.phi_v_mean == pytest.approx(pv.mean(), abs=4 * pv.std() / math.sqrt(pv.size))
    assert g.phi_v_var == pytest.approx(pv.var(), rel=1e-2)


def test_fit_recovers_known_parameters():
    rng = np.random.default_rng(1)
    truth = ThreeGamma.at_phi(0.6, 10.0, 0.2)
    x = truth.rvs(60_000, rng)
    f = fit_three_gamma(x)
    # MLE errors at this size, from repeated draws: ~0.02 in delta, ~0.1 in m
    assert f.dist.delta == pytest.approx(0.6, abs=0.06)
    assert f.dist.m == pytest.approx(10.0, abs=0.4)
    assert f.dist.mean == pytest.approx(x.mean(), rel=1e-12)  # alpha tied to the mean
    assert ks_distance(x, f.dist) < 0.01
    assert not f.on_bound and f.dropped == 0


def test_poisson_voronoi_limit():
    """For uniform random points V/<V> fits delta ~ 1.17, m ~ 5.6 (Tanemura 2003); the
    variance of V/<V> is 0.1790 (known to 4 digits)."""
    rng = np.random.default_rng(2)
    vols = []
    for _ in range(5):
        box = 20.0
        p = rng.uniform(0, box, (8000, 3))
        vols.append(hs.voronoi_volumes(p, box) * 8000 / box ** 3)
    y = np.concatenate(vols)
    assert np.var(y) == pytest.approx(0.1790, abs=0.004)
    f = fit_three_gamma(y, mean=1.0)
    # jackknife errors at 40000 cells: ~0.04 in delta, ~0.06 in m
    assert f.dist.delta == pytest.approx(1.17, abs=0.12)
    assert f.dist.m == pytest.approx(5.6, abs=0.25)
    table = load_table()
    assert table.data["poisson"]["delta"] == pytest.approx(1.17, abs=0.06)
    assert table.data["poisson"]["m"] == pytest.approx(5.6, abs=0.15)


def test_hard_spheres_tend_to_the_poisson_voronoi_limit():
    """Hard spheres at phi = 0.002 (random sequential addition, equilibrium to O(phi^2)): the
    exclusion volume 8 V_p per sphere is 1.6 % of the cell, and the fit of V_f/<V_f> is back
    at the Poisson values; the shipped table moves towards them as phi falls."""
    rng = np.random.default_rng(4)
    xs = []
    for _ in range(4):
        p, box = hs.random_configuration(8000, 0.002, rng)
        xs.append(hs.voronoi_volumes(p, box) / hs.SPHERE_VOLUME - FCC_VOLUME)
    f = fit_three_gamma(np.concatenate(xs))
    assert f.dist.delta == pytest.approx(1.17, abs=0.15)
    assert f.dist.m == pytest.approx(5.6, abs=0.3)
    t = load_table()
    dp = t.data["poisson"]["delta"]
    rows = {round(r["phi"], 4): r for r in t.rows}
    assert abs(rows[0.005]["delta"] - dp) < abs(rows[0.02]["delta"] - dp) < abs(
        rows[0.1]["delta"] - dp)


def test_fitted_table_reproduces_the_measured_mean_and_variance_at_every_phi():
    """The shipped parameters give, by eq 39, the mean and the variance of phi_v measured
    directly on the hard-sphere samples they were fitted from, within 1 % at every tabulated
    phi (the fit matches the variance by construction; the mean comes within 0.1 %)."""
    t = load_table()
    for r in t.rows:
        g = t.distribution(r["phi"])
        assert g.delta == pytest.approx(r["delta"], rel=1e-12)
        assert g.mean == pytest.approx(mean_free_volume(r["phi"]), rel=1e-12)
        assert g.phi_v_var == pytest.approx(r["var_phi_v_fit"], rel=1e-8)
        assert g.phi_v_var == pytest.approx(r["var_phi_v_sample"], rel=0.01), r["phi"]
        assert g.phi_v_mean == pytest.approx(r["mean_phi_v_sample"], rel=0.01), r["phi"]
        assert g.phi_v_mean == pytest.approx(r["mean_phi_v_sample"], rel=1e-3), r["phi"]


def test_moment_fit_matches_the_variance_and_finds_the_shape():
    """fit_three_gamma_moments on a sample of a known 3Gamma: the variance of phi_v is the
    sample's to rounding, delta and m come back near the truth, from the free volumes and
    from their percentiles alone."""
    from taichi_shock.analysis.three_gamma import fit_three_gamma_moments

    rng = np.random.default_rng(11)
    true = ThreeGamma.at_phi(0.75, 20.0, 0.4)
    x = true.rvs(40_000, rng)
    var = float(np.var(1.0 / (x + FCC_VOLUME)))
    for kw in ({"x": x}, {"quantiles": np.quantile(x / x.mean(), np.arange(1, 100) / 100)}):
        f = fit_three_gamma_moments(float(x.mean()), var, **kw)
        assert f.dist.phi_v_var == pytest.approx(var, rel=1e-8)
        assert f.dist.delta == pytest.approx(0.75, abs=0.15)
        assert f.dist.m == pytest.approx(20.0, rel=0.05)
        assert not f.on_bound


def test_independent_sampling_agrees_with_the_table():
    """Fresh hard spheres (another seed and size than the table's) at phi = 0.1: var(phi_v)
    within 4 jackknife errors + 3 % of the table; and the stored independent check (larger,
    docs/analysis.md) within 10 % at every phi it covers."""
    rng = np.random.default_rng(2024)
    pos, box = hs.random_configuration(400, 0.1, rng)
    mc = hs.HardSphereMC(pos, box, rng, step=0.3)
    mc.run(100, adapt=True)
    mc.run(100)
    samples = []
    for _ in range(8):
        mc.run(10)
        samples.append(1.0 / (hs.voronoi_volumes(mc.pos, mc.box) / hs.SPHERE_VOLUME))
    per = np.array([np.var(s) for s in samples])
    var = float(np.var(np.concatenate(samples)))
    err = float(per.std(ddof=1) / np.sqrt(len(per)))
    table = load_table().distribution(0.1).phi_v_var
    assert abs(var - table) < 4 * err + 0.03 * table
    chk = load_table().data["independent_check"]
    assert len(chk["rows"]) >= 3 and chk["seed"] != load_table().data["generator"]["seed"]
    for r in chk["rows"]:
        assert abs(r["var_phi_v_sample"] / r["var_phi_v_table"] - 1) < 0.10, r["phi"]


def test_fitted_cdf_matches_the_samples():
    """KS distance between each sample's cdf and its fitted 3Gamma, as stored by the tool, and
    re-checked here at the 99 stored percentiles of x/<x>."""
    t = load_table()
    for r in t.rows:
        assert r["ks"] < 0.01, r["phi"]
        g = ThreeGamma.from_mean(r["delta"], r["m"], 1.0)
        q = np.array(r["quantiles_x_over_mean"])
        dev = np.max(np.abs(g.cdf(q) - np.arange(1, 100) / 100))
        assert dev <= r["ks"] + 1e-3, r["phi"]


def test_table_interpolation_and_range():
    t = load_table()
    assert t.phi_max >= 0.55  # the paper's case 1 reaches phi_e = 0.565
    for bad in (0.0, -0.1, 0.6, 1.0, float("nan")):
        with pytest.raises(PhiOutOfRange):
            t.distribution(bad)
    # between rows the interpolant stays between its neighbours (PCHIP)
    ph = t.phi
    for a, b, da, db in zip(ph[:-1], ph[1:], t.delta_values[:-1], t.delta_values[1:],
                            strict=True):
        mid = float(t.delta(0.5 * (a + b)))
        assert min(da, db) - 1e-12 <= mid <= max(da, db) + 1e-12
    v = t.var_phi_v([0.1, 0.3])
    assert v.shape == (2,) and np.all(v > 0)


def test_wave_average():
    t = load_table()
    x = np.linspace(1e-4, 12.0, 4000)
    base = t.distribution(0.3)
    assert np.allclose(wave_average_pdf(x, 0.3, 0.0), base.pdf(x), rtol=1e-12, atol=0)
    for weighting in ("particles", "uniform"):
        f = wave_average_pdf(x, 0.3, 0.1, weighting=weighting)
        assert integrate.trapezoid(f, x) == pytest.approx(1.0, abs=2e-3)
    # particle weighting keeps the mean Voronoi volume at V_p / <phi>
    xx = np.linspace(1e-5, 40.0, 200_000)
    f = wave_average_pdf(xx, 0.3, 0.15)
    mean_v = integrate.trapezoid((xx + FCC_VOLUME) * f, xx)
    assert mean_v == pytest.approx(1 / 0.3, rel=1e-3)
    # a larger amplitude shifts the peak to smaller volumes and broadens (Fig. 13)
    peaks = [x[np.argmax(wave_average_pdf(x, 0.3, a))] for a in (0.0, 0.1, 0.2)]
    assert peaks[0] > peaks[1] > peaks[2]
    var = [integrate.trapezoid((xx - 1 / 0.3 + FCC_VOLUME) ** 2 * wave_average_pdf(xx, 0.3, a),
                               xx) for a in (0.05, 0.15)]
    assert var[1] > var[0] > base.var
    with pytest.raises(PhiOutOfRange):
        wave_average_pdf(x, 0.5, 0.1)
