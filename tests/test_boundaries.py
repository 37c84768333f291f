"""Open boundaries: inflow insertion (equilibrium hard-sphere fluid at phi0), outflow deletion,
particle ledger.

The long checks stream inserted material through a force-free domain (pure advection at u0,
boundaries exactly as in Simulation.step) and compare with the equilibrium hard-sphere fluid:
slab volume fraction, overlaps, g(r) against Carnahan-Starling and Percus-Yevick, stationarity
of the particle count, seams, the ledger at every step. Sampling errors are computed, and the
tests assert that each tolerance is meaningful (several standard errors wide, not more).
"""

import math

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import cKDTree

from taichi_shock.domain.free_stream import ForceFreeStream
from taichi_shock.domain.hard_spheres import (
    MC_BACKENDS,
    SPHERE_VOLUME,
    bin_average,
    carnahan_starling_contact,
    contact_value_fit,
    cs_structure_factor_zero,
    minimum_pair_distance,
    percus_yevick_contact,
    percus_yevick_rdf,
    rdf_from_counts,
    slab_pair_counts,
)
from taichi_shock.domain.inflow import InflowInserter
from taichi_shock.domain.ledger import LedgerError, ParticleLedger
from taichi_shock.domain.outflow import OutflowRemover
from taichi_shock.engine.backend import init_taichi
from taichi_shock.engine.state import ParticleState
from taichi_shock.running.scene import MAX_INFLOW_PHI0, SceneError, default_scene

X_IN, X_OUT = -20.0, 40.0  # the default scene's domain (60 d long)
WIDTH = 30.0  # the paper's cross-section (the default scene's 8 d gives 14x fewer particles
#               per batch for the same statistics, at the same per-batch overhead)
SLAB = 5.0
DT = 0.5  # pure advection: any step works; u0 dt = 0.5 d


# ---------------------------------------------------------------------------------------------
# the hard-sphere references themselves


@pytest.mark.parametrize("phi", [0.05, 0.1, 0.2, 0.3])
def test_percus_yevick_rdf_matches_closed_forms(phi):
    g = percus_yevick_rdf(np.array([0.5, 1.0, 8.0]), phi)
    assert g[0] == 0.0
    assert g[1] == pytest.approx(percus_yevick_contact(phi), rel=1e-5)  # -c(1-) exactly
    assert g[2] == pytest.approx(1.0, abs=2e-3)
    # near contact, PY lies a little below Carnahan-Starling (the exact EOS), by < 6 %
    assert 0.94 < g[1] / carnahan_starling_contact(phi) <= 1.0


def test_contact_fit_is_unbiased_on_the_reference():
    edges = np.arange(1.0, 3.0001, 0.025)
    for phi in (0.05, 0.1, 0.3):
        g = bin_average(lambda r, phi=phi: percus_yevick_rdf(r, phi), edges)
        c, _ = contact_value_fit(g, np.full_like(g, 0.01), edges)
        assert c == pytest.approx(percus_yevick_contact(phi), rel=1e-3)


# ---------------------------------------------------------------------------------------------
# validation, ledger, outflow


def test_phi0_above_the_supported_limit_is_refused():
    with pytest.raises(ValueError, match=r"phi0 = 0.35.*0.3"):
        InflowInserter(X_IN, 8.0, 0.35, 1.0)
    with pytest.raises(ValueError, match="phi0"):
        InflowInserter(X_IN, 8.0, 0.0, 1.0)
    InflowInserter(X_IN, 8.0, MAX_INFLOW_PHI0, 1.0)  # the limit itself is supported
    with pytest.raises(SceneError, match="gas.phi0"):
        default_scene().with_overrides({"gas.phi0": 0.35})


def test_unknown_monte_carlo_backend_is_refused_by_name():
    with pytest.raises(ValueError, match="mc_backend = 'cuda'.*numpy"):
        InflowInserter(X_IN, 8.0, 0.1, 1.0, mc_backend="cuda")


