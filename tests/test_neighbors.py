"""Cell list + Verlet list against brute force (periodic y/z, open x with clamping)."""

import numpy as np
import pytest
import taichi as ti

from taichi_shock.engine.geometry import Box, brute_force_pairs
from taichi_shock.engine.state import ParticleState
from taichi_shock.engine.verlet import VerletList


def _config(rng, box: Box, n: int) -> np.ndarray:
    lo, hi = np.array(box.lower), np.array(box.upper)
    x = rng.uniform(lo, hi, (n, 3))
    k = n // 8
    # pairs straddling the periodic y and z faces (both wrapped copies inside the box)
    x[:k, 1] = rng.uniform(hi[1] - 0.3, hi[1], k)
    x[k:2 * k, 1] = rng.uniform(lo[1], lo[1] + 0.3, k)
    x[2 * k:3 * k, 2] = rng.uniform(hi[2] - 0.3, hi[2], k)
    x[3 * k:4 * k, 2] = rng.uniform(lo[2], lo[2] + 0.3, k)
    # particles at and beyond the open x bounds (clamped into the edge cells)
    x[4 * k:5 * k, 0] = rng.uniform(lo[0] - 2.5, lo[0] + 0.3, k)
    x[5 * k:6 * k, 0] = rng.uniform(hi[0] - 0.3, hi[0] + 2.5, k)
    x[6 * k] = [lo[0], lo[1], lo[2]]
    x[6 * k + 1] = [hi[0], np.nextafter(hi[1], lo[1]), lo[2] + 0.5]
    return x


def _list_pairs_by_pid(nl, state):
    pid = state.pid.to_numpy()
    return {tuple(sorted((int(pid[i]), int(pid[j])))) for i, j in nl.pairs()}


def test_cell_list_equals_brute_force_channel(arch):
    box = Box.channel(-5.0, 7.3, 4.4)  # 11 x 4 x 4 cells of 1.1 d
    state = ParticleState(450)
    nl = VerletList(state, box, cutoff=1.0, skin=0.1, max_neighbors=4)
    for seed in range(4):  # one list, several random configurations (no recompilation)
        rng = np.random.default_rng(seed)
        x = _config(rng, box, 400 - 10 * seed)
        state.load_numpy({"position": x})
        nl.rebuild()
        ref = brute_force_pairs(x, box, 1.1)  # pid == index in x
        assert _list_pairs_by_pid(nl, state) == ref
        # the sort moved every field together
        d = state.to_numpy()
        np.testing.assert_array_equal(d["position"], x[d["pid"]])
    assert nl.grows >= 1  # 4 slots are too few at this density: the rows grew, none lost


def test_cell_list_equals_brute_force_wide_and_narrow_periodic_axes(arch):
    """A periodic axis of 9 cells (the build adds the wrapped cell's image shift, no
    compare per candidate) beside one of 3 cells (per-candidate minimum image)."""
    box = Box((-5.0, 0.0, 0.0), (7.3, 10.0, 3.4), (False, True, True))  # 11 x 9 x 3 cells
    state = ParticleState(500)
    nl = VerletList(state, box, cutoff=1.0, skin=0.1)
    assert nl.nc == (11, 9, 3)
    for seed in range(3):
        rng = np.random.default_rng(20 + seed)
        x = _config(rng, box, 480 - 20 * seed)
        state.load_numpy({"position": x})
        nl.rebuild()
        assert _list_pairs_by_pid(nl, state) == brute_force_pairs(x, box, 1.1)


def test_cell_list_positions_rounding_onto_a_periodic_top_face(arch):
    """Positions a rounding away from the periodic top faces (whose cell index rounds to
    the count of cells) stay in the top cells, where the build's image shifts expect
    them: the same pairs as brute force."""
    box = Box((-5.0, 0.0, 0.0), (7.3, 6.7, 6.7), (False, True, True))
    state = ParticleState(700)
    nl = VerletList(state, box, cutoff=1.0, skin=0.1)
    assert nl.nc[1] >= 5 and nl.nc[2] >= 5  # image shifts, no per-candidate compare
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        x = _config(rng, box, 640 - 20 * seed)
        for a in (1, 2):
            x[80 * a:80 * a + 10, a] = np.nextafter(box.upper[a], 0.0)
            x[80 * a + 10:80 * a + 20, a] = box.upper[a] - rng.uniform(0.0, 1e-15, 10)
            x[80 * a + 20:80 * a + 30, a] = rng.uniform(box.upper[a] - 1.0, box.upper[a], 10)
        state.load_numpy({"position": x})
        nl.rebuild()
        assert _list_pairs_by_pid(nl, state) == brute_force_pairs(x, box, 1.1)


