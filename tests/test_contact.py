"""Hertz law: energy consistency, e = 1 energy conservation, e_eff against LIGGGHTS 3.8."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import requires_liggghts

from taichi_shock.benchmarks.bench import table1_contact
from taichi_shock.benchmarks.collide import DEFAULT_DT_S, Collider
from taichi_shock.engine.dem import DEMEngine
from taichi_shock.engine.geometry import Box
from taichi_shock.engine.state import ParticleState
from taichi_shock.physics.contact import HertzContact, evaluate_normal_force, hertz_elastic_energy

GOLDEN = json.loads((Path(__file__).parent / "data" / "liggghts_collide.json").read_text())


def test_hertz_force_is_minus_energy_derivative_scalar(arch):
    c = table1_contact(0.7)
    delta = np.array([1e-5, 1e-4, 1e-3, 5e-3, 1e-2])
    el, _ = evaluate_normal_force(c, delta, 0.0)
    h = 1e-3 * delta
    fd = np.array([(hertz_elastic_energy(d + e, c.kn_coefficient)
                    - hertz_elastic_energy(d - e, c.kn_coefficient)) / (2 * e)
                   for d, e in zip(delta, h, strict=True)])
    np.testing.assert_allclose(el, fd, rtol=1e-6)  # central difference, O(h^2) ~ 1e-7


def test_pair_kernel_force_is_minus_energy_gradient(arch):
    """F_i from the engine's pair kernel = -dU/dx_i, U = U(1 - |x_i - x_j|), and F_j = -F_i,
    across a periodic y face."""
    c = table1_contact(1.0)
    box = Box.channel(-3.0, 3.0, 4.0)
    xj = np.array([0.1, 3.9, 2.0])
    xi0 = np.array([0.4, 0.55, 2.3])  # across y = 4 -> 0
    state = ParticleState(2)
    state.add(np.stack([xi0, xj]), np.zeros((2, 3)))
    eng = DEMEngine(state, c, box, dt=1e-4)
    eng.compute_forces()
    d = state.to_numpy()
    order = np.argsort(d["pid"])
    f = state.force.to_numpy()[:2][order]
    np.testing.assert_allclose(f[0], -f[1], rtol=0, atol=1e-12 * np.abs(f).max())

    def energy(xi):
        r = xi - xj
        r[1:] -= 4.0 * np.round(r[1:] / 4.0)
        return hertz_elastic_energy(1.0 - np.linalg.norm(r), c.kn_coefficient)

    h = 1e-7
    grad = np.array([(energy(xi0 + h * e) - energy(xi0 - h * e)) / (2 * h) for e in np.eye(3)])
    assert energy(xi0) > 0
    np.testing.assert_allclose(f[0], -grad, rtol=1e-5)


def test_damping_opposes_approach(arch):
    c = HertzContact.for_spheres(0.5, 1.0, 1e6, 0.3, 0.5)
    _, approach = evaluate_normal_force(c, [1e-3], -1.0)
    el, recede = evaluate_normal_force(c, [1e-3], +1.0)
    assert approach[0] > el[0] > recede[0]


@pytest.mark.parametrize("x_center", [0.0, 500.0])
def test_elastic_collision_conserves_energy(arch, x_center):
    col = Collider(arch, "f64", x_center_d=x_center)
    for speed in (1.0, 10.0):
        r = col.run(1.0, speed)
        assert abs(r["kinetic_energy_ratio"] - 1.0) < 1e-6, r
        assert abs(r["e_eff"] - 1.0) < 1e-6


def test_e_eff_matches_liggghts_golden(arch):
    """Every (e, V) of the golden table (LIGGGHTS 3.8, same start, same dt): within 1 %."""
    col = Collider(arch, "f64")
    for row in GOLDEN["rows"]:
        assert row["dt_s"] == DEFAULT_DT_S
        r = col.run(row["restitution"], row["speed_m_s"])
        assert abs(r["e_eff"] / row["e_eff"] - 1.0) < 0.01, (r, row)
        # same integrator, so far closer than 1 % in practice
        assert abs(r["e_eff"] - row["e_eff"]) < 1e-4
        assert abs(r["contact_steps"] - row["contact_steps"]) <= 1


@requires_liggghts
def test_liggghts_rerun_matches_golden_and_engine(cpu64):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from liggghts_collide import liggghts_collide

    col = Collider("cpu", "f64")
    for e, v in ((0.4, 10.0), (0.7, 1.0)):
        lig = liggghts_collide(e, v)
        gold = next(r for r in GOLDEN["rows"]
                    if r["restitution"] == e and r["speed_m_s"] == v)
        assert abs(lig["e_eff"] - gold["e_eff"]) < 1e-9
        ours = col.run(e, v)
        assert abs(ours["e_eff"] / lig["e_eff"] - 1.0) < 0.01