@pytest.mark.parametrize("backend", ["taichi", "taichi-parallel"])
def test_taichi_monte_carlo_depends_only_on_the_generator(cpu64, backend):
    """Same generator state, same batch (what resuming from a checkpoint relies on)."""
    a = InflowInserter(X_IN, 8.0, 0.1, 1.0, batch_width=3.0, mc_sweeps=6, rng=4,
                       mc_backend=backend)
    b = InflowInserter(X_IN, 8.0, 0.1, 1.0, batch_width=3.0, mc_sweeps=6, rng=4,
                       mc_backend=backend)
    pa, _ = a.initial_fill(X_IN, X_IN + 6.0)
    pb, _ = b.initial_fill(X_IN, X_IN + 6.0)
    np.testing.assert_array_equal(pa, pb)
    assert minimum_pair_distance(pa, 8.0) >= 1.0


def test_ledger_detects_lost_particles(cpu64):
    state = ParticleState(16)
    ledger = ParticleLedger()
    state.add(np.zeros((4, 3)), np.zeros((4, 3)))
    ledger.record(inserted=4)
    assert ledger.check(state) == 4
    ledger.record(inserted=1)
    with pytest.raises(LedgerError, match=r"inserted 5 - deleted 0 = 5.*4 active"):
        ledger.check(state)
    d = ledger.as_dict()
    assert d["inserted"] == 5 and d["deleted"] == 0 and d["steps"] == 2
    other = ParticleLedger()
    other.load_dict(d)
    assert other.as_dict() == d


def test_outflow_remover_marks_past_the_plane(arch):
    state = ParticleState(64)
    x = np.linspace(-5.0, 5.0, 41)
    pos = np.zeros((41, 3))
    pos[:, 0] = x
    state.add(pos, np.zeros_like(pos))
    ledger = ParticleLedger()
    ledger.record(inserted=41)
    lazy = OutflowRemover(2.0, slack=3.5)
    assert lazy.apply(state) == 0  # nothing beyond 5.5 yet
    removed = OutflowRemover(2.0).apply(state)
    assert removed == int((x > 2.0).sum())
    ledger.record(deleted=removed)
    ledger.check(state)  # counts active flags, before compaction
    state.compact()
    ledger.check(state)
    left = state.to_numpy()["position"][:, 0]
    assert left.max() <= 2.0 and len(left) == 41 - removed
    assert OutflowRemover(2.0).apply(state) == 0


def test_outflow_checks_only_on_multiples_of_check_every(cpu64):
    state = ParticleState(8)
    state.add(np.array([[0.0, 0, 0], [3.0, 0, 0]]), np.zeros((2, 3)))
    rem = OutflowRemover(2.0, check_every=4)
    assert [rem.apply(state, s) for s in (1, 2, 3)] == [0, 0, 0]  # not looked at
    assert state.n_active == 2
    assert rem.apply(state, 4) == 1
    with pytest.raises(ValueError, match="check_every must be >= 1, got 0"):
        OutflowRemover(2.0, check_every=0)


def test_counts_are_exact_without_fluctuations():
    ins = InflowInserter(X_IN, 6.0, 0.1, 1.0, batch_width=2.0, mc_sweeps=2, rng=7,
                         count_fluctuations=False)
    pos, vel = ins.initial_fill(X_IN, 0.0)
    assert np.all(vel[:, 0] == 1.0) and np.all(vel[:, 1:] == 0.0)
    for _ in range(60):
        p, _ = ins.advance(0.5)
        pos = np.concatenate([pos, p])
    total = 30.0 - ins.frontier  # generated length: [frontier - 30, 0) in the material frame
    assert abs(len(pos) - ins.mean_count(total)) < 1.0
    assert ins.frontier <= X_IN - ins.margin and ins.frontier >= ins.lowest_x


