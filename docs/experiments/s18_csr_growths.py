"""Session 18: the CSR's growths and what they cost. ``dense``: the packing of
``tests/test_dem.py::test_dense_fcc_stable`` (108 particles, FCC at phi = 0.55, 10 m/s,
e = 0.4) in 100-step pieces, printing each piece that took over 0.1 s or changed the CSR's
size or the rows' K; ``scene``: the default scene in 500-step pieces, then every CSR
allocation (seconds from the start of the stepping, size, capacity). Run from the
repository root; on 5edf0e1 (the CSR sized for 4 entries a slot) and after 6342609.

    python docs/experiments/s18_csr_growths.py dense 100
    python docs/experiments/s18_csr_growths.py scene 3000
"""
import sys
import time
from pathlib import Path

root = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(root))
sys.path.insert(0, str(root / "tests"))
import numpy as np  # noqa: E402
import taichi as ti  # noqa: E402

from taichi_shock.neighbors import VerletList  # noqa: E402

calls = []
allocate = VerletList._allocate_csr


def counted(self, size):
    calls.append((time.perf_counter(), size, self.capacity))
    return allocate(self, size)


VerletList._allocate_csr = counted
what, count = sys.argv[1], int(sys.argv[2])
if what == "dense":
    import test_dem

    from taichi_shock.backend import init_taichi
    from taichi_shock.dem import DEMEngine
    from taichi_shock.neighbors import Box
    from taichi_shock.state import ParticleState

    init_taichi("cpu", "f64")
    cells = 3
    a = (4 * np.pi / 6 / 0.55) ** (1 / 3)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = ((g[:, None, :] + base[None]) * a).reshape(-1, 3) + 0.25 * a
    u = np.random.default_rng(7).normal(size=x.shape)
    v = 10.0 * u / np.linalg.norm(u, axis=1, keepdims=True)
    v -= v.mean(axis=0)
    state = ParticleState(len(x))
    state.add(x, v)
    eng = DEMEngine(state, test_dem.table1_contact(0.4), Box.periodic_cube(cells * a),
                    dt=test_dem.DT, skin=0.1, track_overlap=True)
    eng.compute_forces()
    nl = eng.nlist
    print("capacity", nl.capacity, "CSR", nl.csr_capacity, "K", nl.K)
    for k in range(count):
        c0, k0 = nl.csr_capacity, nl.K
        t = time.perf_counter()
        eng.run(100)
        ti.sync()
        dt = time.perf_counter() - t
        if dt > 0.1 or nl.csr_capacity != c0 or nl.K != k0:
            print(f"piece {k}: {dt:.2f} s  nnz {nl.nnz} CSR {c0}->{nl.csr_capacity} "
                  f"K {k0}->{nl.K}", flush=True)
else:
    from taichi_shock.scene import default_scene
    from taichi_shock.simulation import Simulation

    sim = Simulation(default_scene())
    t0 = time.perf_counter()
    for k in range(count // 500):
        t = time.perf_counter()
        sim.run(500)
        print(f"steps {500 * (k + 1)}: {time.perf_counter() - t:.2f} s", flush=True)
    print("CSR allocations (s from the start, size, capacity):",
          [(round(c[0] - t0, 2), c[1], c[2]) for c in calls])
