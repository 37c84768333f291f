"""The adaptive Voronoi refresh (voronoi.refresh = 'adaptive') against full rebuilds.

Contracts: a common translation costs nothing and changes nothing; cells kept while their
neighbourhood moved by less than the tolerance are within the documented bound; a region
that moved more, and particles that crossed a wall, are rebuilt; the subset API equals the
full tessellation; the policy's state survives a checkpoint.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from taichi_shock.domain.voronoi.host import HostVoronoi
from taichi_shock.domain.voronoi.refresh import VoronoiVolumeFraction
from taichi_shock.domain.voronoi.taichi_cells import TaichiVoronoi
from taichi_shock.engine.state import ParticleState

X_IN, X_OUT, W = 0.0, 40.0, 8.0


def hard_spheres(n, seed=0, lo=(X_IN + 0.5, -W / 2, -W / 2), hi=(X_OUT - 0.5, W / 2, W / 2)):
    """Random points at least one diameter apart (periodic in y, z), inside the walls."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(lo), np.array(hi)
    pts = np.zeros((0, 3))
    box = np.array([X_OUT - X_IN + 10.0, W, W])
    while len(pts) < n:
        c = lo + (hi - lo) * rng.random((400, 3))
        if len(pts):
            d, _ = cKDTree(np.mod(pts - [X_IN - 5, -W / 2, -W / 2], box),
                           boxsize=box).query(np.mod(c - [X_IN - 5, -W / 2, -W / 2], box))
            c = c[d >= 1.0]
        keep = []
        for p in c:
            if all(np.linalg.norm(p - q) >= 1.0 for q in keep):
                keep.append(p)
        pts = np.concatenate([pts, np.array(keep).reshape(-1, 3)])[:n]
    return pts


def make(positions, policy="adaptive", tol=0.002, backend=None):
    state = ParticleState(len(positions) + 16)
    state.add(positions, np.zeros_like(positions))
    vf = VoronoiVolumeFraction(backend or TaichiVoronoi(), X_IN, X_OUT, W, outside_value=0.1,
                               policy=policy, tolerance_d=tol, slab_d=2.0, reach_d=2.0,
                               full_every=10**6)
    return state, vf


def move(state, new_positions):
    buf = state.position.to_numpy()
    buf[: len(new_positions)] = new_positions
    state.position.from_numpy(buf)


def phi(state):
    return state.phi_v.to_numpy()[: state.n].copy()


def full_phi(positions):
    state, vf = make(positions, policy="full")
    vf.refresh(state)
    return phi(state)


@pytest.fixture(scope="module")
def bed():
    return hard_spheres(1200, seed=3)


def test_first_refresh_builds_every_cell_and_equals_full(cpu64, bed):
    state, vf = make(bed)
    vf.refresh(state)
    assert vf.cells_built == len(bed)
    np.testing.assert_allclose(phi(state), full_phi(bed), rtol=1e-12)


def test_common_translation_costs_nothing_and_changes_nothing(cpu64, bed):
    state, vf = make(bed)
    vf.refresh(state)
    shifted = bed + np.array([0.0, 0.37, -0.21])  # periodic axes: every volume is unchanged
    move(state, shifted)
    vf.refresh(state)
    assert vf.cells_built == len(bed)  # nothing rebuilt after the first refresh
    np.testing.assert_allclose(phi(state), full_phi(shifted), rtol=1e-11)


def test_translation_towards_a_wall_rebuilds_only_near_the_walls(cpu64, bed):
    state, vf = make(bed, tol=0.002)
    vf.refresh(state)
    inner = (bed[:, 0] > X_IN + 0.6) & (bed[:, 0] < X_OUT - 0.6)
    moved = bed.copy()
    moved[inner, 0] += 0.01  # the bed moves, the walls do not
    move(state, moved)
    vf.refresh(state)
    built = vf.cells_built - len(bed)
    near_wall = (bed[:, 0] < X_IN + 4.0) | (bed[:, 0] > X_OUT - 4.0)
    assert 0 < built <= near_wall.sum()
    ref = full_phi(moved)
    got = phi(state)
    np.testing.assert_allclose(got[near_wall], ref[near_wall], rtol=1e-11)
    # away from the walls a common translation leaves the cells as they were
    np.testing.assert_allclose(got[~near_wall], ref[~near_wall], rtol=1e-10)


def test_small_relative_motion_keeps_cells_within_the_bound(cpu64, bed):
    tol = 0.004
    state, vf = make(bed, tol=tol)
    vf.refresh(state)
    rng = np.random.default_rng(7)
    # relative displacements below the tolerance: the accumulated spread stays under it
    step = rng.uniform(-1, 1, bed.shape) * (0.2 * tol / np.sqrt(3.0))
    moved = bed + step
    move(state, moved)
    vf.refresh(state)
    kept = vf.cells_built - len(bed) < len(bed)
    assert kept
    ref = full_phi(moved)
    err = np.abs(phi(state) - ref) / ref
    assert err.max() <= 3.0 * tol  # documented bound for cells of about one diameter
    assert err.max() > 0.0  # some cells really were kept (not rebuilt)


