"""Slab averages (eqs 25-30) and granular temperature (eqs 31-32) on data with known answers."""

import math

import numpy as np
import pytest

from taichi_shock.analysis.averages import (
    PARTICLE_VOLUME,
    Slabs,
    ensemble_average,
    ensemble_volume_fraction,
    harmonic_volume_fraction,
    plane_average,
    plane_volume_fraction,
    slab_counts,
    voronoi_statistics,
)
from taichi_shock.analysis.temperature import (
    granular_temperature,
    smooth_mean_profile,
    temperature_peak,
)
from taichi_shock.domain.voronoi.host import HostVoronoi


def test_slabs_edges_index_and_partial_last_slab():
    s = Slabs.uniform(-50.0, 152.0, 900.0)
    assert s.n == 41
    assert s.edges[0] == -50.0 and s.edges[-1] == 152.0
    assert np.allclose(s.widths[:-1], 5.0) and s.widths[-1] == pytest.approx(2.0)
    idx = s.index(np.array([-50.0, -45.0, -45.0 - 1e-12, 151.9, 152.0, 152.1, -50.1]))
    assert idx.tolist() == [0, 1, 0, 40, 40, -1, -1]
    with pytest.raises(ValueError):
        Slabs.uniform(1.0, 0.0, 1.0)


def test_plane_and_ensemble_averages_by_hand():
    s = Slabs.uniform(0.0, 10.0, area=2.0)  # two slabs
    # sample 0: x = 1, 2 (slab 0), 7 (slab 1); sample 1: x = 3 (slab 0) and one outside
    x = np.array([1.0, 2.0, 7.0, 3.0, 11.0])
    q = np.array([1.0, 3.0, 5.0, 8.0, 100.0])
    off = np.array([0, 3, 5])
    pa = plane_average(q, x, off, s)
    assert np.allclose(pa[0], [2.0, 5.0])
    assert pa[1, 0] == 8.0 and np.isnan(pa[1, 1])  # empty slab: NaN, not 0
    ea = ensemble_average(q, x, s)
    assert np.allclose(ea, [(1 + 3 + 8) / 3, 5.0])  # over particles of all samples (eq 26)
    assert slab_counts(x, off, s).tolist() == [[2, 1], [1, 0]]
    assert np.allclose(plane_volume_fraction(x, off, s),
                       PARTICLE_VOLUME * np.array([[2, 1], [1, 0]]) / 10.0)
    assert np.allclose(ensemble_volume_fraction(x, off, s), PARTICLE_VOLUME * np.array(
        [1.5, 0.5]) / 10.0)  # <N> V_p / V_slab (eq 27)
    vec = plane_average(np.column_stack([q, 2 * q]), x, off, s)
    assert np.allclose(vec[0, :, 1], 2 * pa[0])


def test_volume_fraction_by_counting_and_from_voronoi_volumes():
    """In a fully periodic box the cells tile it, so eq 28 over the whole box is eq 27."""
    rng = np.random.default_rng(3)
    box = 12.0
    n = int(0.2 * box ** 3 / PARTICLE_VOLUME)
    p = rng.uniform(0, box, (n, 3))
    b = (0.0, box)
    phi_v = PARTICLE_VOLUME / HostVoronoi().volumes(p, (b, b, b), periodic=(True,) * 3)
    one = Slabs.uniform(0.0, box, box * box, width=box)
    off = np.array([0, n])
    assert harmonic_volume_fraction(phi_v, p[:, 0], one)[0] == pytest.approx(
        ensemble_volume_fraction(p[:, 0], off, one)[0], rel=1e-10)
    # eqs 29-30: the ensemble mean and the variance about it, slab by slab
    slabs = Slabs.uniform(0.0, box, box * box, width=3.0)
    mean, var = voronoi_statistics(phi_v, p[:, 0], slabs)
    k = slabs.index(p[:, 0])
    for i in range(slabs.n):
        assert mean[i] == pytest.approx(phi_v[k == i].mean())
        assert var[i] == pytest.approx(phi_v[k == i].var())


def _maxwellian_bed(rng, n, slope, temps, x0=-50.0, x1=150.0):
    x = rng.uniform(x0, x1, n)
    v = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(np.asarray(temps))[None, :]
    v[:, 0] += 1.0 + slope * x
    return x, v


