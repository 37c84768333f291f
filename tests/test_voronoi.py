"""Host Voronoi backend (Voro++ via pyvoro2) and the phi_v observer.

Independent references: the domain volume, a lattice's exact cell volume, and a plain
(non-periodic) tessellation of the system replicated in y and z.
"""

import numpy as np
import pytest
from geometry import box_volume, uniform

from taichi_shock.domain.voronoi.backends import make_backend, wrap_into
from taichi_shock.domain.voronoi.host import HostVoronoi
from taichi_shock.domain.voronoi.refresh import VoronoiVolumeFraction
from taichi_shock.engine.geometry import SPHERE_VOLUME as PARTICLE_VOLUME

BOUNDS = ((-8.0, 8.0), (-3.0, 3.0), (-2.5, 2.5))
PERIODIC = (False, True, True)


def cubic_lattice(counts, a, origin, noise=0.0, seed=0):
    """Simple cubic lattice with its points at cell centres ((i + 1/2) a from the origin)."""
    idx = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), -1)
    p = origin + (idx.reshape(-1, 3) + 0.5) * a
    if noise:
        p = p + noise * a * np.random.default_rng(seed).uniform(-1, 1, p.shape)
    return p


@pytest.mark.parametrize("fast", [True, False])
def test_volumes_sum_to_domain(fast):
    p = uniform(3000, BOUNDS, 1)
    v = HostVoronoi(fast=fast).volumes(p, BOUNDS, PERIODIC)
    assert v.shape == (3000,) and np.all(v > 0)
    assert abs(v.sum() - box_volume(BOUNDS)) <= 1e-9 * box_volume(BOUNDS)


def test_fast_route_equals_public_route():
    p = uniform(2000, BOUNDS, 2)
    a = HostVoronoi(fast=True).volumes(p, BOUNDS, PERIODIC)
    b = HostVoronoi(fast=False).volumes(p, BOUNDS, PERIODIC)
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=0)


@pytest.mark.parametrize("noise", [0.0, 1e-9, 1e-4])
def test_simple_cubic_lattice_gives_a_cubed(noise):
    """Exact lattice (every vertex shared by 8 cells: degenerate) and with tiny noise."""
    a = 1.3
    counts = (8, 5, 4)
    bounds = tuple((0.0, c * a) for c in counts)
    p = cubic_lattice(counts, a, np.zeros(3), noise=noise, seed=3)
    v = HostVoronoi().volumes(p, bounds, PERIODIC)
    # a displacement of eps*a changes a cell by O(eps) relative; the mean stays a^3 (Voro++
    # drops cuts below its 1e-11 tolerance, so near-degenerate input sums to ~1e-11)
    np.testing.assert_allclose(v, a**3, rtol=max(1e-12, 6 * noise))
    assert abs(v.mean() - a**3) <= 1e-10 * a**3


def test_periodic_equals_replicated_plain_tessellation():
    """y/z-periodic cells of the central copy == plain cells of the system tiled 3 x 3."""
    p = uniform(1500, BOUNDS, 4)
    v_per = HostVoronoi().volumes(p, BOUNDS, PERIODIC)
    ly = BOUNDS[1][1] - BOUNDS[1][0]
    lz = BOUNDS[2][1] - BOUNDS[2][0]
    tiles = [p + np.array([0.0, iy * ly, iz * lz]) for iy in (0, -1, 1) for iz in (0, -1, 1)]
    big = np.concatenate(tiles)
    big_bounds = (BOUNDS[0], (BOUNDS[1][0] - ly, BOUNDS[1][1] + ly),
                  (BOUNDS[2][0] - lz, BOUNDS[2][1] + lz))
    v_plain = HostVoronoi().volumes(big, big_bounds, (False, False, False))
    np.testing.assert_allclose(v_plain[:len(p)], v_per, rtol=1e-10, atol=0)


def test_positions_are_wrapped_in_periodic_axes():
    p = uniform(500, BOUNDS, 5)
    shifted = p + np.array([0.0, 6.0 * 3, -5.0 * 2])  # whole periods in y and z
    a = HostVoronoi().volumes(p, BOUNDS, PERIODIC)
    b = HostVoronoi().volumes(shifted, BOUNDS, PERIODIC)
    np.testing.assert_allclose(a, b, rtol=1e-10)
    w = wrap_into(shifted, BOUNDS, PERIODIC)
    assert np.all(w[:, 1] >= -3.0) and np.all(w[:, 1] < 3.0)