def test_a_stirred_region_is_rebuilt_and_the_rest_kept(cpu64, bed):
    tol = 0.002
    state, vf = make(bed, tol=tol)
    vf.refresh(state)
    rng = np.random.default_rng(11)
    moved = bed.copy()
    hot = (bed[:, 0] > 18.0) & (bed[:, 0] < 22.0)
    moved[hot] += rng.normal(0.0, 0.02, (hot.sum(), 3))
    move(state, moved)
    before = vf.cells_built
    vf.refresh(state)
    built = vf.cells_built - before
    ref = full_phi(moved)
    got = phi(state)
    # the stirred slabs and their neighbours (reach_d) are exact again
    window = (bed[:, 0] > 18.0 - 6.0) & (bed[:, 0] < 22.0 + 6.0)
    np.testing.assert_allclose(got[window], ref[window], rtol=1e-11)
    assert built < len(bed)  # far slabs (and the resting walls) were not rebuilt
    far = (bed[:, 0] > 4.0) & ~window & (bed[:, 0] < X_OUT - 4.0)
    np.testing.assert_array_equal(got[far], full_phi(bed)[far])


def test_accumulated_spread_eventually_rebuilds(cpu64, bed):
    tol = 0.002
    state, vf = make(bed, tol=tol)
    vf.refresh(state)
    rng = np.random.default_rng(5)
    pos = bed.copy()
    builds = []
    reach = 0.0  # bounds any pair's relative displacement over any stretch of the walk
    for _ in range(12):
        step = rng.uniform(-1, 1, pos.shape) * (0.15 * tol)
        reach += 2.0 * np.linalg.norm(step, axis=1).max()
        pos = pos + step
        move(state, pos)
        before = vf.cells_built
        vf.refresh(state)
        builds.append(vf.cells_built - before)
    # the first steps stay below the tolerance, later ones pass it
    assert builds[0] < len(bed) // 10 and sum(builds) >= len(bed)
    ref = full_phi(pos)
    err = np.abs(phi(state) - ref) / ref
    assert np.sqrt(np.mean(err**2)) <= 3.0 * tol  # typical error: the documented scale
    assert err.max() <= 3.0 * reach  # and never more than the true relative motion allows


def test_particles_crossing_a_wall_rebuild_their_slabs(cpu64, bed):
    state, vf = make(bed)
    vf.refresh(state)
    out = np.argsort(bed[:, 0])[-3:]  # the three nearest the outflow wall
    moved = bed.copy()
    moved[out, 0] = X_OUT + 0.7  # they leave the tessellated region
    move(state, moved)
    vf.refresh(state)
    got = phi(state)
    assert np.all(got[out] == 0.1)  # outside value
    inside = moved[:, 0] <= X_OUT
    ref = np.full(len(bed), 0.1)
    ref[inside] = full_phi(moved[inside])
    near = moved[:, 0] > X_OUT - 8.0
    np.testing.assert_allclose(got[near], ref[near], rtol=1e-11)


def test_policy_state_round_trips(cpu64, bed):
    state, vf = make(bed)
    vf.refresh(state)
    move(state, bed + 1e-4)
    vf.refresh(state)
    d = vf.state_dict()
    _, other = make(bed)
    other.load_state_dict(d)
    np.testing.assert_array_equal(other.accumulated, vf.accumulated)
    assert np.isfinite(vf.accumulated).all() and vf.accumulated.max() > 0
    other.load_state_dict(None)
    assert np.isinf(other.accumulated).all()


@pytest.mark.parametrize("backend", [TaichiVoronoi, HostVoronoi])
def test_subset_equals_the_full_tessellation(cpu64, bed, backend):
    bounds = ((X_IN, X_OUT), (-W / 2, W / 2), (-W / 2, W / 2))
    full = HostVoronoi().volumes(bed, bounds)
    sub = np.array([5, 0, 999, 17, 400, 1199])
    got = backend().volumes(bed, bounds, subset=sub)
    np.testing.assert_allclose(got, full[sub], rtol=1e-10)


def test_unknown_policy_is_refused():
    with pytest.raises(ValueError, match="adaptive"):
        VoronoiVolumeFraction(HostVoronoi(), X_IN, X_OUT, W, policy="sometimes")