def test_maxwellian_with_linear_mean_gives_back_its_temperature():
    rng = np.random.default_rng(11)
    temps = (0.02, 0.01, 0.01)
    slope = -0.02  # per d: <v_x> changes by 0.1 across a 5 d slab
    x, v = _maxwellian_bed(rng, 400_000, slope, temps)
    slabs = Slabs.uniform(-50.0, 150.0, 900.0)
    t = granular_temperature(x, v, slabs)
    n = t.counts
    for j in range(3):
        # each slab's estimate has relative sd sqrt(2/n); 4 sigma
        assert np.all(np.abs(t.components[:, j] / temps[j] - 1) < 4 * np.sqrt(2.0 / n)), j
    T = sum(temps) / 3
    assert np.all(np.abs(t.total / T - 1) < 4 * np.sqrt(2.0 / (3 * n)) * 1.3)
    assert np.allclose(t.shares.sum(axis=1), 1.0)
    assert np.allclose(t.shares.mean(axis=0), np.array(temps) / (3 * T), atol=0.005)
    # a slab-constant mean adds (slope * width)^2 / 12 to T_x: why the smooth fit is needed
    naive = granular_temperature(x, v, slabs, smooth=False)
    excess = (slope * 5.0) ** 2 / 12.0
    assert naive.components[:, 0].mean() - temps[0] == pytest.approx(excess, rel=0.1)
    assert abs(t.components[:, 0].mean() - temps[0]) < 0.1 * excess


def test_smooth_mean_follows_a_relaxing_profile():
    """An exponential relaxation: the spline (knots 1 d apart, ~2000 particles between two)
    follows it to within 0.15 of the thermal spread (its own noise is ~0.035 sigma, which adds
    ~0.1 % to T), and T about it is unbiased."""
    rng = np.random.default_rng(5)
    n = 300_000
    x = rng.uniform(0.0, 150.0, n)

    def prof(q):
        return 0.2 + 0.8 * np.exp(-q / 20.0)

    v = rng.normal(0.0, 0.05, (n, 3))
    v[:, 0] += prof(x)
    slabs = Slabs.uniform(0.0, 150.0, 900.0)
    fit = smooth_mean_profile(x, v[:, 0], slabs)
    grid = np.linspace(1.0, 149.0, 200)
    assert np.max(np.abs(fit(grid) - prof(grid))) < 0.15 * 0.05
    t = granular_temperature(x, v, slabs)
    assert np.all(np.abs(t.components[:, 0] / 0.0025 - 1) < 4 * np.sqrt(2.0 / t.counts))


def test_sparse_slabs_and_peak():
    """Empty slabs do not break the fit (knots are dropped where data are missing)."""
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.uniform(0, 20, 5000), rng.uniform(60, 100, 5000)])
    v = rng.normal(0, 0.1, (x.size, 3))
    slabs = Slabs.uniform(0.0, 100.0, 100.0)
    t = granular_temperature(x, v, slabs)
    empty = t.counts == 0
    assert empty.any() and np.all(np.isnan(t.total[empty]))
    assert np.all(np.isfinite(t.total[~empty]))
    tp, xp = temperature_peak(np.array([0.1, 0.5, 0.3, 0.9]), np.array([-5.0, 5.0, 15.0, 25.0]))
    assert (tp, xp) == (0.9, 25.0)
    tp, xp = temperature_peak(np.array([0.9, 0.5]), np.array([-5.0, 5.0]))
    assert (tp, xp) == (0.5, 5.0)  # upstream of the shock is not searched
    assert math.isnan(temperature_peak(np.array([1.0]), np.array([-1.0]))[0])


def test_velocity_drop_at_the_shock_stays_local():
    """<v_x> falls by 0.15 within ~1 d at the shock (as the inviscid forces make it): with the
    default 1 d knots, slabs a slab away from the shock keep the true temperature, while knots
    only at the 5 d slab edges leak the misfit into them."""
    rng = np.random.default_rng(8)
    n = 400_000
    x = rng.uniform(-50.0, 100.0, n)

    def prof(q):
        return 1.0 - 0.075 * (1.0 + np.tanh(q / 0.3)) - 0.002 * np.clip(q, 0, None)

    temp = 1e-4
    v = rng.normal(0.0, math.sqrt(temp), (n, 3))
    v[:, 0] += prof(x)
    slabs = Slabs.uniform(-50.0, 100.0, 900.0)
    away = np.abs(slabs.centres) > 5.0
    fine = granular_temperature(x, v, slabs)
    tol = 4 * temp * np.sqrt(2.0 / fine.counts[away])
    assert np.all(np.abs(fine.components[away, 0] - temp) < tol)
    coarse = granular_temperature(x, v, slabs, knot_spacing=None)
    assert np.any(np.abs(coarse.components[away, 0] - temp) > 5 * tol)
