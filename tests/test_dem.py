"""DEMEngine: conservation, stability, a rebuild criterion that never misses a contact."""

import numpy as np
import pytest
import taichi as ti

from taichi_shock.benchmarks.bench import TIME_UNIT_S, table1_contact
from taichi_shock.engine.backend import init_taichi
from taichi_shock.engine.dem import DEMEngine
from taichi_shock.engine.geometry import Box, brute_force_pairs, minimum_image
from taichi_shock.engine.state import ParticleState
from taichi_shock.physics.contact import HertzContact

DT = 1e-8 / TIME_UNIT_S  # 1e-8 s in bench units (d, m_p, 1 m/s)


def _lattice_gas(side: int, spacing: float, speed: float, seed: int):
    rng = np.random.default_rng(seed)
    g = (np.arange(side) + 0.5) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x += rng.uniform(-0.1, 0.1, x.shape) * (spacing - 1.0)
    v = rng.normal(0.0, speed, x.shape)
    v -= v.mean(axis=0)
    return x, v, side * spacing


def test_momentum_conserved_periodic_gas(arch):
    x, v, L = _lattice_gas(4, 1.25, 10.0, seed=3)  # 64 particles, phi ~ 0.27, 10 m/s
    state = ParticleState(len(x))
    state.add(x, v)
    eng = DEMEngine(state, table1_contact(0.7), Box.periodic_cube(L), dt=DT, skin=0.1)
    eng.compute_forces()
    p0 = state.velocity.to_numpy().sum(axis=0)
    scale = np.linalg.norm(v, axis=1).sum()
    eng.run(10_000)
    vel = state.velocity.to_numpy()
    assert np.isfinite(vel).all()
    assert np.abs(vel.sum(axis=0) - p0).max() < 1e-12 * scale
    assert eng.rebuilds > 1
    # there were collisions: the gas lost energy (e = 0.7)
    assert (vel**2).sum() < 0.999 * (v**2).sum()


def test_dense_fcc_stable(arch):
    """FCC at phi = 0.55, random 10 m/s velocities, e = 0.4, 1e4 steps."""
    cells = 3
    a = (4 * np.pi / 6 / 0.55) ** (1 / 3)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = ((g[:, None, :] + base[None]) * a).reshape(-1, 3) + 0.25 * a
    rng = np.random.default_rng(7)
    u = rng.normal(size=x.shape)
    v = 10.0 * u / np.linalg.norm(u, axis=1, keepdims=True)
    v -= v.mean(axis=0)
    n = len(x)
    state = ParticleState(n)
    state.add(x, v)
    eng = DEMEngine(state, table1_contact(0.4), Box.periodic_cube(cells * a), dt=DT,
                    skin=0.1, track_overlap=True)
    eng.compute_forces()
    eng.run(10_000)
    d = state.to_numpy()
    assert state.n_active == n
    assert sorted(d["pid"].tolist()) == list(range(n))
    assert np.isfinite(d["position"]).all() and np.isfinite(d["velocity"]).all()
    assert ((d["position"] >= 0) & (d["position"] <= cells * a)).all()
    assert 0.0 < eng.max_overlap_seen() < 0.01
    assert eng.max_overlap() < 0.01


def _random_spheres(rng, n, lo, hi, box):
    out = np.zeros((0, 3))
    while len(out) < n:
        p = rng.uniform(lo, hi)
        d = minimum_image(out - p, box)
        if (np.einsum("ij,ij->i", d, d) > 1.0).all():
            out = np.vstack([out, p])
    return out


SOFT = HertzContact.for_spheres(0.5, 1.0, 0.029, 0.35, 0.7)  # dt = 1: t_c ~ 30 steps


def _soft_engine(x, v, box):
    """(state, engine) of unit spheres at x, v with the soft contact, dt = 1, skin 0.1;
    forces computed."""
    state = ParticleState(len(x))
    state.add(x, v)
    eng = DEMEngine(state, SOFT, box, dt=1.0, skin=0.1)
    eng.compute_forces()
    return state, eng