def test_state_dict_round_trip_continues_identically():
    a = InflowInserter(X_IN, 6.0, 0.1, 1.0, batch_width=2.0, mc_sweeps=3, rng=3)
    a.initial_fill(X_IN, -10.0)
    for _ in range(5):
        a.advance(0.5)
    b = InflowInserter(X_IN, 6.0, 0.1, 1.0, batch_width=2.0, mc_sweeps=3, rng=0)
    b.load_state_dict(a.state_dict())
    b.rng.bit_generator.state = a.rng.bit_generator.state
    for _ in range(8):
        pa, _ = a.advance(0.5)
        pb, _ = b.advance(0.5)
        np.testing.assert_array_equal(pa, pb)


# ---------------------------------------------------------------------------------------------
# streaming through a force-free domain


def _stream_run(phi0: float, length_d: float, seed: int, backend: str = "numpy") -> dict:
    """Fill [x_in, x_out], then stream ``length_d`` of material through it."""
    init_taichi("cpu", "f64")
    ins = InflowInserter(X_IN, WIDTH, phi0, 1.0, batch_width=5.0, mc_sweeps=30,
                         rng=np.random.default_rng(seed), mc_backend=backend)
    rem = OutflowRemover(X_OUT)
    cap = int(1.3 * ins.mean_count(X_OUT - ins.lowest_x)) + 256
    fs = ForceFreeStream(ParticleState(cap), ins, rem)
    fill = fs.fill()
    xi0 = ins.frontier  # material-frame coordinate of the first seam below the fill
    xi_top = xi0 + ins.batch_width * (ins.batches - 1)  # lower edge of the fill's top batch
    stream = [fill]  # every inserted particle, material frame (x - u0 t)
    edges_x = np.arange(X_IN, X_OUT + 1e-9, SLAB)
    slab_counts = np.zeros(len(edges_x) - 1)
    n_samples = 0
    n_domain, times = [fs.count_in(X_IN, X_OUT)], [0.0]
    min_dist = [minimum_pair_distance(fs.positions(), WIDTH)]
    edges_r = np.arange(1.0, 3.0001, 0.025)
    pairs = [np.zeros(len(edges_r) - 1), np.zeros(len(edges_r) - 1)]
    n_ref, rhos = 0, []
    steps = int(round(length_d / DT))
    snap_every = int(round((X_OUT - X_IN) / DT))  # independent snapshots: one per flow-through
    for k in range(1, steps + 1):
        _, new = fs.step(DT)  # the ledger is checked inside, every step
        n_domain.append(fs.count_in(X_IN, X_OUT))
        times.append(fs.time)
        if len(new):
            stream.append(new - np.array([fs.time, 0.0, 0.0]))
            min_dist.append(minimum_pair_distance(fs.positions(), WIDTH))
        if k % 2 == 0:  # every 1 d of advection
            x = fs.positions()[:, 0]
            slab_counts += np.histogram(x, bins=edges_x)[0]
            n_samples += 1
        if k % snap_every == 0:
            (h, h2), nr, rho = slab_pair_counts(fs.positions(), WIDTH, X_IN, X_OUT, edges_r)
            pairs[0] += h
            pairs[1] += h2
            n_ref += nr
            rhos.append(rho)
    (h, h2), nr, rho = slab_pair_counts(fs.positions(), WIDTH, X_IN, X_OUT, edges_r)
    return dict(
        phi0=phi0, inserter=ins, ledger=fs.ledger.as_dict(), fs=fs, xi0=xi0, xi_top=xi_top,
        xi_lo=ins.frontier - fs.time,
        stream=np.concatenate(stream), length=length_d,
        slab_phi=slab_counts / n_samples * SPHERE_VOLUME / (SLAB * WIDTH**2),
        n_domain=np.array(n_domain), times=np.array(times), min_dist=np.array(min_dist),
        edges_r=edges_r, pairs=pairs, n_ref=n_ref, rho=float(np.mean(rhos)),
    )


