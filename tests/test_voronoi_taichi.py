"""Taichi Voronoi backend against the host backend (Voro++), on every arch.

Every particle's volume must equal the host's to 1e-10 relative (both in f64); the volumes
must sum to the domain volume; overflowing or non-converged cells must be recomputed (retry,
then host), never returned wrong.
"""

import numpy as np
import pytest
from geometry import box_volume, uniform
from scipy.spatial import ConvexHull, Voronoi, cKDTree

from taichi_shock.domain.voronoi.backends import make_backend
from taichi_shock.domain.voronoi.host import HostVoronoi
from taichi_shock.domain.voronoi.taichi_cells import (
    OK,
    TaichiVoronoi,
    auto_backend,
    self_check,
)

BOUNDS = ((-7.0, 7.0), (-3.5, 3.5), (-3.0, 3.0))
PERIODIC = (False, True, True)
RTOL = 1e-10


def random_sequential_addition(n_target, bounds, seed, diameter=1.0, tries=400):
    """Non-overlapping unit spheres (centres inside the walls, periodic in y and z)."""
    rng = np.random.default_rng(seed)
    lo = np.array([b[0] for b in bounds])
    length = np.array([b[1] - b[0] for b in bounds])
    box = np.array([length[0] + 2.0 * diameter + 1.0, length[1], length[2]])
    pts = np.zeros((0, 3))
    for _ in range(tries):
        cand = rng.random((max(16, n_target // 8), 3)) * length
        if len(pts):
            d, _ = cKDTree(pts, boxsize=box).query(cand, k=1)
            cand = cand[d >= diameter]
        # greedy within the batch: drop any candidate closer than d to an earlier one
        pairs = cKDTree(cand, boxsize=box).query_pairs(diameter, output_type="ndarray")
        keep = np.ones(len(cand), bool)
        if len(pairs):
            keep[pairs.max(axis=1)] = False
        pts = np.concatenate([pts, cand[keep]])[:n_target]
        if len(pts) >= n_target:
            break
    return pts + lo


def lattice(kind, counts, a):
    """Exact lattice points of cubic cells of side a, offset so none lies on a wall."""
    basis = {"sc": [[0, 0, 0]],
             "bcc": [[0, 0, 0], [0.5, 0.5, 0.5]],
             "fcc": [[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]]}[kind]
    idx = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), -1)
    idx = idx.reshape(-1, 1, 3) + np.array(basis, float)[None] + 0.25
    return (idx.reshape(-1, 3) * a), tuple((0.0, c * a) for c in counts), len(basis)


def assert_matches_host(p, bounds, periodic=PERIODIC, backend=None, rtol=RTOL):
    tv = backend or TaichiVoronoi()
    got = tv.volumes(p, bounds, periodic)
    ref = HostVoronoi().volumes(p, bounds, periodic)
    rel = np.abs(got - ref) / ref
    assert rel.max() <= rtol, f"worst particle {rel.argmax()}: rel {rel.max():.3g}"
    total = box_volume(bounds)
    assert abs(got.sum() - total) <= 1e-9 * total
    return tv, got


def test_uniform_random(arch):
    tv, _ = assert_matches_host(uniform(3000, BOUNDS, 1), BOUNDS)
    assert tv.stats["host"] == 0


def test_hard_sphere_like(arch):
    p = random_sequential_addition(650, ((-9.0, 9.0), (-4.0, 4.0), (-4.0, 4.0)), 2)
    assert len(p) == 650
    phi = len(p) * np.pi / 6 / (18 * 8 * 8)
    assert phi > 0.29
    d, _ = cKDTree(p).query(p, k=2)
    assert d[:, 1].min() >= 1.0
    tv, _ = assert_matches_host(p, ((-9.0, 9.0), (-4.0, 4.0), (-4.0, 4.0)))
    assert tv.stats["host"] == 0


def qhull_volumes(p, bounds, which):
    """Independent reference: Qhull cells of the y/z-tiled system mirrored at the x walls."""
    ly = bounds[1][1] - bounds[1][0]
    lz = bounds[2][1] - bounds[2][0]
    tiled = np.concatenate([p + np.array([0.0, iy * ly, iz * lz])
                            for iy in (0, -1, 1) for iz in (0, -1, 1)])
    x0, x1 = bounds[0]
    lo_mirror = tiled * np.array([-1.0, 1, 1]) + np.array([2 * x0, 0, 0])
    hi_mirror = tiled * np.array([-1.0, 1, 1]) + np.array([2 * x1, 0, 0])
    vor = Voronoi(np.concatenate([tiled, lo_mirror, hi_mirror]))
    return np.array([ConvexHull(vor.vertices[vor.regions[vor.point_region[i]]]).volume
                     for i in which])


@pytest.mark.parametrize("noise", [1e-2, 1e-4])
def test_lattice_with_noise(arch, noise):
    p, bounds, _ = lattice("fcc", (6, 4, 4), 1.6)
    p = p + noise * np.random.default_rng(3).uniform(-1, 1, p.shape)
    assert_matches_host(p, bounds)


@pytest.mark.parametrize("noise", [1e-7, 1e-9])
def test_nearly_degenerate_lattice(arch, noise):
    """Noise of 1e-7..1e-9 d on an fcc lattice (each vertex nearly 4-fold).

    Here Voro++ itself is off by up to ~1e-9 relative (its tolerance drops the tiny cuts;
    its volumes then sum to the box only to ~1e-11), so the reference is Qhull; the host
    is checked to a looser 1e-8.
    """
    p, bounds, _ = lattice("fcc", (6, 4, 4), 1.6)
    p = p + noise * np.random.default_rng(3).uniform(-1, 1, p.shape)
    tv = TaichiVoronoi()
    got = tv.volumes(p, bounds, PERIODIC)
    assert abs(got.sum() - box_volume(bounds)) <= 1e-13 * box_volume(bounds)
    ref = HostVoronoi().volumes(p, bounds, PERIODIC)
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=0)
    worst = np.argsort(np.abs(got - ref) / ref)[-12:]
    np.testing.assert_allclose(got[worst], qhull_volumes(p, bounds, worst), rtol=1e-12)