def test_slab_moments_kernel_equals_the_numpy_reference(cpu64):
    """The per-slab displacement moments and entry/exit events, taken on the device from
    the state's fields, against NumPy over host copies: equal bit for bit. Holes, particles
    never refreshed (VCHECK_UNSET), entries, exits and displacements across the periodic
    y and z boundaries are all present."""
    from taichi_shock.domain.voronoi.refresh import FIXED_SCALE, slab_moments
    from taichi_shock.engine.state import VCHECK_UNSET

    rng = np.random.default_rng(11)
    n, nslab, slab = 3000, 20, 2.0
    pos = np.column_stack([rng.uniform(-3, 43, n), rng.uniform(-W / 2, W / 2, (n, 2))])
    prev = pos + rng.normal(0, 0.4, (n, 3))
    prev[:, 1:] = np.mod(prev[:, 1:] + W / 2, W) - W / 2  # wrapped: minimum image needed
    prev[rng.random(n) < 0.05] = VCHECK_UNSET
    active = (rng.random(n) > 0.1).astype(np.int32)
    state = ParticleState(n)
    state.load_numpy({"position": pos, "x_vcheck": prev, "active": active})
    mom, event = slab_moments(state, (X_IN, X_OUT), slab, W, nslab, serial=True)
    act = active == 1
    inside = act & (pos[:, 0] >= X_IN) & (pos[:, 0] <= X_OUT)
    was = act & (prev[:, 0] >= X_IN) & (prev[:, 0] <= X_OUT)
    both = inside & was
    d = pos[both] - prev[both]
    d[:, 1:] -= W * np.round(d[:, 1:] / W)
    s = np.clip(np.floor((pos[both, 0] - X_IN) / slab).astype(int), 0, nslab - 1)
    ref = np.column_stack([np.bincount(s, minlength=nslab)]
                          + [np.bincount(s, d[:, a], minlength=nslab) for a in range(3)]
                          + [np.bincount(s, (d * d).sum(axis=1), minlength=nslab)])
    np.testing.assert_array_equal(mom, ref)
    changed = inside != was
    xs = np.where(inside, pos[:, 0], prev[:, 0])[changed]
    ref_event = np.zeros(nslab, dtype=np.int32)
    ref_event[np.clip(np.floor((xs - X_IN) / slab).astype(int), 0, nslab - 1)] = 1
    assert changed.sum() > 50 and both.sum() > 1000
    np.testing.assert_array_equal(event, ref_event)
    # the parallel form (GPUs): fixed-point sums, within half a unit a particle of the
    # reference, and the same bits from call to call whatever the order of the additions
    mom2, event2 = slab_moments(state, (X_IN, X_OUT), slab, W, nslab, serial=False)
    np.testing.assert_array_equal(mom2[:, 0], ref[:, 0])
    assert np.all(np.abs(mom2 - ref) <= 0.5 * ref[:, :1] / FIXED_SCALE + 1e-12 * np.abs(ref))
    np.testing.assert_array_equal(event2, ref_event)
    for _ in range(3):
        again, _ = slab_moments(state, (X_IN, X_OUT), slab, W, nslab, serial=False)
        np.testing.assert_array_equal(again, mom2)


def test_periodic_full_rebuild_counts_from_the_last_full_refresh(cpu64, bed):
    """full_every bounds how many refreshes a cell can be kept; a full refresh asked for (a
    sample) restarts that count, so the periodic one is not spent on cells just built."""
    state, vf = make(bed, tol=1e9)  # nothing ever goes stale by displacement
    vf.full_every = 3
    vf.refresh(state)  # first: everything (accumulated sums unknown)
    assert vf.full_refreshes == 1
    vf.refresh(state)
    vf.refresh(state, full=True)  # a sample
    assert vf.full_refreshes == 2
    vf.refresh(state)
    vf.refresh(state)
    assert vf.full_refreshes == 2  # two since the sample's
    vf.refresh(state)
    assert vf.full_refreshes == 3  # the third since it


def test_retried_and_host_cells_are_counted(cpu64, bed):
    """Cells the Taichi backend redid with larger storage, or left to the host, are counted
    in the refresh's totals (and so in a run's summary and the shock bench), never hidden."""
    state, vf = make(bed)
    vf.refresh(state)
    assert vf.stats()["cells_retried"] == 0 and vf.stats()["cells_from_host"] == 0
    tiny = TaichiVoronoi(max_planes=12, max_triangles=16, max_candidates=32, retry_factor=1)
    state, vf = make(bed, backend=tiny)
    vf.refresh(state)
    first = vf.stats()
    assert first["cells_retried"] == tiny.stats["retried"] > 0
    assert first["cells_from_host"] == tiny.stats["host"] > 0
    np.testing.assert_allclose(phi(state), full_phi(bed), rtol=1e-12)
    vf.load_state_dict(vf.state_dict())  # the totals travel in checkpoints
    assert vf.stats()["cells_from_host"] == first["cells_from_host"]
