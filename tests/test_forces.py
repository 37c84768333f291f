"""Gas-force laws (docs/model.md): kernels against their NumPy twins and independent
references (Stokes drag, scipy quadrature of the convolution, closed-form impulses)."""

import math
import warnings

import numpy as np
import pytest
import taichi as ti

from taichi_shock.engine.state import ParticleState
from taichi_shock.physics.forces import GasConstants, GasForces
from taichi_shock.physics.forces.gas import surface_fraction_np
from taichi_shock.physics.forces.inviscid_unsteady import (
    InviscidUnsteadyForce,
    advance_history_np,
    convolution_quadrature,
    density_slip_jump_np,
    kernel_step_factors,
    shock_source_increment_np,
)
from taichi_shock.physics.forces.pressure_gradient import pressure_gradient_force_np
from taichi_shock.physics.forces.quasi_steady import (
    PHI_CAP,
    RE_SWITCH,
    RE_SWITCH_JUMP,
    drag_correction,
    drag_correction_np,
    effective_volume_fraction_np,
    quasi_steady_force_np,
    quasi_steady_textbook_np,
)
from taichi_shock.physics.forces.single_particle import case_parameters
from taichi_shock.running.scene import ForcesConfig


@pytest.fixture(scope="module")
def params():
    return case_parameters(1, dt=0.01)


@pytest.fixture(scope="module")
def gas(params):
    return GasConstants.from_params(params)


def _random_particles(rng, n):
    x = rng.uniform(-2.0, 2.0, n)
    x[:8] = [-0.5, 0.5, -0.25, 0.0, 0.3, -3.0, 3.0, 0.49]
    pos = np.column_stack([x, rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)])
    vel = np.column_stack([rng.uniform(0.0, 1.3, n), rng.normal(0, 0.05, n),
                           rng.normal(0, 0.05, n)])
    phi = rng.uniform(0.0, 0.6, n)
    phi[::5] = 0.0  # "not computed yet"
    return pos, vel, phi


# ----------------------------------------------------------------------------- kernels vs twins
def test_wen_yu_cache_follows_phi_v_and_slot_moves(arch, params, gas):
    """The drag's cached Wen-Yu power is used only while phi is unchanged: after a refresh
    writes new phi_v, and after slots are permuted (a rebuild's sort), f_qs is still the
    NumPy twin's for the particle's own phi."""
    rng = np.random.default_rng(7)
    n = 48
    pos, vel, phi = _random_particles(rng, n)
    pos[:, 0] = rng.uniform(1.0, 2.0, n)  # behind the shock: f_pg, f_iu steady
    st = ParticleState(n, force_components=True)
    st.load_numpy({"position": pos, "velocity": vel, "phi_v": phi})
    gf = GasForces(st, params, ForcesConfig(pressure_gradient=False, inviscid_unsteady=False))

    def check(phi_now):
        st.force.fill(0.0)
        gf.apply()
        psi = surface_fraction_np(pos[:, 0])
        eff = effective_volume_fraction_np(phi_now, vel[:, 0], gas.phi0, gas.u0, gas.u1)
        ref = quasi_steady_force_np(vel, psi, eff, gas.u0, gas.u1, gas.rho0, gas.rho1,
                                    gas.rho_p, gas.nu_g)
        np.testing.assert_allclose(st.f_qs.to_numpy(), ref, rtol=1e-12, atol=1e-15)
        cache = st.wen_yu_cache.to_numpy()
        np.testing.assert_array_equal(cache[:, 0], eff)

    check(phi)
    check(phi)  # from the cache
    phi2 = np.where(phi > 0, rng.uniform(0.05, 0.7, n), 0.0)
    st.write_slots("phi_v", phi2)
    check(phi2)
    order = rng.permutation(n)
    st.permute(order)
    pos, vel, phi2 = pos[order], vel[order], phi2[order]
    check(phi2)