def test_outside_walls_and_duplicates_raise():
    p = uniform(100, BOUNDS, 6)
    bad = p.copy()
    bad[0, 0] = 9.0
    with pytest.raises(ValueError, match="outside the walls"):
        HostVoronoi().volumes(bad, BOUNDS, PERIODIC)
    dup = p.copy()
    dup[1] = dup[0] + 1e-7
    with pytest.raises(ValueError, match="closer than"):
        HostVoronoi().volumes(dup, BOUNDS, PERIODIC)
    # a duplicate across the periodic seam is still a duplicate
    dup = p.copy()
    dup[0, 1] = -3.0
    dup[1] = dup[0] + np.array([0.0, 6.0 - 1e-8, 0.0])
    with pytest.raises(ValueError, match="closer than"):
        HostVoronoi().volumes(dup, BOUNDS, PERIODIC)


def test_particle_on_the_outflow_wall_is_accepted():
    p = uniform(300, BOUNDS, 7)
    p[0, 0] = BOUNDS[0][1]
    v = HostVoronoi().volumes(p, BOUNDS, PERIODIC)
    assert abs(v.sum() - box_volume(BOUNDS)) <= 1e-9 * box_volume(BOUNDS)


def test_volume_fraction_observer():
    rng = np.random.default_rng(8)
    inside = uniform(400, ((0.0, 10.0), (-2.0, 2.0), (-2.0, 2.0)), 8)
    outside = np.column_stack([rng.uniform(-3.0, -0.5, 5), rng.uniform(-2, 2, (5, 2))])
    pos = np.concatenate([inside, outside])
    obs = VoronoiVolumeFraction(HostVoronoi(), x_in=0.0, x_out=10.0, width=4.0,
                                outside_value=-1.0)
    phi = obs.compute(pos)
    assert np.all(phi[400:] == -1.0)
    vol = HostVoronoi().volumes(inside, obs.bounds, obs.periodic)
    np.testing.assert_allclose(phi[:400], PARTICLE_VOLUME / vol, rtol=1e-12)
    assert obs.calls == 1 and obs.seconds > 0


def test_make_backend_names():
    assert isinstance(make_backend("voro++"), HostVoronoi)
    with pytest.raises(ValueError):
        make_backend("qhull")


def test_case1_size_tessellation_completes():
    """150,000 points in the case 1 box (200 x 30 x 30 d): completes, sums to the volume.

    Its time is recorded in docs/performance.md (tools/voronoi_bench.py).
    """
    bounds = ((-100.0, 100.0), (-15.0, 15.0), (-15.0, 15.0))
    p = uniform(150_000, bounds, 9)
    v = HostVoronoi().volumes(p, bounds, PERIODIC)
    assert np.all(v > 0)
    assert abs(v.sum() - box_volume(bounds)) <= 1e-9 * box_volume(bounds)


def test_topology_change_share_of_voronoi_bench():
    """``tools/voronoi_bench.py --topology``: no motion and a small common translation
    (which carries some particles across the periodic faces) change no cell's Delaunay
    tetrahedra; a random drift of a twentieth of the spacing changes most of them."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import voronoi_bench

    bounds = ((0.0, 20.0), (-8.0, 8.0), (-8.0, 8.0))
    pos = uniform(3000, bounds, 4)
    sub = np.flatnonzero((pos[:, 0] > 8.0) & (pos[:, 0] < 12.0))
    change = voronoi_bench.topology_change
    assert change(pos, np.zeros_like(pos), sub, 16.0) == 0.0
    shift = np.broadcast_to([0.3, 0.25, -0.2], pos.shape)  # some cross the y and z faces
    assert np.any(np.abs(pos[:, 1:] + shift[:, 1:]) > 8.0)
    assert change(pos, shift, sub, 16.0) == 0.0
    drift = np.random.default_rng(5).normal(0.0, 0.05, pos.shape)
    assert change(pos, drift, sub, 16.0) > 0.5
