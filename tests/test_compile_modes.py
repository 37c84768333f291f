"""Taichi's two compile modes (``TAICHI_SHOCK_COMPILE``): the suite compiles ``fast``
(tests/conftest.py), users' runs ``full``. These tests check that the two compute the same
thing, so that the suite's verdicts hold for the users' kernels."""

import numpy as np
import pytest
from test_dem import DT, _lattice_gas

from taichi_shock.benchmarks.bench import table1_contact
from taichi_shock.engine.backend import init_taichi
from taichi_shock.engine.dem import DEMEngine
from taichi_shock.engine.geometry import Box
from taichi_shock.engine.state import ParticleState
from taichi_shock.running.scene import default_scene
from taichi_shock.running.simulation import Simulation


def test_compile_modes_give_the_same_bits(arch):
    """Taichi's ``fast`` compile mode (the suite's, tests/conftest.py) and ``full`` (users'
    runs) give the same positions and velocities bit for bit on the CPU after run() and
    step() with rebuilds on the way: the suite's kernels compute what the users' compute.
    On CUDA (not yet run there) to 1e-12 of each field's scale."""
    x, v, L = _lattice_gas(10, 1.25, 10.0, seed=5)
    out = {}
    try:
        for mode in ("full", "fast"):
            init_taichi(arch, "f64", compile=mode)
            state = ParticleState(len(x))
            state.add(x, v)
            eng = DEMEngine(state, table1_contact(0.7), Box.periodic_cube(L), dt=DT)
            eng.compute_forces()
            eng.run(1500)
            for _ in range(5):
                eng.step()
            assert eng.rebuilds > 2
            order = np.argsort(state.pid.to_numpy()[: state.n])
            out[mode] = [f.to_numpy()[: state.n][order]
                         for f in (state.position, state.velocity, state.force)]
    finally:
        init_taichi(arch, "f64")
    for a, b in zip(out["full"], out["fast"], strict=True):
        if arch == "cpu":
            assert np.array_equal(a, b)
        else:
            assert np.abs(a - b).max() <= 1e-12 * np.abs(a).max()


def test_compile_modes_agree_to_rounding_on_simulation_steps(monkeypatch):
    """Every kernel of a step of the default scene (inflow insertion, outflow deletion,
    Voronoi volume fractions, gas forces, contacts): after three steps the two modes'
    particles agree to rounding (some kernels round their last bit differently, so the
    modes' long runs part as any two runs that differ by one ulp do)."""
    out = {}
    try:
        for mode in ("full", "fast"):
            monkeypatch.setenv("TAICHI_SHOCK_COMPILE", mode)
            sim = Simulation(default_scene(), arch="cpu")
            for _ in range(3):
                sim.step()
            snap = sim.snapshot(("position", "velocity", "force", "phi_v", "pid"))
            order = np.argsort(snap.pop("pid"))
            out[mode] = {k: v[order] for k, v in snap.items()}
    finally:
        monkeypatch.undo()  # the suite's mode again
        init_taichi("cpu", "f64")
    full, fast = out["full"], out["fast"]
    assert len(full["position"]) > 500
    for key in full:
        assert full[key].shape == fast[key].shape
        scale = np.abs(full[key]).max()
        assert np.abs(full[key] - fast[key]).max() <= 1e-13 * scale, key


def test_a_bad_compile_mode_is_named_with_the_allowed_ones(monkeypatch):
    from taichi_shock.engine.backend import BackendError, compile_mode

    with pytest.raises(BackendError, match=r"compile must be one of \('full', 'fast'\), got 'o3'"):
        init_taichi("cpu", "f64", compile="o3")
    monkeypatch.setenv("TAICHI_SHOCK_COMPILE", "FAST")
    with pytest.raises(BackendError, match="TAICHI_SHOCK_COMPILE must be one of"):
        init_taichi("cpu", "f64")
    monkeypatch.setenv("TAICHI_SHOCK_COMPILE", "")
    assert compile_mode() == "full"  # unset or empty: the default
