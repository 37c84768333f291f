#!/usr/bin/env python3
"""Session 7 experiment (not kept): one pass at a time against two passes in flight, with the
pooled kernel forced onto ONE worker thread, alternating in one engine. Needs
``s7_tandem_passes.patch`` applied (it adds ``DEMEngine.POOL_TANDEM``); run from the
repository root:

    [RT=256] python docs/experiments/s7_tandem_one_worker.py N THREADS STEPS REPEATS
    e.g.     python docs/experiments/s7_tandem_one_worker.py 1000000 1 100 3
"""
import sys
import time

sys.path.insert(0, ".")
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=int(sys.argv[2]))
import taichi as ti  # noqa: E402

from taichi_shock.bench import TIME_UNIT_S, VELOCITY_UNIT, bench_workload, table1_contact  # noqa: E402
from taichi_shock.dem import Box, DEMEngine  # noqa: E402
from taichi_shock.state import ParticleState  # noqa: E402

w = bench_workload(int(sys.argv[1]))
n = len(w.positions_d)
state = ParticleState(n)
state.add(w.positions_d, w.velocities_m_s / VELOCITY_UNIT)
eng = DEMEngine(state, table1_contact(w.restitution), Box.periodic_cube(w.box_d),
                dt=w.dt_s / TIME_UNIT_S, skin=w.skin_d)
eng._pool_workers = lambda: 512 * int(sys.argv[2])  # the pooled kernel even on one thread
start = state.to_numpy()
steps = int(sys.argv[3])
for rep in range(int(sys.argv[4])):
    for mode in (0, 1):
        state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
        eng.invalidate()
        eng.compute_forces()
        eng.POOL_TANDEM = mode
        eng.run(5)
        ti.sync()
        t0 = time.perf_counter()
        eng.run(steps)
        ti.sync()
        ns = (time.perf_counter() - t0) / n / steps * 1e9
        print(rep, "tandem" if mode else "single", f"{ns:.2f} ns", flush=True)
