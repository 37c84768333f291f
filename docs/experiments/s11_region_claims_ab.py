"""Session 11 A/B: the pooled kernel's one claim counter (pool_affinity = 0) against
per-item claims with each worker's own region of runs first (1), on one engine. Needs
``s11_region_claims.patch``. First checks that both give the same state bit for bit, then
alternates the two every PIECE steps (the dynamics are the same, so every piece of both
sees the same particles), summing each one's time over blocks restarted from one state.

    git apply docs/experiments/s11_region_claims.patch
    # N, piece (steps), blocks, threads, pieces per block:
    python docs/experiments/s11_region_claims_ab.py 10000 64 6 2 25
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=int(sys.argv[4]))
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n, piece, blocks, per_block = (int(sys.argv[i]) for i in (1, 2, 3, 5))
e = bench_engine(bench_workload(n))
e.compute_forces()
for aff in (0, 1):
    e.pool_affinity = aff
    e.run(20)
start = e.state.to_numpy()


def restart():
    e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
    e.invalidate()
    e.compute_forces()


ends = []
for aff in (0, 1):
    restart()
    e.pool_affinity = aff
    e.run(10 * piece)
    st = e.state.to_numpy()
    o = np.argsort(st["pid"])
    ends.append((st["position"][o], st["velocity"][o]))
print("bit for bit:", all(np.array_equal(a, b) for a, b in zip(*ends, strict=True)))
tot = {0: 0.0, 1: 0.0}
ratios = []
for b in range(blocks):
    restart()
    bt = {0: 0.0, 1: 0.0}
    for k in range(per_block):
        for aff in ((0, 1) if k % 2 == 0 else (1, 0)):
            e.pool_affinity = aff
            ti.sync()
            t0 = time.perf_counter()
            e.run(piece)
            ti.sync()
            bt[aff] += time.perf_counter() - t0
    for a in (0, 1):
        tot[a] += bt[a]
    ratios.append(bt[1] / bt[0])
    ps = n * piece * per_block
    print(f"block {b}: one counter {bt[0] / ps * 1e9:.2f} ns, regions {bt[1] / ps * 1e9:.2f} ns,"
          f" ratio {ratios[-1]:.3f}", flush=True)
ps = n * piece * per_block * blocks
print(f"N {n}: one counter {tot[0] / ps * 1e9:.2f} ns, regions {tot[1] / ps * 1e9:.2f} ns, "
      f"ratio {tot[1] / tot[0]:.3f}; block ratios median {np.median(ratios):.3f} "
      f"({min(ratios):.3f}-{max(ratios):.3f})")