# stream lengths: enough that the 1 % tolerance on the slab volume fraction is about 4
# standard errors of the time average (each slab sees sqrt(S(0) / N_passed) relative error:
# 0.26 % at 0.05 over 1200 d, 0.25 % at 0.10 over 420 d, with the equilibrium count
# fluctuations of the inflow)
RUNS = {0.05: (1200.0, 11), 0.10: (420.0, 12)}


@pytest.fixture(scope="module", params=[(phi, be) for phi in sorted(RUNS)
                                         for be in MC_BACKENDS],
                ids=lambda p: f"{p[0]}-{p[1]}")
def run(request):
    """Each inflow volume fraction with each Monte Carlo backend (the NumPy checkerboard, the
    serial Taichi kernel that simulations on the CPU use, and the parallel checkerboard that
    they use on a GPU)."""
    phi0, backend = request.param
    length, seed = RUNS[phi0]
    return _stream_run(phi0, length, seed, backend)


def test_ledger_identity_held_at_every_step(run):
    led = run["ledger"]
    assert led["checks"] == led["steps"] + 1  # fill + every step, each checked (raises if not)
    assert led["inserted"] - led["deleted"] == led["active"] == run["fs"].state.n_active
    assert led["deleted"] > 0 and led["inserted"] > led["active"]


def test_no_overlaps_ever(run):
    # checked on the whole state after the fill and after every insertion; between
    # insertions the motion is rigid
    assert run["min_dist"].min() >= 1.0
    assert len(run["min_dist"]) > run["length"] / run["inserter"].batch_width


def test_slab_volume_fraction_is_phi0(run):
    phi0 = run["phi0"]
    n_passed = phi0 / SPHERE_VOLUME * WIDTH**2 * run["length"]
    sigma = math.sqrt(cs_structure_factor_zero(phi0) / n_passed)  # relative, per slab
    assert 0.01 >= 3.8 * sigma, "sampling too short for a meaningful 1 % test"
    dev = run["slab_phi"] / phi0 - 1.0
    assert np.all(np.abs(dev) < 0.01), (dev, sigma)
    # and the material as a whole (everything inserted, in the material frame)
    s = run["stream"]
    span = X_OUT - run["xi_lo"]
    sel = (s[:, 0] >= run["xi_lo"]) & (s[:, 0] < X_OUT)
    assert sel.all()
    phi_stream = sel.sum() * SPHERE_VOLUME / (span * WIDTH**2)
    assert abs(phi_stream / phi0 - 1.0) < 3.0 * sigma * math.sqrt(run["length"] / span)


def test_pair_correlation_is_the_equilibrium_fluid(run):
    phi0, edges = run["phi0"], run["edges_r"]
    g, err = rdf_from_counts(run["pairs"], run["n_ref"], run["rho"], edges)
    # ln g linear over [d, 1.3 d]: bias on the PY g(r) below 0.25 % at phi <= 0.1
    contact, c_err = contact_value_fit(g, err, edges, r_fit=1.3)
    cs = float(carnahan_starling_contact(phi0))
    assert abs(contact - cs) < 3.0 * c_err, (contact, c_err, cs)
    assert abs(contact - 1.0) > 4.0 * c_err  # the test can tell the fluid from an ideal gas
    py = bin_average(lambda r: percus_yevick_rdf(r, phi0), edges)
    chi2 = float((((g - py) / err) ** 2).sum())
    assert stats.chi2.sf(chi2, len(g)) > 1e-3, chi2 / len(g)