def test_rebuild_criterion_never_misses_a_contact_in_streaming_flow(arch):
    """Shock-frame-like flow: a rigid stream at u0 = 0.03 d/step runs into slow particles.
    Every step, every touching pair must be in the list."""
    rng = np.random.default_rng(11)
    box = Box.channel(-14.0, 14.0, 4.4)
    x = _random_spheres(rng, 120, np.array([-13.0, 0, 0]), np.array([6.0, 4.4, 4.4]), box)
    u0 = 0.03
    v = np.zeros_like(x)
    up = x[:, 0] < -4.0
    v[up, 0] = u0  # upstream: rigid free stream
    v[~up] = rng.normal(0, 0.003, ((~up).sum(), 3)) + [0.3 * u0, 0, 0]
    state, eng = _soft_engine(x, v, box)
    touched = 0
    for _ in range(300):
        eng.step()
        pos = state.position.to_numpy()[: state.n]
        contacts = brute_force_pairs(pos, box, 1.0)
        touched += len(contacts)
        assert contacts <= eng.nlist.pairs()
    assert touched > 0
    assert eng.rebuilds < 300 / 2  # max|dx| > skin/2 would rebuild every ~2 steps

    # a common stream with small fluctuations: the translation does not count at all
    v2 = rng.normal(0, 0.001, x.shape) + [u0, 0, 0]
    state.load_numpy({"position": x, "velocity": v2})
    eng.invalidate()
    eng.compute_forces()
    r0 = eng.rebuilds
    for _ in range(300):
        eng.step()
        assert brute_force_pairs(state.position.to_numpy()[: state.n], box, 1.0) \
            <= eng.nlist.pairs()
    assert eng.rebuilds - r0 < 300 / 10


def _reference_forces(x, v, box, contact):
    """Hertz contact forces (per unit mass) by brute force over minimum-image pairs."""
    d = minimum_image(x[:, None, :] - x[None, :, :], box)
    r = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    np.fill_diagonal(r, np.inf)
    delta = np.clip(1.0 - r, 0.0, None)
    n = d / r[..., None]
    vn = np.einsum("ijk,ijk->ij", v[:, None, :] - v[None, :, :], n)
    f = contact.kn_coefficient * delta**1.5 - contact.gn_coefficient * delta**0.25 * vn
    return np.einsum("ij,ijk->ik", np.where(delta > 0, f, 0.0), n)


@pytest.mark.parametrize("box", [Box.periodic_cube(4.5), Box.periodic_cube(7.0),
                                 Box.channel(-3.0, 3.0, 4.5)], ids=["cube3", "cube6", "channel"])
def test_contact_forces_across_periodic_faces_equal_brute_force(arch, box):
    """Rows near a periodic face take the minimum image, the others skip it
    (VerletList.image_free): the forces equal a brute-force sum over minimum-image pairs,
    at the build and after particles crossed faces with no rebuild in between; positions
    placed outside the box on a periodic axis are wrapped at the build."""
    rng = np.random.default_rng(5)
    lo, hi = np.array(box.lower), np.array(box.upper)
    periodic = [a for a in range(3) if box.periodic[a]]
    n = int(0.35 * np.prod(hi - lo) / (np.pi / 6))
    x = _random_spheres(rng, n, lo, hi, box)
    x[:, periodic] += rng.uniform(0.0, 0.03, (n, len(periodic)))  # overlaps of a few % d
    x[:, periodic] = np.mod(x[:, periodic] - lo[periodic], (hi - lo)[periodic]) + lo[periodic]
    x[::7, periodic[0]] += (hi - lo)[periodic[0]]  # placed off the box: wrapped at the build
    v = rng.normal(0.0, 0.01, x.shape)  # ~0.01 d per step: faces crossed between rebuilds
    state, eng = _soft_engine(x, v, box)
    crossed = 0
    for k in range(30):
        if k:
            before, r0 = state.to_numpy(), eng.rebuilds
            eng.first_half()
            eng.compute_forces()
            after = state.to_numpy()
            if eng.rebuilds == r0:  # the list of `before` still serves `after`
                step = after["position"][np.argsort(after["pid"])] \
                    - before["position"][np.argsort(before["pid"])]
                crossed += int((np.abs(step[:, periodic]) > 1.0).sum())
        d = state.to_numpy()  # velocities: the half-step ones the forces saw
        pos = d["position"][:, periodic]
        assert ((pos >= lo[periodic]) & (pos < hi[periodic])).all()
        ref = _reference_forces(d["position"], d["velocity"], box, SOFT)
        scale = np.abs(ref).max()
        assert scale > 0
        np.testing.assert_allclose(d["force"], ref, rtol=0, atol=1e-11 * scale)
        eng.second_half()
    assert crossed > 0


