"""Session 9 A/B: DEMEngine.pool_follow values (0: the second pass of a sweep after the
first; k >= 1: k - 1 runs of slack behind what it depends on), one engine, alternating
from the same start. With 1 thread the pooled kernel is forced onto one worker.

    python docs/experiments/s9_follow_ab.py 1000000 200 5 2 0,1,2,3   # N steps repeats threads values
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

threads = int(sys.argv[4])
init_taichi("cpu", "f64", threads=threads)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n, steps, reps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
values = [int(x) for x in sys.argv[5].split(",")]
e = bench_engine(bench_workload(n))
W = 1 if threads == 1 else e._pool_workers()
e._pool_workers = lambda: W
start = e.state.to_numpy()
res = {f: [] for f in values}
for rep in range(reps):
    for f in values:
        e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
        e.invalidate()
        e.compute_forces()
        e.pool_follow = f
        e.run(40 if rep == 0 else 5)
        ti.sync()
        t0 = time.perf_counter()
        e.run(steps)
        ti.sync()
        res[f].append((time.perf_counter() - t0) / (e.state.n * steps) * 1e9)
    print(rep, {k: round(v[-1], 2) for k, v in res.items()}, flush=True)
for k, v in res.items():
    print(f"pool_follow={k}: best {min(v):.2f} median {np.median(v):.2f}")
