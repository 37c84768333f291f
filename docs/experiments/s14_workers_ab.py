"""Session 14: the pooled kernel with every worker (one per thread) against one worker,
on 2 threads, pieces of run() taking turns on one engine (the order swapped every piece
and block, each block restarted from one state). The results are the same bit for bit
(tests/test_dem.py::test_pooled_passes_equal_plain_passes), only the time differs.

    # particles, steps a piece, pieces a block, blocks:
    python docs/experiments/s14_workers_ab.py 10000 100 20 4
"""
import sys, time
import numpy as np
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi
from taichi_shock.bench import bench_workload, bench_engine, WARMUP_STEPS
import taichi as ti
N = int(sys.argv[1]); P = int(sys.argv[2]); pieces = int(sys.argv[3]); blocks = int(sys.argv[4])
init_taichi("cpu", "f64", threads=2)
e = bench_engine(bench_workload(N))
e.compute_forces(); e.run(WARMUP_STEPS); ti.sync()
start = e.state.to_numpy(fields=("position", "velocity"))
full = e._pool_workers()
modes = {"all": full, "one": 1}
tot = {k: 0.0 for k in modes}
for b in range(blocks):
    e.state.load_numpy(start); e.invalidate(); e.compute_forces(); ti.sync()
    blk = {k: 0.0 for k in modes}
    for p in range(pieces):
        for k in (list(modes) if (p + b) % 2 == 0 else list(modes)[::-1]):
            w = modes[k]
            e._pool_workers = lambda w=w: w
            t0 = time.perf_counter(); e.run(P); ti.sync(); dt = time.perf_counter() - t0
            blk[k] += dt
    for k in modes:
        tot[k] += blk[k]
    print(f"block {b}: " + "  ".join(f"{k} {blk[k] / (pieces * P * N) * 1e9:.2f} ns" for k in modes), f"one/all {blk['one'] / blk['all']:.3f}", flush=True)
print("total: " + "  ".join(f"{k} {tot[k] / (blocks * pieces * P * N) * 1e9:.2f} ns" for k in modes), f"one/all {tot['one'] / tot['all']:.3f}")
