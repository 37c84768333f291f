"""The shock step's fused passes (``Simulation(fused=True)``, the default) against the
step-by-step reference (``fused=False``: the gas forces in a launch of their own, every
half-kick a pass of its own), on the CPU in f64:

- the gas laws summed in the contact pass give the same state as their own launch (frozen
  and coupled gas) when every step is settled, to rounding: the compiler may contract the
  sum of the contact and gas forces differently in one pass (seen: 2 of 2,520 force
  components 1 ulp apart after 150 steps, positions and velocities identical);
- the second half-kick left to the next step's first pass (``step(settle=False)``, what
  ``run`` and the runner do) equals the separate kicks to rounding: fast math may contract
  ``(v + h f) + h f`` into ``v + 2 h f`` (seen: 1e-14 after 200 steps of the default scene);
- a step whose health check or state-reading observer is due settles its kick, and
  ``snapshot`` / ``state_dict`` settle a kick left."""

import numpy as np
import pytest
from test_coupled_run import SCENE as TINY_COUPLED

from taichi_shock.running.scene import default_scene, loads_scene

FIELDS = ("pid", "position", "velocity", "force", "iu_history", "iu_psi", "phi_v")

COUPLED = TINY_COUPLED  # the coupled run tests' tiny scene (its steps are not used here)


def _state(sim) -> dict:
    a = sim.snapshot(FIELDS)
    k = np.argsort(a["pid"])
    return {f: a[f][k] for f in FIELDS}


def _advance(scene, fused: bool, steps: int, settle: bool, coupled_every: int = 0) -> dict:
    from taichi_shock.running.simulation import Simulation

    sim = Simulation(scene, precision="f64", fused=fused, threads=1)
    sim.run(1)
    for _ in range(steps):
        sim.step(settle=settle)
    if coupled_every:  # the table was uploaded
        assert sim.coupling.table.uploads >= 1 + steps // coupled_every
    out = _state(sim)
    out["ledger"] = sim.ledger.as_dict()
    out["steps"] = sim.step_count
    return out


def _same(a: dict, b: dict, rel: float = 1e-13) -> None:
    """The same particles and every field within ``rel`` of its scale (rounding)."""
    assert a["ledger"] == b["ledger"]
    np.testing.assert_array_equal(a["pid"], b["pid"])
    for f in FIELDS[1:]:
        scale = max(1.0, float(np.abs(b[f]).max()))
        assert np.abs(a[f] - b[f]).max() <= rel * scale, f


def test_gas_laws_in_the_contact_pass_equal_the_separate_launch(cpu64):
    """Default scene (inflow batches, outflow removals, list rebuilds, Voronoi refreshes),
    every step settled: fused and reference agree to rounding in every field."""
    ref = _advance(default_scene(), False, 150, settle=True)
    fused = _advance(default_scene(), True, 150, settle=True)
    _same(fused, ref)


def test_coupled_gas_in_the_contact_pass_equals_the_separate_launch(cpu64):
    """The coupled gas (its table read in the contact pass, its arguments re-sent when the
    table is uploaded) through a coupling update: the reference to rounding."""
    scene = loads_scene(COUPLED)
    ref = _advance(scene, False, 100, settle=True, coupled_every=60)
    fused = _advance(scene, True, 100, settle=True, coupled_every=60)
    _same(fused, ref)


def test_kick_left_to_the_next_pass_equals_the_separate_kicks_to_rounding(cpu64):
    """``step(settle=False)`` through 200 steps: the same particles (ledger, ids) and the
    same state to rounding (relative 1e-10 of each field's scale)."""
    ref = _advance(default_scene(), False, 200, settle=True)
    fused = _advance(default_scene(), True, 200, settle=False)
    _same(fused, ref, rel=1e-10)


def test_state_reading_steps_settle_the_kick(cpu64):
    """Steps the health check runs on, and steps of an observer that reads velocities,
    end with every half-kick done; a Voronoi-only step may leave one; ``snapshot``
    settles it."""
    from taichi_shock.running.simulation import Simulation
    from taichi_shock.running.triggers import Periodic

    sim = Simulation(default_scene(), precision="f64", threads=1)
    seen = []
    sim.add_observer("probe", Periodic(7), lambda s: seen.append(s._kick_pending))
    sim.run(1)
    pending = {}
    for _ in range(60):
        sim.step(settle=False)
        pending[sim.step_count] = sim._kick_pending
    assert seen and not any(seen)
    every = sim._health_every()
    for k, p in pending.items():
        if k % every == 0 or k % 7 == 0:
            assert not p, k
    assert any(pending.values())  # most steps leave their kick to the next pass
    sim._kick_pending = True
    v_before = sim.state.velocity.to_numpy()[: sim.state.n].copy()
    sim.snapshot(("velocity",))
    assert not sim._kick_pending
    assert not np.array_equal(v_before, sim.state.velocity.to_numpy()[: sim.state.n])


def test_pure_dem_run_refuses_the_gas_pass(cpu64):
    """DEMEngine.run's multi-step passes leave out the in-pass forces: refused, not wrong."""
    from taichi_shock.running.simulation import Simulation

    sim = Simulation(default_scene(), precision="f64", threads=1)
    sim.run(2)
    with pytest.raises(RuntimeError, match="pure DEM"):
        sim.dem.run(3)