def test_particle_count_is_stationary(run):
    """Linear fit of N(t) in [x_in, x_out]: slope consistent with 0, with its standard error
    from the covariance of a moving window over an equilibrium stream,
    C(tau) = rho A S(0) max(L - u0 |tau|, 0)."""
    phi0 = run["phi0"]
    rho_a_s0 = phi0 / SPHERE_VOLUME * WIDTH**2 * cs_structure_factor_zero(phi0)
    length = X_OUT - X_IN
    for t_max in (3 * length, run["times"][-1]):  # 3 flow-through times, and the whole run
        sel = run["times"] <= t_max + 1e-9
        t, n = run["times"][sel], run["n_domain"][sel]
        w = (t - t.mean()) / ((t - t.mean()) ** 2).sum()
        slope = float(w @ n)
        cov = rho_a_s0 * np.maximum(length - np.abs(t[:, None] - t[None, :]), 0.0)
        se = math.sqrt(float(w @ cov @ w))
        assert abs(slope) < 3.0 * se, (t_max, slope, se)
        assert abs(n.mean() / (phi0 / SPHERE_VOLUME * WIDTH**2 * length) - 1) < 0.03


def test_seams_are_invisible(run):
    """Density against the position within a batch (material frame): flat, no dense sheets
    or gaps at the seams; and no copies repeating with the batch period."""
    s = run["stream"]
    b = run["inserter"].batch_width
    sel = (s[:, 0] >= run["xi_lo"] + b) & (s[:, 0] < run["xi_top"])
    phase = np.mod(s[sel, 0] - run["xi0"], b)
    h, _ = np.histogram(phase, bins=20, range=(0.0, b))
    expected = sel.sum() / 20
    chi2 = float(((h - expected) ** 2 / expected).sum())
    assert stats.chi2.sf(chi2, 19) > 1e-3, h / expected
    # translated copies would put a partner at (b, 0, 0) from every particle
    p = s[sel]
    q = p.copy()
    q[:, 1:] = np.mod(q[:, 1:] + 0.5 * WIDTH, WIDTH)
    tree = cKDTree(q, boxsize=[0.0, WIDTH, WIDTH])
    shifted = q + np.array([b, 0.0, 0.0])
    near = tree.query_ball_point(shifted, r=0.3, return_length=True)
    inner = shifted[:, 0] < q[:, 0].max()
    found = int(near[inner].sum())
    mean = len(p) / ((q[:, 0].max() - q[:, 0].min()) * WIDTH**2) * 4 / 3 * math.pi * 0.3**3 \
        * inner.sum()
    assert abs(found - mean) < 4.0 * math.sqrt(mean), (found, mean)