def test_cell_list_periodic_cube_with_holes(arch):
    rng = np.random.default_rng(5)
    box = Box.periodic_cube(5.0)
    x = rng.uniform(0, 5.0, (300, 3))
    x[:20, 0] = rng.uniform(4.8, 5.0, 20)
    x[20:40, 0] = rng.uniform(0.0, 0.2, 20)
    state = ParticleState(300)
    state.add(x, np.zeros_like(x))
    act = state.active.to_numpy()
    act[::7] = 0  # holes
    state.active.from_numpy(act)
    nl = VerletList(state, box, cutoff=0.8, skin=0.2)
    nl.rebuild()
    keep = np.nonzero(act[:300])[0]
    ref = {(int(keep[i]), int(keep[j])) for i, j in brute_force_pairs(x[keep], box, 1.0)}
    assert _list_pairs_by_pid(nl, state) == ref
    a = state.active.to_numpy()[:300]
    assert nl.n_active == len(keep)
    assert a[: len(keep)].all() and not a[len(keep):].any()  # holes sorted to the end


_LIST_TABLES = ("cell_start", "cell_of", "order", "nbr_count", "row_start", "x_ref",
                "slab_start", "slab_chunk0", "slab_group0", "chunk_start", "chunk_slab",
                "group_chunk0", "nchunks", "ngroups", "disp_lo", "disp_hi", "disp_max2",
                "chunk_lo", "chunk_hi", "chunk_max2")


def test_pooled_rebuild_equals_plain_kernels(arch):
    """The pooled schedule's rebuild (the CPU's: one pooled task, the chunks laid out
    serially) gives what the plain schedule's kernels give (a GPU's: the chunks laid out in
    parallel), bit for bit: every field of the state, the cell, slab and chunk tables, the
    rows, the CSR list and the reset bounds. Off-box particles, holes, rows that overflow
    (the pooled build stops, the host grows them), chunks of 13; the pool's loop with the
    production iterations, one (one worker does every stage), 3 and 700, so that workers
    meet on every stage."""
    from taichi_shock.engine.schedule import pool_workers

    if arch != "cpu":
        pytest.skip("the pooled rebuild is the CPU's")
    box = Box.channel(-5.0, 7.3, 4.4)  # 11 x 4 x 4 cells of 1.1 d
    lists = []
    for schedule in ("plain", "pooled"):
        state = ParticleState(450)
        lists.append(VerletList(state, box, cutoff=1.0, skin=0.1, max_neighbors=4,
                                slab_cells=2, schedule=schedule))
    plain, pooled = lists
    assert plain._pool_workers() == 0 and plain.parallel_check
    assert pool_workers() > 0 and not pooled.parallel_check
    rng = np.random.default_rng(3)
    for mode in (pool_workers(), 1, 3, 700):
        pooled._pool_workers = lambda mode=mode: mode
        x = _config(rng, box, 420)
        v = rng.normal(size=x.shape)
        active = (rng.uniform(size=len(x)) > 0.1).astype(np.int32)
        grows = pooled.grows
        for nl in lists:
            nl.state.load_numpy({"position": x, "velocity": v, "active": active})
            nl.rebuild(13)
        if mode == pool_workers():
            assert pooled.grows > grows  # 4 slots a row overflowed in the pooled build
        assert (plain.n_active, plain.nnz, plain.K) == (pooled.n_active, pooled.nnz,
                                                        pooled.K)
        a, b = plain.state.to_numpy(only_active=False), pooled.state.to_numpy(
            only_active=False)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{mode}: state.{k}")
        for name in _LIST_TABLES:
            np.testing.assert_array_equal(getattr(plain, name).to_numpy(),
                                          getattr(pooled, name).to_numpy(),
                                          err_msg=f"{mode}: {name}")
        np.testing.assert_array_equal(plain.csr.to_numpy()[:plain.nnz],
                                      pooled.csr.to_numpy()[:pooled.nnz])
        keep = np.nonzero(active)[0]
        ref = {(int(keep[i]), int(keep[j])) for i, j in brute_force_pairs(x[keep], box, 1.1)}
        assert _list_pairs_by_pid(pooled, pooled.state) == ref