def test_gas_forces_add_components_and_match_numpy_twins(arch, params, gas):
    rng = np.random.default_rng(1)
    n = 64
    pos, vel, phi = _random_particles(rng, n)
    contact = rng.normal(0, 1, (n, 3))
    active = np.ones(n, dtype=np.int32)
    active[7] = 0  # a hole: untouched
    st = ParticleState(n + 5, force_components=True)
    st.load_numpy({"position": pos, "velocity": vel, "phi_v": phi, "force": contact,
                   "active": active})
    gf = GasForces(st, params, ForcesConfig())
    gf.apply()
    out = st.to_numpy(only_active=False)

    psi = surface_fraction_np(pos[:, 0])
    phi_eff = effective_volume_fraction_np(phi, vel[:, 0], gas.phi0, gas.u0, gas.u1)
    f_qs = quasi_steady_force_np(vel, psi, phi_eff, gas.u0, gas.u1, gas.rho0, gas.rho1,
                                 gas.rho_p, gas.nu_g)
    f_pg = np.zeros((n, 3))
    f_pg[:, 0] = pressure_gradient_force_np(psi, gas.p0, gas.p1, gas.rho_p)
    # First step from the stored psi = 0 (as state.add leaves it) with J = 0.
    g = density_slip_jump_np(vel[:, 0], gas.u0, gas.u1, gas.rho0, gas.rho1) \
        * shock_source_increment_np(0.0, psi) / params.dt
    j = np.array([advance_history_np(0j, gi, gas.kernel_rate, params.dt) for gi in g])
    f_iu = np.zeros((n, 3))
    f_iu[:, 0] = 12.0 / gas.rho_p * j.real

    on = active == 1
    for name, ref in (("f_qs", f_qs), ("f_pg", f_pg), ("f_iu", f_iu)):
        np.testing.assert_allclose(out[name][on], ref[on], rtol=1e-12, atol=1e-15, err_msg=name)
    np.testing.assert_allclose(out["force"][on], (contact + f_qs + f_pg + f_iu)[on],
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(out["force"][~on], contact[~on])
    np.testing.assert_allclose(out["iu_psi"][on], psi[on], rtol=0, atol=1e-15)
    np.testing.assert_allclose(out["iu_history"][on, 0], j.real[on], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out["iu_history"][on, 1], j.imag[on], rtol=1e-12, atol=1e-15)

    # Same total without component fields; disabled forces are neither added nor written.
    st2 = ParticleState(n, force_components=False)
    st2.load_numpy({"position": pos, "velocity": vel, "phi_v": phi, "force": contact})
    GasForces(st2, params, ForcesConfig()).apply()
    np.testing.assert_allclose(st2.force.to_numpy()[on], out["force"][on], rtol=1e-13)
    st3 = ParticleState(n, force_components=True)
    st3.load_numpy({"position": pos, "velocity": vel, "phi_v": phi, "force": contact})
    GasForces(st3, params, ForcesConfig(pressure_gradient=False, inviscid_unsteady=False)).apply()
    o3 = st3.to_numpy()
    assert not o3["f_pg"].any() and not o3["f_iu"].any() and not o3["iu_history"].any()
    np.testing.assert_allclose(o3["force"], contact + f_qs, rtol=1e-12, atol=1e-15)


def test_eq18_literal_form_and_textbook_agree(gas):
    rng = np.random.default_rng(2)
    pos, vel, phi = _random_particles(rng, 200)
    psi = surface_fraction_np(pos[:, 0])
    args = (gas.u0, gas.u1, gas.rho0, gas.rho1, gas.rho_p, gas.nu_g)
    np.testing.assert_allclose(quasi_steady_force_np(vel, psi, phi, *args),
                               quasi_steady_textbook_np(vel, psi, phi, *args), rtol=1e-12)


# ----------------------------------------------------------------------------- quasi-steady
def test_quasi_steady_sign(gas):
    args = (gas.u0, gas.u1, gas.rho0, gas.rho1, gas.rho_p, gas.nu_g)
    f = quasi_steady_force_np
    # behind the shock, faster than the gas: decelerated; upstream, slower than the gas:
    # accelerated; moving with the upstream gas: no drag; transverse velocity is opposed.
    assert f(np.array([0.8, 0, 0]), 1.0, 0.3, *args)[0] < 0
    assert f(np.array([0.5, 0, 0]), 0.0, 0.1, *args)[0] > 0
    np.testing.assert_array_equal(f(np.array([gas.u0, 0, 0]), 0.0, 0.1, *args), 0.0)
    fy = f(np.array([gas.u1, 0.01, -0.02]), 1.0, 0.2, *args)
    assert fy[1] < 0 < fy[2] and fy[0] == 0.0
    # the transverse velocity enters |w| (so Re): more drag per unit streamwise slip
    a = f(np.array([0.5, 0.0, 0.0]), 1.0, 0.0, *args)[0]
    b = f(np.array([0.5, 0.3, 0.0]), 1.0, 0.0, *args)[0]
    assert b < a < 0


@pytest.mark.parametrize("phi", [0.0, 0.3, 0.55])
def test_quasi_steady_tends_to_stokes_times_wen_yu(gas, phi):
    """Re -> 0: f -> 18 nu rho (u - v)/rho_p (1 - phi)^-3.7 (Stokes drag / m_p), the deviation
    being Rowe's 0.15 Re^0.687."""
    args = (gas.u0, gas.u1, gas.rho0, gas.rho1, gas.rho_p, gas.nu_g)
    for psi, u, rho in ((1.0, gas.u1, gas.rho1), (0.0, gas.u0, gas.rho0)):
        for eps in (1e-4, 1e-6, 1e-8, 1e-10):
            slip = eps * gas.nu_g  # Re = eps
            v = np.array([u - slip, 0.0, 0.0])
            slip = u - v[0]  # exact (Sterbenz), as the law computes it
            re = slip / gas.nu_g
            stokes = 18.0 * gas.nu_g * rho * slip / gas.rho_p * (1 - phi) ** -3.7
            ratio = quasi_steady_force_np(v, psi, phi, *args)[0] / stokes
            assert ratio == pytest.approx(1.0 + 0.15 * re**0.687, rel=1e-12)
        assert abs(ratio - 1.0) < 3e-8  # 0.15 (1e-10)^0.687 = 2.0e-8


@ti.kernel
def _drag_correction_kernel(re: ti.types.ndarray(), phi: ti.types.ndarray(),
                            out: ti.types.ndarray()):
    for i in range(re.shape[0]):
        out[i] = drag_correction(re[i], phi[i])


def test_drag_correction_kernel_and_jump_at_re_1000(arch):
    """Phi(Re) jumps at Re = 1000 from 18.262 to 18.330 (+0.0680, +0.37 %) times Wen-Yu."""
    re = np.array([0.0, 1.0, 10.0, 999.999999, RE_SWITCH, 1000.000001, 5000.0, 1e5])
    phi = np.array([0.0, 0.1, 0.2, 0.0, 0.0, 0.0, 0.5, 0.3])
    out = np.zeros_like(re)
    _drag_correction_kernel(re, phi, out)
    np.testing.assert_allclose(out, drag_correction_np(re, phi), rtol=1e-13)
    below, at, above = out[3], out[4], out[5]
    assert at == pytest.approx(0.01833 * 1000.0, rel=1e-15)  # Re >= 1000 takes the linear law
    assert below == pytest.approx(18.26200583, rel=1e-9)
    assert above - below == pytest.approx(RE_SWITCH_JUMP, abs=1e-6)
    assert RE_SWITCH_JUMP == pytest.approx(0.0679942, abs=1e-6)
    assert RE_SWITCH_JUMP / below == pytest.approx(0.003723, abs=1e-6)  # "continuous enough"
    # Wen-Yu scales the jump, not its relative size
    assert drag_correction_np(1000.0, 0.4) / drag_correction_np(999.999999, 0.4) \
        == pytest.approx(at / below, rel=1e-12)


def test_unset_volume_fraction_modes(gas):
    vx = np.array([gas.u0, 0.5, gas.u1, 0.1])
    cont = effective_volume_fraction_np(np.zeros(4), vx, gas.phi0, gas.u0, gas.u1)
    np.testing.assert_allclose(cont, [gas.phi0, gas.phi0 / 0.5, gas.phi0 * gas.u0 / gas.u1,
                                      gas.phi0 * gas.u0 / gas.u1])
    assert cont.max() < PHI_CAP
    np.testing.assert_array_equal(
        effective_volume_fraction_np(np.zeros(4), vx, gas.phi0, gas.u0, gas.u1, "isolated"), 0)
    given = effective_volume_fraction_np(np.full(4, 0.33), vx, gas.phi0, gas.u0, gas.u1)
    np.testing.assert_array_equal(given, 0.33)
    assert effective_volume_fraction_np(0.97, 1.0, gas.phi0, gas.u0, gas.u1) == PHI_CAP


# ----------------------------------------------------------------------------- inviscid unsteady
def test_kernel_step_factors_match_complex_arithmetic():
    for x in (1e-9, 1e-4, 0.0667, 1.0, 7.0):
        er, ei, cr, ci = kernel_step_factors(x, 1.0)
        e = complex(math.cos(x), math.sin(x)) * math.exp(-x)
        c = (1 - e) / complex(1, -1)
        assert complex(er, ei) == pytest.approx(e, rel=1e-15, abs=1e-300)
        assert complex(cr, ci) == pytest.approx(c, rel=1e-12)


def _trajectory(acc, x0=-0.7, u0=1.0):
    """x(t) = x0 + u0 t - acc t^2 / 2 and the shock-crossing times in [0, 6] (psi = 0 or 1)."""
    def x(t):
        return x0 + u0 * t - 0.5 * acc * t * t

    def v(t):
        return u0 - acc * t

    roots = []
    for c in (-0.5, 0.5):
        r = np.roots([-0.5 * acc, u0, x0 - c]) if acc else np.array([(c - x0) / u0])
        roots += [float(z.real) for z in np.atleast_1d(r) if abs(z.imag) < 1e-12 and 0 < z.real < 6]
    return x, v, sorted(roots)


@ti.kernel
def _move_and_record(st: ti.template(), x: ti.f64, v: ti.f64, k: ti.i32,
                     out: ti.types.ndarray()):
    """Record the f_iu of the last step in out[k - 1]; put the particle at (x, v), force 0."""
    if k > 0:
        out[k - 1] = st.f_iu[0][0]
    st.position[0] = ti.Vector([x, 0.0, 0.0])
    st.velocity[0] = ti.Vector([v, 0.0, 0.0])
    st.force[0] = ti.Vector([0.0, 0.0, 0.0])


def _recursive_iu(gas, dt, x, T):
    """Drive the engine kernel along x(t) (velocity = the step's secant, as velocity Verlet's
    half-step velocity); returns times and f_iu at every step."""
    st = ParticleState(1, force_components=True)
    st.add(np.array([[x(0.0), 0, 0]]), np.array([[gas.u0, 0, 0]]))
    iu = InviscidUnsteadyForce(gas, dt)
    iu.prime(st)
    n = int(round(T / dt))
    ts = dt * np.arange(1, n + 1)
    xs = x(np.concatenate([[0.0], ts]))
    vs = np.diff(xs) / dt
    out = np.zeros(n)
    for k in range(n):
        _move_and_record(st, xs[k + 1], vs[k], k, out)
        iu.add_to(st)
    _move_and_record(st, xs[n], vs[n - 1], n, out)
    return ts, out


def _quadrature_iu(gas, x, v, crossings, ts):
    def source(xi):
        psi = x(xi) + 0.5
        if not 0.0 < psi < 1.0:
            return 0.0
        vi = v(xi)
        return float(density_slip_jump_np(vi, gas.u0, gas.u1, gas.rho0, gas.rho1)
                     * (psi - 0.5) ** 2 * vi)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every quadrature must converge
        return np.array([convolution_quadrature(t, source, gas.kernel_rate, gas.rho_p,
                                                crossings[0], crossings) for t in ts])


@pytest.mark.parametrize("acc", [0.0, 0.3], ids=["frozen", "moving"])
def test_recursive_iu_equals_quadrature(arch, gas, acc):
    """The recursion equals scipy quadrature of the convolution to 1e-6 of the peak over the
    whole history (every third step compared, until the force has decayed). 'moving':
    decelerated so hard that it stops behind the shock and re-crosses the shock's back plane
    backwards at t = 5.1. The scheme is second order (the source is exact per step, its timing
    inside the step is not)."""
    x, v, crossings = _trajectory(acc)
    assert len(crossings) == (2 if acc == 0 else 3)
    T = 4.0 if acc == 0 else 6.0
    errs = {}
    for dt, every in ((0.004, 1), (0.0005, 3)):
        ts, f_rec = _recursive_iu(gas, dt, x, T)
        f_ref = _quadrature_iu(gas, x, v, crossings, ts[::every])
        errs[dt] = np.max(np.abs(f_rec[::every] - f_ref)) / np.max(np.abs(f_ref))
    assert errs[0.0005] < 1e-6
    order = math.log(errs[0.004] / errs[0.0005]) / math.log(8.0)
    assert 1.8 < order < 2.3  # not exactly 2: where a crossing falls inside a step varies


def test_iu_impulse_exact_at_any_dt(arch, gas):
    """Sum of f_iu dt of a frozen particle = (A - B)/(2 rho_p) for any dt (the recursion
    conserves the source; only the tail after T is missing: exp(-2 T))."""
    expect = gas.rho1 * (gas.u1 - gas.u0) / (2 * gas.rho_p)
    for dt in (0.0333, 0.1, 0.37):
        x, _, _ = _trajectory(0.0, x0=-0.5 - 0.123)
        ts, f = _recursive_iu(gas, dt, x, 16.0)
        assert np.sum(f) * dt == pytest.approx(expect, rel=1e-12)


def test_prime_starts_history_without_a_kick(arch, params):
    st = ParticleState(4, force_components=True)
    st.add(np.array([[5.0, 0, 0], [0.2, 0, 0], [-5.0, 0, 0]]), np.full((3, 3), [1.0, 0, 0]))
    gf = GasForces(st, params, ForcesConfig(quasi_steady=False, pressure_gradient=False))
    gf.prime()
    gf.apply()
    np.testing.assert_array_equal(st.f_iu.to_numpy()[:3], 0.0)
    np.testing.assert_allclose(st.iu_psi.to_numpy()[:3], [1.0, 0.7, 0.0])



def test_gas_forces_in_single_precision(params, gas):
    """An f32 state (numerics.precision = 'f32') gets the same forces to f32 accuracy."""
    from taichi_shock.engine.backend import init_taichi

    init_taichi("cpu", "f32")
    try:
        rng = np.random.default_rng(3)
        n = 32
        pos, vel, phi = _random_particles(rng, n)
        st = ParticleState(n, dtype=ti.f32, force_components=True)
        st.load_numpy({"position": pos, "velocity": vel, "phi_v": phi})
        GasForces(st, params, ForcesConfig()).apply()
        out = st.to_numpy()
        p32 = out["position"].astype(np.float64)
        v32 = out["velocity"].astype(np.float64)
        psi = surface_fraction_np(p32[:, 0])
        phi_eff = effective_volume_fraction_np(out["phi_v"].astype(np.float64), v32[:, 0],
                                               gas.phi0, gas.u0, gas.u1)
        f_qs = quasi_steady_force_np(v32, psi, phi_eff, gas.u0, gas.u1, gas.rho0, gas.rho1,
                                     gas.rho_p, gas.nu_g)
        f_pg = pressure_gradient_force_np(psi, gas.p0, gas.p1, gas.rho_p)
        scale = np.abs(f_qs).max()
        np.testing.assert_allclose(out["f_qs"], f_qs, rtol=1e-4, atol=1e-5 * scale)
        np.testing.assert_allclose(out["f_pg"][:, 0], f_pg, rtol=1e-4, atol=1e-6)
        assert np.all(np.isfinite(out["force"]))
    finally:
        init_taichi("cpu", "f64")


def test_history_follows_particles_through_compaction(arch, params):
    """Holes are skipped and each particle's iu history moves with it when slots compact."""
    rng = np.random.default_rng(4)
    n = 12
    x0 = rng.uniform(-1.2, 0.2, n)
    vel = np.column_stack([rng.uniform(0.6, 1.0, n), np.zeros(n), np.zeros(n)])
    states = []
    for _ in range(2):
        st = ParticleState(n, force_components=True)
        st.add(np.column_stack([x0, np.zeros(n), np.zeros(n)]), vel)
        states.append((st, GasForces(st, params, ForcesConfig())))
    dead = [2, 7]
    for step in range(16):
        for k, (st, gf) in enumerate(states):
            p = st.position.to_numpy()
            p[: st.n, 0] += params.dt * st.velocity.to_numpy()[: st.n, 0]
            st.position.from_numpy(p)
            st.force.fill(0.0)
            if step == 8:
                a = st.active.to_numpy()
                a[dead] = 0
                st.active.from_numpy(a)
                if k == 1:
                    st.compact()
            gf.apply()
    ref, comp = states[0][0].to_numpy(), states[1][0].to_numpy()
    assert len(comp["pid"]) == n - len(dead)
    np.testing.assert_array_equal(ref["pid"], comp["pid"])
    for key in ("iu_history", "iu_psi", "f_iu", "f_qs", "force"):
        np.testing.assert_array_equal(ref[key], comp[key], err_msg=key)


def test_rowe_power_is_pow_to_a_few_ulp(cpu64):
    """Re^0.687 from the tables (physics/forces/rowe_power.py) against NumPy's power over
    the whole range it serves, [2^-80, 2^11): within 4 units of 2^-53 relative; below the
    range 0 (there 0.15 Re^0.687 < 2^-56, under the rounding of 1 + it); 0 -> 0, and a
    non-finite Re stays non-finite (the fallback to pow)."""
    import taichi as ti

    from taichi_shock.physics.forces.rowe_power import E_MIN, EXPONENT, rowe_power

    rng = np.random.default_rng(11)
    x = np.concatenate([np.exp2(rng.uniform(E_MIN, 11, 100_000)),
                        [1.0, 2.0, 999.999, 2047.9, 2.0**E_MIN, np.nextafter(2.0**E_MIN, 0)],
                        [0.0, 1e-30, np.inf, np.nan]])
    src = ti.field(ti.f64, len(x))
    out = ti.field(ti.f64, len(x))
    src.from_numpy(x)

    @ti.kernel
    def run():
        for i in range(src.shape[0]):
            out[i] = rowe_power(src[i])

    run()
    got = out.to_numpy()
    ref = x**EXPONENT
    body = slice(0, len(x) - 5)
    assert np.abs(got[body] / ref[body] - 1.0).max() <= 4 * 2.0**-53
    assert got[-5] == 0.0 and ref[-5] < 2.0**-56 / 0.15  # just below the range
    assert got[-4] == 0.0 and got[-3] == 0.0
    assert np.isinf(got[-2]) and np.isnan(got[-1])