@pytest.mark.parametrize("kind", ["sc", "bcc", "fcc"])
def test_exact_lattices_are_degenerate_but_exact(arch, kind):
    """Four or more co-spherical neighbours per vertex: cells of volume a^3 / (basis size)."""
    a = 1.5
    p, bounds, nb = lattice(kind, (5, 4, 3), a)
    tv = TaichiVoronoi()
    v = tv.volumes(p, bounds, PERIODIC)
    # sc and bcc/fcc cells away from the walls are exact; at the walls too, for these offsets
    # only the cells are cut by the walls: compare with the host there
    ref = HostVoronoi().volumes(p, bounds, PERIODIC)
    np.testing.assert_allclose(v, ref, rtol=RTOL, atol=0)
    interior = (p[:, 0] > 1.01 * a) & (p[:, 0] < bounds[0][1] - 1.01 * a)
    np.testing.assert_allclose(v[interior], a**3 / nb, rtol=1e-12)
    assert tv.stats["host"] == 0


def test_fully_periodic_and_plain_boxes(arch):
    p = uniform(800, BOUNDS, 4)
    assert_matches_host(p, BOUNDS, (True, True, True))
    assert_matches_host(p, BOUNDS, (False, False, False))


def test_small_periodic_box_sees_images_several_times(arch):
    """Fewer grid cells per periodic axis than the search block: images repeat."""
    bounds = ((0.0, 2.2), (0.0, 1.7), (0.0, 1.9))
    assert_matches_host(uniform(12, bounds, 5), bounds, (True, True, True))
    assert_matches_host(uniform(12, bounds, 6), bounds)


def test_overflow_is_retried_with_larger_storage(arch):
    """Tiny per-cell storage: the first pass overflows, the retry gets it right."""
    p = uniform(1500, BOUNDS, 7)
    small = TaichiVoronoi(max_planes=12, max_triangles=16, max_candidates=32)
    tv, _ = assert_matches_host(p, BOUNDS, backend=small)
    first = tv.stats["first_pass_status"]
    assert first.get("plane overflow", 0) + first.get("triangle overflow", 0) > 0
    assert tv.stats["retried"] > 0 and tv.stats["host"] == 0
    assert np.count_nonzero(tv.last_status != OK) == tv.stats["retried"]


def test_still_failing_cells_come_from_the_host(arch):
    p = uniform(1500, BOUNDS, 8)
    tiny = TaichiVoronoi(max_planes=12, max_triangles=16, max_candidates=32, retry_factor=1)
    tv, _ = assert_matches_host(p, BOUNDS, backend=tiny)
    assert tv.stats["host"] > 0
    strict = TaichiVoronoi(max_planes=12, max_triangles=16, max_candidates=32, retry_factor=1,
                           host_fallback=False)
    with pytest.raises(RuntimeError, match="failed"):
        strict.volumes(p, BOUNDS, PERIODIC)


def test_search_not_converged_is_retried(arch):
    """One ring of grid cells and a small starting box cannot reach the security radius."""
    p = uniform(1500, BOUNDS, 9)
    short = TaichiVoronoi(max_rings=1, start_box=1.0, points_per_cell=0.3)
    tv, _ = assert_matches_host(p, BOUNDS, backend=short)
    assert tv.stats["first_pass_status"].get("search not converged", 0) > 0


