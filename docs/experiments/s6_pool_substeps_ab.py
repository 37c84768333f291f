"""Experiment (session 6, not kept): DEMEngine.run() with POOL_SUBSTEPS passes per pooled
launch, one engine per value, alternating in one process.

    REPS=8 python docs/experiments/s6_pool_substeps_ab.py N STEPS K1 K2 [...]

e.g. ``10000 3000 32 256``. Prints best, median and every repeat (ns per particle-step).
"""
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from taichi_shock.backend import init_taichi
init_taichi("cpu", "f64")
import taichi as ti
from taichi_shock.bench import bench_workload, table1_contact, VELOCITY_UNIT, TIME_UNIT_S
from taichi_shock.dem import Box, DEMEngine
from taichi_shock.state import ParticleState
n = int(sys.argv[1]); steps = int(sys.argv[2]); variants = [int(a) for a in sys.argv[3:]]
w = bench_workload(n)
engs = {}
for k in variants:
    DEMEngine.POOL_SUBSTEPS = k
    st = ParticleState(len(w.positions_d)); st.add(w.positions_d, w.velocities_m_s / VELOCITY_UNIT)
    e = DEMEngine(st, table1_contact(w.restitution), Box.periodic_cube(w.box_d), dt=w.dt_s / TIME_UNIT_S, skin=w.skin_d)
    e.POOL_SUBSTEPS = k
    e.compute_forces(); e.run(20); engs[k] = e
ti.sync()
res = {k: [] for k in variants}
for rep in range(int(os.environ.get("REPS", 6))):
    order = variants if rep % 2 == 0 else variants[::-1]
    for k in order:
        e = engs[k]
        t0 = time.perf_counter(); e.run(steps); ti.sync(); dt = time.perf_counter() - t0
        res[k].append(dt / (len(w.positions_d) * steps) * 1e9)
for k in variants:
    print(k, "best %.2f median %.2f" % (min(res[k]), np.median(res[k])), " ".join("%.2f" % x for x in res[k]))