def test_step_parts_equal_step_and_run(arch):
    x, v, L = _lattice_gas(4, 1.2, 10.0, seed=5)
    state = ParticleState(len(x), force_components=True)
    eng = DEMEngine(state, table1_contact(0.7), Box.periodic_cube(L), dt=DT)
    results = []
    for mode in ("parts", "step", "run"):  # one engine (compiled once), reloaded each time
        state.load_numpy({"position": x, "velocity": v})
        eng.invalidate()
        eng.compute_forces()
        if mode == "run":
            eng.run(400)
        else:
            for _ in range(400):
                if mode == "step":
                    eng.step()
                else:
                    eng.first_half()
                    eng.compute_forces()
                    eng.second_half()
        d = state.to_numpy()
        o = np.argsort(d["pid"])
        np.testing.assert_array_equal(d["f_contact"], d["force"])
        results.append((d["position"][o], d["velocity"][o]))
    for xr, vr in results[1:]:
        np.testing.assert_allclose(xr, results[0][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(vr, results[0][1], rtol=0, atol=1e-9)


def test_insertion_invalidate(arch):
    box = Box.channel(-5.0, 5.0, 4.0)
    state = ParticleState(10)
    state.add(np.array([[0.0, 2.0, 2.0]]), np.zeros((1, 3)))
    eng = DEMEngine(state, table1_contact(0.7), box, dt=DT)
    eng.compute_forces()
    assert eng.contact_count() == 0
    state.add(np.array([[0.999, 2.0, 2.0]]), np.zeros((1, 3)))
    eng.invalidate()
    eng.compute_forces()
    assert eng.contact_count() == 1
    f = state.force.to_numpy()[:2]
    pid = state.pid.to_numpy()[:2]
    assert f[pid == 1][0, 0] > 0 > f[pid == 0][0, 0]
    # a deletion leaves a hole (not compacted): sorted to the end, no force on anyone
    act = state.active.to_numpy()
    act[:2][pid == 0] = 0
    state.active.from_numpy(act)
    eng.invalidate()
    eng.compute_forces()
    assert eng.contact_count() == 0 and eng.nlist.n_active == 1
    assert not state.force.to_numpy()[:2].any()
    assert state.pid.to_numpy()[0] == 1 and state.active.to_numpy()[1] == 0


@pytest.mark.parametrize("precision", ["f32"])
def test_single_precision_runs(arch, precision):
    init_taichi(arch, precision)
    try:
        x, v, L = _lattice_gas(4, 1.25, 10.0, seed=3)
        state = ParticleState(len(x), dtype=ti.f32)
        state.add(x, v)
        eng = DEMEngine(state, table1_contact(0.7), Box.periodic_cube(L), dt=DT)
        eng.compute_forces()
        eng.run(2000)
        vel = state.velocity.to_numpy()
        assert vel.dtype == np.float32 and np.isfinite(vel).all()
        assert eng.rebuilds >= 1
    finally:
        init_taichi(arch, "f64")


@pytest.mark.parametrize("box", ["cube", "channel"])
def test_pooled_passes_equal_plain_passes(cpu64, monkeypatch, box):
    """The pooled schedule's single-task multi-step kernel (the CPU's) gives the plain
    schedule's result (a GPU's kernels, on the CPU) bit for bit, rebuilds included, whatever
    the number of loop iterations it is given (one: a single worker does every pass; 3 or
    700: one block, extra iterations that find nothing to do; the production setting: one
    block per thread). It runs the passes in sweeps of two, the second a few runs behind
    the first: the criterion must have fired after first passes (the second is then
    discarded) and after second ones. Periodic x (the second pass's runs whose rows reach
    across it go last) and open x (the shock runs' channel). Then short run() calls, whose
    first half-step and criterion the pooled launch does: the criterion must have fired
    there too (the launch then returns 0 and the host rebuilds). One pooled engine for
    every setting: each engine compiles its own kernels."""
    x, v, L = _lattice_gas(12, 1.25, 10.0, seed=11)
    if box == "cube":
        b = Box.periodic_cube(L)
    else:  # open x with a margin: the gas spreads a little beyond the lattice
        b = Box((-2.0, 0.0, 0.0), (L + 2.0, L, L), (False, True, True))
    engines = {s: DEMEngine(ParticleState(len(x)), table1_contact(0.7), b, dt=DT, schedule=s)
               for s in ("plain", "pooled")}
    eng = engines["pooled"]
    pooled = eng._pool_workers
    kernel = eng._fused_steps_pool
    codes = []

    def recorded(*args):
        code = kernel(*args)
        codes.append(code)
        return code

    eng._fused_steps_pool = recorded
    out = {}
    run_min = eng.POOL_RUN_MIN
    # (name, engine, loop iterations, fewest chunks a run holds): runs of one chunk give
    # the most runs a pass (the longest dependency plans)
    modes = [("plain", engines["plain"], 0, run_min), (pooled(), eng, pooled(), run_min),
             (1, eng, 1, run_min), (3, eng, 3, run_min), (700, eng, 700, run_min),
             ("runs of 1", eng, pooled(), 1)]
    for mode, e, n_it, fewest in modes:
        state = e.state
        monkeypatch.setattr(e, "POOL_RUN_MIN", fewest)
        state.load_numpy({"position": x, "velocity": v})
        e.invalidate()
        e.compute_forces()
        r0 = e.rebuilds
        if e is eng:
            monkeypatch.setattr(e, "_pool_workers", lambda n_it=n_it: n_it)
        e.run(1000)
        for i in range(240):  # 2 in 5 steps are a launch's first half-step
            e.run(2 + i % 2)
        d = state.to_numpy()
        o = np.argsort(d["pid"])
        out[mode] = (d["position"][o], d["velocity"][o], d["force"][o], e.rebuilds - r0)
    assert engines["plain"]._pool_workers() == 0
    assert out["plain"][3] >= 3  # the criterion fired inside the multi-step launches
    fired = {-c % 2 for c in codes if c < 0}
    assert fired == {0, 1}, f"fired only after {'first' if 1 in fired else 'second'} passes"
    assert 0 in codes, "the criterion never fired on a pooled launch's first half-step"
    for mode in out:
        for a, b in zip(out["plain"], out[mode], strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"pool iterations {mode}")


@pytest.mark.parametrize("box,kernel", [("cube", "pooled"), ("channel", "pooled"),
                                        ("cube", "plain")])
def test_stepped_bounds_contain_measured_displacements(arch, box, kernel):
    """run()'s passes after a launch's first bound their steps dt v instead of measuring
    each displacement against its build position, and the check adds those bounds to the
    chunks' bounds of the check before. After 120 passes (no rebuild: a wide skin), every
    particle's measured displacement lies in its chunk's bounds, in a colliding gas whose
    particles start at the periodic faces (so they wrap). And the stepped criterion is
    close to the measured one (same start, every pass measured). The pooled schedule's
    kernel (the CPU's: one launch), and the plain schedule's (a GPU's, with its parallel
    check: launches of SUBSTEPS passes). The measured bounds (f32's rule) are forced on
    the f64 engine for the comparison."""
    if kernel == "pooled" and arch != "cpu":
        pytest.skip("the pooled kernel is the CPU's")
    x, v, L = _lattice_gas(9, 1.02, 2.0, seed=4)
    x = (x + 0.5 * 1.02 - 0.004) % L  # a layer 0.004 d inside the upper faces
    if box == "cube":
        b = Box.periodic_cube(L)
    else:
        b = Box((-2.0, 0.0, 0.0), (L + 2.0, L, L), (False, True, True))
    state = ParticleState(len(x))
    eng = DEMEngine(state, table1_contact(0.7), b, dt=DT, skin=0.6,
                    schedule="pooled" if kernel == "pooled" else "plain")
    assert eng.nlist.parallel_check is (kernel != "pooled")
    nl = eng.nlist
    bounds = {}
    for stepped in (True, False):
        eng.stepped_bounds = stepped
        state.load_numpy({"position": x, "velocity": v})
        eng.invalidate()
        eng.compute_forces()
        r0 = nl.rebuilds
        eng.run(121)  # the first half-step, then 120 passes (15 x SUBSTEPS)
        assert nl.rebuilds == r0, "the criterion fired: widen the skin"
        bounds[stepped] = nl.last_bound.to_numpy()
        if stepped:
            n = nl.n_active
            cs = nl.chunk_start.to_numpy()[: nl.nchunks[None] + 1]
            c = np.searchsorted(cs, np.arange(n), side="right") - 1
            lo, hi = nl.kept_lo.to_numpy()[c], nl.kept_hi.to_numpy()[c]
            m2 = nl.kept_max2.to_numpy()[c]
            pos, ref = state.position.to_numpy()[:n], nl.x_ref.to_numpy()[:n]
            d = minimum_image(pos - ref, b)
            assert ((lo <= d) & (d <= hi)).all()
            assert (np.einsum("ij,ij->i", d, d) <= m2).all()
            assert (np.abs(pos - ref) > 0.5 * L).any(axis=1).sum() >= 20  # wrapped
            assert np.sqrt(m2).max() > 0.05  # the particles moved some way
    assert (bounds[True] >= bounds[False]).all()
    assert (bounds[True] <= 1.05 * bounds[False]).all(), bounds


def test_parallel_check_equals_serial_check(arch, monkeypatch):
    """The plain schedule's rebuild check, merged in parallel (chunks into groups, groups
    into slabs: a GPU's, with the chunk table filled in parallel), builds the same tables
    as the pooled schedule's serial loop (the CPU's) and fires when the serial merge does,
    with the same bounds, bit for bit, over step()'s check (fused with the forces). Groups
    of 8 chunks, so that every slab holds several. run()'s plain kernel calls the same check
    (test_pooled_passes_equal_plain_passes compares the two schedules' run())."""
    from taichi_shock.engine.verlet import VerletList

    if arch != "cpu":
        pytest.skip("the pooled schedule (its serial check) is the CPU's")
    x, v, L = _lattice_gas(12, 1.25, 10.0, seed=5)
    engines = {}
    monkeypatch.setattr(VerletList, "CHECK_GROUP", 8)
    for parallel in (False, True):
        state = ParticleState(len(x))
        state.add(x, v)
        eng = DEMEngine(state, table1_contact(0.7), Box.periodic_cube(L), dt=DT,
                        schedule="plain" if parallel else "pooled")
        assert eng.nlist.parallel_check is parallel
        eng.compute_forces()
        engines[parallel] = eng

    def tables(nl):
        nc, ng = nl.nchunks[None], nl.ngroups[None]
        return (nc, ng, nl.chunk_start.to_numpy()[: nc + 1], nl.chunk_slab.to_numpy()[:nc],
                nl.group_chunk0.to_numpy()[: ng + 1], nl.slab_group0.to_numpy(),
                nl.slab_start.to_numpy())

    def same_tables():  # a GPU lays out the chunks in parallel, the CPU in one loop
        for a, b in zip(tables(engines[False].nlist), tables(engines[True].nlist),
                        strict=True):
            np.testing.assert_array_equal(a, b)

    def groups_partition_slabs(nl):
        """Groups cut the chunks into consecutive runs of 1..G chunks, each in one slab,
        the slab's groups [slab_group0[s], slab_group0[s + 1])."""
        nc, ng = nl.nchunks[None], nl.ngroups[None]
        slab_of = nl.chunk_slab.to_numpy()[:nc]
        g0 = nl.group_chunk0.to_numpy()[: ng + 1]
        sg = nl.slab_group0.to_numpy()
        assert g0[0] == 0 and g0[-1] == nc
        assert ((np.diff(g0) >= 1) & (np.diff(g0) <= VerletList.CHECK_GROUP)).all()
        assert sg[0] == 0 and sg[-1] == ng
        for slab in range(nl.nslab):
            for g in range(sg[slab], sg[slab + 1]):
                assert (slab_of[g0[g]:g0[g + 1]] == slab).all()

    nl = engines[True].nlist
    assert nl.ngroups[None] >= 2 * nl.nslab  # slabs of several groups
    same_tables()
    groups_partition_slabs(nl)
    bounds = {True: [], False: []}
    for _ in range(300):
        for parallel, eng in engines.items():
            eng.step()
            bounds[parallel].append(eng.nlist.last_bound.to_numpy())
    np.testing.assert_array_equal(np.array(bounds[True]), np.array(bounds[False]))
    assert engines[True].rebuilds == engines[False].rebuilds >= 3
    same_tables()

    # every chunk counts: with all bounds empty but one chunk's (a displacement box wider
    # than the skin), the check must fire, whichever group and slab that chunk is in
    for eng in engines.values():
        nl = eng.nlist
        big = 2.0 * nl.skin
        for c in range(nl.nchunks[None]):
            lo = np.full((2 * nl.max_chunks, 3), 1e30)
            hi = -lo
            m2 = np.zeros(2 * nl.max_chunks)
            lo[c], hi[c], m2[c] = -big, big, (2.0 * big) ** 2
            nl.chunk_lo.from_numpy(lo)
            nl.chunk_hi.from_numpy(hi)
            nl.chunk_max2.from_numpy(m2)
            assert nl.needs_rebuild(), f"chunk {c} ignored (parallel: {nl.parallel_check})"
        eng.invalidate()
    ends = [eng.state.to_numpy() for eng in engines.values()]
    for key in ("position", "velocity", "pid"):
        np.testing.assert_array_equal(ends[0][key], ends[1][key])
