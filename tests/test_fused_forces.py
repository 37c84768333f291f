"""GasForces.apply (one fused kernel) against the per-force kernels run one after the other
(GasForces.apply_separate), over several steps (iu history), with holes: bitwise equal with
one loop per force (``single_pass=False``), equal to rounding with the default single pass."""

import numpy as np
import pytest

from taichi_shock.engine.backend import init_taichi
from taichi_shock.engine.state import ParticleState
from taichi_shock.physics.forces import GasForces
from taichi_shock.physics.forces.single_particle import case_parameters
from taichi_shock.running.scene import ForcesConfig

FIELDS = ("force", "velocity", "iu_history", "iu_psi", "f_qs", "f_pg", "f_iu")


def _random_state(rng, n, components, dtype=None):
    x = rng.uniform(-2.0, 2.0, n)
    x[:6] = [-0.5, 0.5, -0.25, 0.0, 0.3, 0.49]
    pos = np.column_stack([x, rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)])
    vel = np.column_stack([rng.uniform(0.0, 1.3, n), rng.normal(0, 0.05, n),
                           rng.normal(0, 0.05, n)])
    phi = rng.uniform(0.0, 0.85, n)
    phi[::5] = 0.0  # "not computed yet"
    active = np.ones(n, dtype=np.int32)
    active[[3, 17, n - 1]] = 0  # holes: untouched and not counted
    arrays = {"position": pos, "velocity": vel, "phi_v": phi, "active": active,
              "force": rng.normal(0, 1, (n, 3)),  # "contact forces"
              "iu_history": rng.normal(0, 0.1, (n, 2)), "iu_psi": rng.uniform(0, 1, n)}
    kw = {} if dtype is None else {"dtype": dtype}
    st = ParticleState(n + 7, force_components=components, **kw)
    st.load_numpy(arrays)
    return st, arrays


def _compare(params, config, components, mode="continuity", dtype=None, steps=3,
             single_pass=False):
    rng = np.random.default_rng(7)
    n = 300
    a, arrays = _random_state(rng, n, components, dtype)
    b, _ = _random_state(np.random.default_rng(7), n, components, dtype)
    fused = GasForces(a, params, config, unset_phi_v=mode)
    separate = GasForces(b, params, config, unset_phi_v=mode)
    for _ in range(steps):
        count = fused.apply(single_pass=single_pass)
        separate.apply_separate()
        assert count == a.n_active == n - 3
        oa, ob = a.to_numpy(only_active=False), b.to_numpy(only_active=False)
        for k in FIELDS:
            if k in oa:
                if single_pass:
                    rtol = 1e-12 if oa[k].dtype == np.float64 else 1e-5
                    np.testing.assert_allclose(oa[k], ob[k], rtol=rtol, atol=rtol * 1e-3,
                                               err_msg=k)
                else:
                    np.testing.assert_array_equal(oa[k], ob[k], err_msg=k)
        # next "step": move the particles a little (history sees new psi), new contacts
        for st in (a, b):
            d = st.to_numpy(only_active=False)
            d["position"][:, 0] += 0.07
            d["force"] = np.asarray(arrays["force"]) * 0.5
            st.load_numpy(d, next_id=st.next_id)
    assert a.to_numpy()["force"].any()


CONFIGS = [
    (ForcesConfig(), True),
    (ForcesConfig(), False),
    (ForcesConfig(quasi_steady=False), True),
    (ForcesConfig(pressure_gradient=False, inviscid_unsteady=False), False),
    (ForcesConfig(quasi_steady=False, pressure_gradient=False), True),
]


@pytest.mark.parametrize("config,components", CONFIGS)
def test_fused_gas_kernel_is_bitwise_the_separate_kernels(arch, config, components):
    _compare(case_parameters(1, dt=0.01), config, components)


@pytest.mark.parametrize("config,components", CONFIGS)
def test_single_pass_gas_kernel_equals_the_separate_kernels(arch, config, components):
    _compare(case_parameters(1, dt=0.01), config, components, single_pass=True)


def test_fused_gas_kernel_bitwise_unset_modes_and_f32():
    init_taichi("cpu", "f64")
    params = case_parameters(2, dt=0.005)
    for single_pass in (False, True):
        for mode in ("phi0", "isolated"):
            _compare(params, ForcesConfig(), True, mode=mode, steps=2, single_pass=single_pass)
    import taichi as ti

    init_taichi("cpu", "f32")
    for single_pass in (False, True):
        _compare(params, ForcesConfig(), True, dtype=ti.f32, steps=2, single_pass=single_pass)


def test_fused_gas_kernel_counts_active_slots_even_with_no_force(cpu64):
    params = case_parameters(1, dt=0.01)
    st = ParticleState(4)
    assert GasForces(st, params, ForcesConfig()).apply() == 0  # empty: no launch
    off = ForcesConfig(quasi_steady=False, pressure_gradient=False, inviscid_unsteady=False)
    st, arrays = _random_state(np.random.default_rng(3), 50, False)
    assert GasForces(st, params, off).apply() == st.n_active == 47
    np.testing.assert_array_equal(st.force.to_numpy()[:50], arrays["force"])