def test_dense_bed_keeps_its_csr(arch):
    """A dense packing (FCC at phi = 0.6, jiggled: ~11 list neighbours a particle) fills
    its CSR without reallocating it: a new CSR field would recompile every kernel that
    takes it (run()'s pooled one among them), for seconds to a minute mid-run."""
    cells = 4
    a = (4 * np.pi / 6 / 0.6) ** (1 / 3)  # the FCC cell at phi = 0.6: neighbours at 1.077 d
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = ((g[:, None, :] + base[None]) * a).reshape(-1, 3)
    x += np.random.default_rng(3).uniform(-0.02, 0.02, x.shape)
    box = Box.periodic_cube(cells * a)
    state = ParticleState(len(x))
    nl = VerletList(state, box, cutoff=1.0, skin=0.1)
    csr = nl.csr
    state.load_numpy({"position": x})
    nl.rebuild()
    ref = brute_force_pairs(x, box, 1.1)
    assert _list_pairs_by_pid(nl, state) == ref
    assert nl.nnz == 2 * len(ref) > 8 * len(x)  # over twice the 4 a row it once had
    assert nl.csr is csr and nl.grows == 0


def test_periodic_axis_needs_three_cells(arch):
    state = ParticleState(4)
    with pytest.raises(ValueError, match="at least 3"):
        VerletList(state, Box.channel(0.0, 10.0, 3.0), cutoff=1.0, skin=0.1)


def test_schedule_is_named_with_the_allowed_ones(arch):
    state = ParticleState(4)
    with pytest.raises(ValueError, match=r"schedule must be one of \('auto', 'pooled', "
                                         r"'plain'\), got 'fast'"):
        VerletList(state, Box.periodic_cube(5.0), schedule="fast")
    expected = "pooled" if arch == "cpu" else "plain"
    assert VerletList(state, Box.periodic_cube(5.0)).schedule == expected


def test_bytes_per_particle_below_1kib(arch):
    state = ParticleState(1000, dtype=ti.f64, force_components=True)
    nl = VerletList(state, Box.periodic_cube(12.0), cutoff=1.0, skin=0.1)
    assert nl.bytes_per_particle() < 700


