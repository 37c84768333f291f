"""Session 9 A/B: DEMEngine.pool_run_min (the fewest chunks a run of the pooled kernel holds),
one engine, alternating from the same start, 2 threads.

    python docs/experiments/s9_run_min_ab.py 10000 3000 10 1,4,8   # N steps repeats values
"""
import sys
import time
from pathlib import Path
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi
init_taichi("cpu", "f64", threads=2)
import taichi as ti
from taichi_shock.bench import bench_engine, bench_workload
n = int(sys.argv[1]); steps = int(sys.argv[2]); reps = int(sys.argv[3]); vals = [int(x) for x in sys.argv[4].split(",")]
e = bench_engine(bench_workload(n))
start = e.state.to_numpy()
res = {v: [] for v in vals}
for rep in range(reps):
    for v in vals:
        e.pool_run_min = v
        e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
        e.invalidate(); e.compute_forces(); e.run(40 if rep == 0 else 5); ti.sync()
        t0 = time.perf_counter(); e.run(steps); ti.sync()
        res[v].append((time.perf_counter() - t0) / (e.state.n * steps) * 1e9)
    print(rep, {k: round(x[-1], 2) for k, x in res.items()}, flush=True)
for k, x in res.items():
    print(f"run min {k}: best {min(x):.2f} median {np.median(x):.2f}")