def test_count_fluctuations_are_those_of_the_equilibrium_fluid(run):
    """Counts in 5 d windows straddling two batches: variance <N> S(0) (Carnahan-Starling),
    within the chi-square spread of K windows (fixed counts would give ~0.1 of it)."""
    s, b = run["stream"], run["inserter"].batch_width
    lo = run["xi_lo"] + 1.5 * b
    k = int((run["xi_top"] - lo) // b)
    counts = np.histogram(s[:, 0], bins=lo + b * np.arange(k + 1))[0]
    expected = run["inserter"].mean_count(b) * cs_structure_factor_zero(run["phi0"])
    ratio = counts.var(ddof=1) / expected
    spread = math.sqrt(2.0 / (k - 1))
    assert abs(ratio - 1.0) < 3.0 * spread + 0.05, (ratio, spread, k)


@pytest.mark.parametrize("backend", MC_BACKENDS)
def test_phi030_is_supported_without_layering(backend):
    """The densest supported inflow: no overlaps, flat seams, contact value of the
    equilibrium fluid (host-driven: the inserter's own seam layer)."""
    if backend != "numpy":
        init_taichi("cpu", "f64")
    phi0, w = 0.30, 12.0
    ins = InflowInserter(X_IN, w, phi0, 1.0, batch_width=5.0, mc_sweeps=30, rng=5,
                         mc_backend=backend)
    pos, _ = ins.initial_fill(X_IN, X_IN + 10.0)
    xi0 = ins.frontier
    out, t = [pos], 0.0
    while t < 120.0:
        p, _ = ins.advance(DT)
        t += DT
        if len(p):
            out.append(p - np.array([t, 0.0, 0.0]))
    s = np.concatenate(out)
    assert minimum_pair_distance(s, w) >= 1.0
    lo, hi = ins.frontier - t + 2.0, X_IN + 8.0
    sel = (s[:, 0] >= lo) & (s[:, 0] < hi)
    phi = sel.sum() * SPHERE_VOLUME / ((hi - lo) * w**2)
    sigma = math.sqrt(cs_structure_factor_zero(phi0) / sel.sum())
    assert abs(phi / phi0 - 1) < 4 * sigma + 1.0 / sel.sum()
    phase = np.mod(s[:, 0] - xi0, ins.batch_width)
    h, _ = np.histogram(phase[sel], bins=10, range=(0.0, ins.batch_width))
    e = sel.sum() / 10
    assert stats.chi2.sf(float(((h - e) ** 2 / e).sum()), 9) > 1e-3, h / e
    edges = np.arange(1.0, 3.0001, 0.025)
    counts, n_ref, rho = slab_pair_counts(s, w, lo, hi, edges)
    g, err = rdf_from_counts(counts, n_ref, rho, edges)
    contact, c_err = contact_value_fit(g, err, edges)
    assert abs(contact / carnahan_starling_contact(phi0) - 1) < 3 * c_err / contact + 0.005, (
        contact, c_err)


# ---------------------------------------------------------------------------------------------
# the same boundaries inside the engine


def test_force_free_simulation_keeps_ledger_and_phi0():
    """Default scene, every gas force off: the bed streams through the whole domain at u0.
    One flow-through time: the ledger holds at every step (Simulation checks it each step),
    no contact ever fires (velocities stay exactly u0 e_x: no overlaps in the engine either),
    and the domain holds phi0."""
    from taichi_shock.running.simulation import Simulation

    scene = default_scene().with_overrides({
        "forces.quasi_steady": False, "forces.pressure_gradient": False,
        "forces.inviscid_unsteady": False})
    sim = Simulation(scene, arch="cpu")
    sim.initialise()
    p = sim.params
    steps = int(math.ceil((p.x_out - p.x_in) / p.gas.u0 / p.dt))
    counts = []
    for k in range(steps):
        sim.step()
        if k % 30 == 0:
            counts.append(int(sim.in_domain(sim.snapshot()).sum()))
    led = sim.ledger.as_dict()
    assert led["checks"] == steps + 1
    assert led["inserted"] - led["deleted"] == sim.state.n_active == led["active"]
    assert led["deleted"] > 0.8 * np.mean(counts)  # a whole domain's worth left and came in
    v = sim.snapshot()["velocity"]
    np.testing.assert_array_equal(v, np.tile([p.gas.u0, 0.0, 0.0], (len(v), 1)))
    phi0, area, length = p.phi0, p.width**2, p.x_out - p.x_in
    n0 = phi0 / SPHERE_VOLUME * area * length
    sigma = math.sqrt(cs_structure_factor_zero(phi0) / (2 * n0))  # 2 domains' worth passed
    assert abs(np.mean(counts) / n0 - 1) < 4 * sigma, (np.mean(counts), n0, sigma)


@pytest.mark.parametrize("backend", MC_BACKENDS)
def test_f32_state_streams_without_overlaps(backend):
    """Single precision: seam layers read from an f32 state; pairs stay >= d - 1e-5 d (the
    Taichi Monte Carlo kernel computes in f64 whatever the runtime's default float)."""
    import taichi as ti

    init_taichi("cpu", "f32")
    ins = InflowInserter(X_IN, 8.0, 0.1, 1.0, batch_width=5.0, mc_sweeps=10, rng=1,
                         mc_backend=backend)
    fs = ForceFreeStream(ParticleState(3000, dtype=ti.f32), ins, OutflowRemover(X_OUT))
    fs.fill()
    dist = []
    for _ in range(120):
        _, new = fs.step(DT)
        if len(new):
            dist.append(minimum_pair_distance(fs.positions().astype(float), 8.0))
    assert len(dist) >= 10 and min(dist) > 1.0 - 1e-5
    assert fs.ledger.checks == 121