def test_particles_on_walls_and_wrapped_input(arch):
    p = uniform(600, BOUNDS, 10)
    p[:5, 0] = BOUNDS[0][0]
    p[5:10, 0] = BOUNDS[0][1]
    p[10:20, 1] += 7.0 * 3  # whole periods
    got = TaichiVoronoi().volumes(p, BOUNDS, PERIODIC)
    ref = HostVoronoi().volumes(p, BOUNDS, PERIODIC)
    # the host moves a point on the far wall in by 1e-12 of the box length
    np.testing.assert_allclose(got, ref, rtol=1e-9)


def test_self_check_and_auto_backend(arch):
    assert self_check(TaichiVoronoi())
    chosen = auto_backend()
    assert chosen is auto_backend()  # cached verdict
    assert isinstance(chosen, TaichiVoronoi)
    assert isinstance(make_backend("taichi"), TaichiVoronoi)
    assert isinstance(make_backend("auto"), TaichiVoronoi)


def test_f32_scene_precision_still_gives_f64_volumes():
    """Taichi initialised with default_fp = f32 (scene precision): volumes are still f64."""
    from taichi_shock.engine.backend import init_taichi

    init_taichi("cpu", "f32")
    try:
        tv = auto_backend()
        assert isinstance(tv, TaichiVoronoi)
        assert_matches_host(uniform(1000, BOUNDS, 11), BOUNDS, backend=tv)
    finally:
        init_taichi("cpu", "f64")


def test_grid_counting_sort_equals_a_stable_argsort(arch):
    """The device counting sort of the points into grid cells is NumPy's stable argsort of
    the cell index (ties in point order), so the kernel sees the same point order as before;
    points on cell faces and on the far walls are included."""
    rng = np.random.default_rng(5)
    bounds = ((0.0, 12.0), (-3.0, 3.0), (-3.0, 3.0))
    p = np.column_stack([rng.uniform(0, 12, 4000), rng.uniform(-3, 3, (4000, 2))])
    p[:50, 0] = np.round(p[:50, 0])  # on cell faces and walls (0 and 12)
    p[50:60, 0] = 12.0
    be = TaichiVoronoi()
    order, start, fp, ip, pos = be._grid(p, bounds, (False, True, True))
    org, h, g = fp[0:3], fp[3:6], ip[0:3].astype(np.int64)
    idx = np.clip(np.floor((p - org) / h).astype(np.int64), 0, g - 1)
    cid = (idx[:, 0] * g[1] + idx[:, 1]) * g[2] + idx[:, 2]
    ref = np.argsort(cid, kind="stable")
    np.testing.assert_array_equal(order, ref)
    np.testing.assert_array_equal(pos, p[ref])
    counts = np.bincount(cid, minlength=int(np.prod(g)))
    np.testing.assert_array_equal(start, np.concatenate([[0], np.cumsum(counts)]))


def test_auto_fallback_is_reported(monkeypatch, cpu64):
    """voronoi.backend = auto never falls back to the host silently: a failed self-check
    warns with its reason, and the host backend carries it (runs record it)."""
    from taichi_shock.domain.voronoi import taichi_cells as tc

    monkeypatch.setattr(tc, "_VERDICT", {})
    monkeypatch.setattr(tc, "self_check_failure", lambda backend: "a test's reason")
    with pytest.warns(RuntimeWarning, match="a test's reason"):
        backend = make_backend("auto")
    assert isinstance(backend, HostVoronoi)
    assert backend.fallback_reason == "a test's reason"
    with pytest.warns(RuntimeWarning, match="a test's reason"):  # every time it is chosen
        assert make_backend("auto") is backend
    monkeypatch.setattr(tc, "_VERDICT", {})
    monkeypatch.setattr(tc, "self_check_failure", lambda backend: None)
    chosen = make_backend("auto")
    assert isinstance(chosen, TaichiVoronoi)
    assert getattr(chosen, "fallback_reason", None) is None


def test_scratch_layouts_give_the_same_bits(arch):
    """The GPU's interleaved scratch (slot index fastest) and the CPU's slot-contiguous one
    hold the same numbers, so the volumes agree bit for bit (one slot a worker, as on a
    GPU)."""
    p = random_sequential_addition(1500, BOUNDS, 21)
    vols = {}
    for layout in ("slot", "interleaved"):
        tv = TaichiVoronoi(layout=layout, workers=96)
        vols[layout] = tv.volumes(p, BOUNDS, PERIODIC)
        assert tv.stats["host"] == 0
    np.testing.assert_array_equal(vols["slot"], vols["interleaved"])
    with pytest.raises(ValueError, match="layout"):
        TaichiVoronoi(layout="rows")
