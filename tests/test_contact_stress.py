"""The contact stress and contact energy flux the coupled gas takes from the DEM
(``gas.coupling_contact_stress``): each particle's half of its contacts' virial and power
(:meth:`DEMEngine.contact_virial`) against a brute-force NumPy sum over the pairs with the
engine's own Hertz law, the slab sums of :func:`slab_contact_fluxes`, and the coupled run's
samples with and without them."""

import numpy as np

from taichi_shock.engine.dem import DEMEngine
from taichi_shock.engine.geometry import Box, brute_force_pairs, minimum_image
from taichi_shock.engine.state import ParticleState
from taichi_shock.physics.contact import HertzContact, evaluate_normal_force
from taichi_shock.physics.coupled_gas import slab_contact_fluxes

SOFT = HertzContact.for_spheres(0.5, 1.0, 0.029, 0.35, 0.7)


def _overlapping_bed(seed: int = 5, side: int = 5, spacing: float = 0.97):
    """A jittered cubic lattice closer than contact: every neighbour pair overlaps a little."""
    rng = np.random.default_rng(seed)
    g = (np.arange(side) + 0.5) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x += rng.uniform(-0.01, 0.01, x.shape)
    v = rng.normal(0.0, 1e-4, x.shape)
    return x, v, side * spacing


def _reference_virial(x, v, box: Box) -> np.ndarray:
    """1/2 sum_j f_ij,x r_ij,x and 1/2 sum_j r_ij,x f_ij . (v_i + v_j)/2 per particle."""
    out = np.zeros((len(x), 2))
    for i, j in brute_force_pairs(x, box, 1.0):
        rij = minimum_image(x[i] - x[j], box)
        r = np.linalg.norm(rij)
        n = rij / r
        _el, fn = evaluate_normal_force(SOFT, [1.0 - r], [(v[i] - v[j]) @ n])
        fij = fn[0] * n  # on i from j; on j from i: -fij, r_ji = -rij
        vm = 0.5 * (v[i] + v[j])
        for a in (i, j):
            out[a, 0] += 0.5 * fij[0] * rij[0]
            out[a, 1] += 0.5 * rij[0] * (fij @ vm)
    return out


def test_particle_virial_equals_the_pair_sum(cpu64):
    x, v, L = _overlapping_bed()
    box = Box.periodic_cube(L)
    state = ParticleState(len(x))
    state.add(x, v)
    eng = DEMEngine(state, SOFT, box, dt=1.0, skin=0.1)
    eng.compute_forces()
    xs, vir = eng.contact_virial()
    arrays = state.to_numpy(only_active=True, fields=("pid", "position", "velocity"))
    ref = _reference_virial(arrays["position"], arrays["velocity"], box)
    np.testing.assert_allclose(xs, arrays["position"][:, 0])
    assert (ref[:, 0] > 0).all()  # compressed: every particle carries a repulsive virial
    np.testing.assert_allclose(vir, ref, rtol=1e-11, atol=1e-14 * np.abs(ref).max())


def test_slab_contact_fluxes_sum_and_units():
    """Slab sums divided by the slab volume, times rho_p V_p; particles outside the slabs
    are left out."""
    edges = np.array([0.0, 2.0, 4.0])
    x = np.array([0.5, 1.5, 3.0, 5.0])
    vir = np.array([[1.0, 0.1], [2.0, 0.2], [4.0, 0.4], [8.0, 0.8]])
    area, rho_p = 9.0, 2000.0
    s, q = slab_contact_fluxes(x, vir, edges, area, rho_p)
    f = rho_p * np.pi / 6.0 / (2.0 * area)
    np.testing.assert_allclose(s, [3.0 * f, 4.0 * f])
    np.testing.assert_allclose(q, [0.3 * f, 0.4 * f])


def test_coupled_samples_carry_the_contact_stress(cpu64):
    """The coupled run's slab samples carry a contact stress (and a finite contact energy
    flux) with ``gas.coupling_contact_stress``, and none without."""
    from test_coupled_run import SCENE

    from taichi_shock.running.scene import loads_scene
    from taichi_shock.running.simulation import Simulation

    out = {}
    for on in (True, False):
        # a denser inflow (phi0 = 0.2): particles touch somewhere at any step
        text = SCENE.replace('model = "coupled"', 'model = "coupled"\nphi0 = 0.2').replace(
            "coupling_steady_tolerance = 1.0", "coupling_steady_tolerance = 1.0\n"
            f"coupling_contact_stress = {'true' if on else 'false'}")
        sim = Simulation(loads_scene(text), precision="f64", threads=1)
        assert sim.coupling.contact_stress is on
        sim.run(130)
        out[on] = sim.coupling.sample(sim)
    on, off = out[True], out[False]
    np.testing.assert_array_equal(off.contact_stress, 0.0)
    assert on.contact_stress.max() > 0.0
    assert np.isfinite(on.contact_energy_flux).all()
