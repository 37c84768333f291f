"""The shock step as a GPU takes it (the plain launches, the parallel inflow Monte Carlo, the
parallel compaction), run on every arch this machine has: against the CPU's own path, the
same ledger, contacts no deeper than the CPU's, the same volume-fraction profile within
statistics; the plain launches with the CPU's inflow equal the pooled ones bit for bit."""

import math

import numpy as np

from taichi_shock.domain.hard_spheres import cs_structure_factor_zero
from taichi_shock.engine.backend import init_taichi
from taichi_shock.engine.geometry import SPHERE_VOLUME
from taichi_shock.running.scene import default_scene

STEPS = 300
SLABS = 4

_CACHE: dict = {}


def _run(arch: str, schedule: str, inflow: str) -> dict:
    """The default scene, ``STEPS`` steps; the end state and its bookkeeping."""
    key = (arch, schedule, inflow)
    if key in _CACHE:
        return _CACHE[key]
    from taichi_shock.running.simulation import Simulation

    sim = Simulation(default_scene(), arch=arch, precision="f64", schedule=schedule,
                     inflow_backend=inflow)
    sim.run(STEPS)
    a = sim.snapshot(("position", "velocity", "pid"))
    k = np.argsort(a["pid"])
    p = sim.params
    edges = np.linspace(p.x_in, p.x_out, SLABS + 1)
    out = {
        "schedule": sim.dem.schedule, "inflow": sim.inflow.mc_backend,
        "pid": a["pid"][k], "x": a["position"][k], "v": a["velocity"][k],
        "ledger": sim.ledger.as_dict(), "n_active": sim.state.n_active,
        "max_overlap_seen": sim.dem.max_overlap_seen(), "max_overlap_d": sim.max_overlap_d,
        "counts": np.histogram(a["position"][:, 0], bins=edges)[0],
        "slab_volume": (edges[1] - edges[0]) * p.width**2, "phi0": p.phi0,
    }
    _CACHE[key] = out
    return out


def _check_ledger(r: dict) -> None:
    led = r["ledger"]
    assert led["checks"] == led["steps"] + 1 == STEPS + 1  # fill + every step
    assert led["inserted"] - led["deleted"] == led["active"] == r["n_active"]
    assert led["deleted"] > 0 and led["inserted"] > led["active"]  # both boundaries acted


def test_device_path_keeps_the_cpu_path_statistics(arch):
    """Plain launches and the parallel Monte Carlo on ``arch`` against the CPU's pooled
    launches and serial Monte Carlo: both ledgers hold at every step; no contact deeper than
    the health limit, nor much deeper than the CPU path's; every slab's volume fraction the
    same within 4 standard errors of two independent beds (S(0) of the inflow fluid, and the
    shock's compression the same in both)."""
    dev = _run(arch, "plain", "taichi-parallel")
    init_taichi("cpu", "f64")
    ref = _run("cpu", "auto", "auto")
    assert (dev["schedule"], dev["inflow"]) == ("plain", "taichi-parallel")
    assert (ref["schedule"], ref["inflow"]) == ("pooled", "taichi")
    for r in (dev, ref):
        _check_ledger(r)
        assert np.isfinite(r["x"]).all() and np.isfinite(r["v"]).all()
        assert r["max_overlap_seen"] < r["max_overlap_d"]
    assert dev["max_overlap_seen"] < 2.0 * ref["max_overlap_seen"] + 1e-3
    s0 = float(cs_structure_factor_zero(ref["phi0"]))
    for nd, nr in zip(dev["counts"], ref["counts"], strict=True):
        sigma = math.sqrt(max(1.0, s0) * (nd + nr))
        assert abs(int(nd) - int(nr)) < 4.0 * sigma + 2, (dev["counts"], ref["counts"])
    phi_d = dev["counts"].sum() * SPHERE_VOLUME / (SLABS * dev["slab_volume"])
    phi_r = ref["counts"].sum() * SPHERE_VOLUME / (SLABS * ref["slab_volume"])
    n = ref["counts"].sum()
    assert abs(phi_d / phi_r - 1.0) < 4.0 * math.sqrt(2.0 * s0 / n) + 0.02, (phi_d, phi_r)


def test_plain_launches_equal_the_pooled_bit_for_bit(cpu64):
    """The same inflow (the CPU's serial chain): the GPU's launches on the CPU give the CPU's
    state bit for bit (their criteria fire after the same steps, their lists are the same)."""
    plain = _run("cpu", "plain", "taichi")
    pooled = _run("cpu", "pooled", "taichi")
    _check_ledger(plain)
    assert plain["ledger"] == pooled["ledger"]
    np.testing.assert_array_equal(plain["pid"], pooled["pid"])
    np.testing.assert_array_equal(plain["x"], pooled["x"])
    np.testing.assert_array_equal(plain["v"], pooled["v"])


def test_parallel_compaction_equals_the_serial(arch):
    """The engine's stable parallel compaction and the state's serial one leave the same
    slots (order of the survivors kept, holes cleared) on every arch."""
    import taichi as ti

    from taichi_shock.engine.dem import DEMEngine
    from taichi_shock.engine.geometry import Box
    from taichi_shock.engine.state import ParticleState
    from taichi_shock.physics.contact import HertzContact

    rng = np.random.default_rng(7)
    n = 3000
    pos = rng.uniform(0, 20, (n, 3))
    holes = rng.permutation(n)[: n // 3]
    states = []
    for _ in range(2):  # two states holding the same particles and the same holes
        st = ParticleState(n + 100, ti.f64)
        st.add(pos, np.zeros((n, 3)))
        act = st.read_slots("active")
        act[holes] = 0
        st.write_slots("active", act)
        states.append(st)
    serial, par = states
    contact = HertzContact.for_spheres(0.5, 1.0, 0.029, 0.35, 0.7)
    eng = DEMEngine(par, contact, Box.periodic_cube(20.0), dt=1.0, skin=0.2)
    assert serial.compact() == eng.compact() == len(holes)
    assert serial.n == par.n == n - len(holes)
    for name in ("position", "pid", "active"):
        np.testing.assert_array_equal(serial.read_slots(name), par.read_slots(name))
