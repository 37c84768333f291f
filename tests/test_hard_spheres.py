"""The project's hard-sphere fluids: valid, equilibrium (Carnahan-Starling contact value), fluid
(no crystalline order), and their Voronoi cells tile the periodic box."""

import math

import numpy as np
import pytest

from taichi_shock.analysis import hard_spheres as hs
from taichi_shock.analysis.three_gamma import load_table


def brute_min_distance(p, box):
    d = p[:, None, :] - p[None, :, :]
    d -= box * np.round(d / box)
    r = np.sqrt((d ** 2).sum(-1))
    np.fill_diagonal(r, np.inf)
    return r.min(axis=1)


def test_random_configuration_and_neighbour_distances():
    rng = np.random.default_rng(0)
    p, box = hs.random_configuration(300, 0.2, rng)
    assert box == pytest.approx(hs.box_length(300, 0.2))
    assert np.all((p >= 0) & (p < box))
    near = hs.nearest_distances(p, box)
    assert np.allclose(near, brute_min_distance(p, box))  # periodic wrap included
    assert near.min() >= 1.0 and hs.count_overlaps(p, box) == 0


def test_mc_keeps_hard_cores_and_reaches_carnahan_starling():
    """N = 600 at phi = 0.3: compress from 0.15, equilibrate, and measure g(d+). Tolerance:
    4 standard errors plus the estimator's own bias (linear extrapolation of ln g over
    0.06 d: ~1-2 % at these densities, cf. the shipped rows)."""
    rng = np.random.default_rng(1)
    p, box = hs.random_configuration(600, 0.15, rng)
    mc = hs.HardSphereMC(p, box, rng, step=0.2)
    mc.compress_to(0.3)
    assert mc.phi == pytest.approx(0.3, rel=1e-12)
    assert hs.count_overlaps(mc.pos, mc.box) == 0
    mc.run(150, adapt=True)
    confs = []
    for _ in range(30):
        mc.run(8)
        confs.append(mc.pos.copy())
    assert brute_min_distance(mc.pos, mc.box).min() >= 1.0
    g, err = hs.contact_value(confs, mc.box)
    cs = hs.carnahan_starling_contact(0.3)
    assert abs(g - cs) < 4 * err + 0.03 * cs, (g, err, cs)


def test_shipped_samples_were_equilibrium_fluid():
    """Every tabulated phi: g(d+) of the generated samples against Carnahan-Starling (4
    standard errors + 3 %: the extrapolation's bias is 1-2 %, and CS itself is good to ~1 % up
    to 0.55). Up to phi = 0.55 every row must pass. Beyond, towards the glass transition, the
    metastable fluid may not relax fully in the generator's sweeps; such rows must be flagged
    (``equilibrium_ok`` false) so the table says so, and docs/analysis.md discusses them. At
    phi >= 0.494 the kept samples show no crystalline order."""
    t = load_table()
    for r in t.rows:
        cs = hs.carnahan_starling_contact(r["phi"])
        assert r["g_contact_cs"] == pytest.approx(cs)
        ok = r["phi"] < 0.05 or abs(r["g_contact"] - cs) < 4 * r["g_contact_err"] + 0.03 * cs
        if r["phi"] <= 0.55:
            assert ok, r["phi"]  # below 0.05 few pairs come near contact: g(d+) is noise
        assert r.get("equilibrium_ok", True) == ok, r["phi"]
        assert r["overlaps"] == 0
        if r["phi"] >= hs.FREEZING_PHI:
            assert r["solid_fraction_max"] <= hs.CRYSTAL_SOLID_FRACTION, r["phi"]
            assert r["n_samples"] >= 12
    if t.unrelaxed_from is not None:
        assert t.unrelaxed_from > 0.55 and not t.relaxed(t.phi_max) and t.relaxed(0.55)


def test_crystal_is_detected_and_dense_fluid_is_not():
    rng = np.random.default_rng(3)
    f, box = hs.fcc_lattice(6, 0.55)
    hot = hs.bond_order(f + rng.normal(0, 0.04, f.shape), box)
    assert hs.is_crystalline(hot) and hot.q6_global > 0.4
    # a fluid compressed quickly to 0.55 has no time to nucleate
    p, b = hs.random_configuration(800, 0.2, rng)
    mc = hs.HardSphereMC(p, b, rng, step=0.1)
    mc.compress_to(0.55, rate=0.02)
    mc.run(40, adapt=True)
    fluid = hs.bond_order(mc.pos, mc.box)
    assert not hs.is_crystalline(fluid)
    assert fluid.q6_global < 0.1


def test_voronoi_cells_tile_the_box_and_fcc_cell_is_the_minimum():
    rng = np.random.default_rng(5)
    p, box = hs.random_configuration(400, 0.3, rng)
    v = hs.voronoi_volumes(p, box)
    assert v.sum() == pytest.approx(box ** 3, rel=1e-9)
    f, fb = hs.fcc_lattice(3, math.pi / (3 * math.sqrt(2)))  # close packed: spheres touch
    vf = hs.voronoi_volumes(f, fb)
    assert np.allclose(vf, math.sqrt(2) / 2, rtol=1e-9)  # = 3 sqrt(2)/pi V_p