@pytest.mark.parametrize("periodic_x", [False, True])
def test_chunks_and_row_reach(arch, periodic_x):
    """The pooled kernel's two premises. Chunks cut every slab of sorted slots into pieces
    of at most the length the rebuild was given, covering [0, n_active) in order. And
    ``row_reach(a, b)`` holds every list neighbour of the slots [a, b) (modulo n_active
    over a periodic x): the second pass of a sweep waits only on the runs it names."""
    box = Box((0.0, 0.0, 0.0), (13.2, 4.4, 5.5), (periodic_x, True, True))  # 12 x 4 x 5 cells
    state = ParticleState(700)
    nl = VerletList(state, box, cutoff=1.0, skin=0.1, max_neighbors=4)
    spans = [(a, a + w) for w in (1, 7, 40, 150) for a in (0, 3, 90, 310, 600)]
    ns = len(spans)
    a_f = ti.field(ti.i32, ns)
    b_f = ti.field(ti.i32, ns)
    lo_f = ti.field(ti.i32, ns)
    hi_f = ti.field(ti.i32, ns)

    @ti.kernel
    def reach():
        for k in range(ns):
            lo_f[k], hi_f[k] = nl.row_reach(a_f[k], b_f[k])

    rng = np.random.default_rng(5)
    state.add(rng.uniform([0, 0, 0], box.upper, (640, 3)), np.zeros((640, 3)))
    for chunk in (nl.chunk, 13):
        state.load_numpy({"position": rng.uniform([0, 0, 0], box.upper, (640, 3))})
        nl.rebuild(chunk)
        n = nl.n_active
        nch = nl.nchunks[None]
        cs = nl.chunk_start.to_numpy()[: nch + 1]
        slab = nl.chunk_slab.to_numpy()[:nch]
        ss = nl.slab_start.to_numpy()[: nl.nslab + 1]
        assert cs[0] == 0 and cs[-1] == n
        assert (np.diff(cs) >= 1).all() and (np.diff(cs) <= chunk).all()
        assert ((ss[slab] <= cs[:-1]) & (cs[1:] <= ss[slab + 1])).all()  # inside one slab
        ok = [(a, min(b, n)) for a, b in spans if a < n]
        a_f.from_numpy(np.array([a for a, _ in ok] + [0] * (len(spans) - len(ok)), np.int32))
        b_f.from_numpy(np.array([b for _, b in ok] + [1] * (len(spans) - len(ok)), np.int32))
        reach()
        lo, hi = lo_f.to_numpy(), hi_f.to_numpy()
        rows = nl.row_start.to_numpy()
        csr = nl.csr.to_numpy()
        for k, (a, b) in enumerate(ok):
            nbrs = csr[rows[a]:rows[b]]
            covered = np.zeros(n, bool)
            covered[np.arange(lo[k], hi[k]) % n] = True
            assert covered[nbrs].all(), (chunk, a, b, lo[k], hi[k])
            assert covered[a:b].all()
            if not periodic_x:
                assert 0 <= lo[k] and hi[k] <= n


def test_neighbour_search_work_is_linear_in_n(cpu64):
    """The search is O(N), shown on its work, not its time: on the bench gas (phi 0.3)
    from 2,000 to 128,000 particles, the cells have a side of at least cutoff + skin and
    their number grows with N, each particle's candidates (the slots of the 27 cells
    around its own, from the list's cell table) are the same per unit of cell volume
    within 2 %, and so are its list entries. An all-pairs search, or cells that grew with
    the box, would fail this."""
    from taichi_shock.benchmarks.bench import bench_engine, bench_workload

    rows = []
    for n in (2000, 16000, 128000):
        nl = bench_engine(bench_workload(n)).nlist
        nl.rebuild()
        assert min(nl.h) >= nl.list_cutoff
        count = np.diff(nl.cell_start.to_numpy()[: nl.ncell + 1]).reshape(nl.nc)
        assert count.sum() == n
        around = sum(np.roll(count, (a, b, c), axis=(0, 1, 2))
                     for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1))
        candidates = float((count * around).sum()) / n
        density = n / float(np.prod(nl.length))
        per_volume = candidates / (27.0 * density * float(np.prod(nl.h)))
        rows.append((nl.ncell / n, candidates, per_volume, nl.nnz / n))
    cells, candidates, per_volume, entries = (np.array(c) for c in zip(*rows, strict=True))
    assert cells.max() / cells.min() < 1.25
    assert candidates.max() < 30.0  # vs N - 1 for all pairs
    assert per_volume.max() / per_volume.min() - 1.0 < 0.02
    assert entries.max() / entries.min() - 1.0 < 0.02


def test_gpu_chunk_follows_the_capacity():
    """The GPU's chunk length: 4 at the paper's 135k-270k particles (>= 33,792 chunks), longer
    only when the chunk count stays above that, never beyond 16."""
    from taichi_shock.engine.verlet import GPU_MIN_CHUNKS, gpu_chunk

    assert gpu_chunk(1000) == gpu_chunk(135_000) == gpu_chunk(270_000) == 4
    assert gpu_chunk(270_336) == gpu_chunk(540_671) == 8
    assert gpu_chunk(540_672) == gpu_chunk(1_000_000) == gpu_chunk(10**8) == 16
    for cap in (2e5, 3e5, 6e5, 2e6, 5e6):
        c = gpu_chunk(int(cap))
        assert c in (4, 8, 16) and (c == 4 or int(cap) // c >= GPU_MIN_CHUNKS)
