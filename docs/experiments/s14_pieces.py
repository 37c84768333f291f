"""Session 14: run()'s pieces one by one on one size, each with its list builds and the
hypervisor's steal (/proc/stat jiffies): which pieces are slow, those with a rebuild or not.
Every 50 pieces the engine restarts from the same state (as in tools/dem_scaling.py).

    # particles, steps a piece, pieces, threads:
    python docs/experiments/s14_pieces.py 10000 100 300 2
"""
import sys, time
import numpy as np
from pathlib import Path
root = Path(__file__).resolve().parents[2]  # the repository root
sys.path.insert(0, str(root)); sys.path.insert(0, str(root / "tools"))
from proc_stat import proc_stat
from taichi_shock.backend import init_taichi
from taichi_shock.bench import bench_workload, bench_engine, WARMUP_STEPS
import taichi as ti
N = int(sys.argv[1]); P = int(sys.argv[2]); K = int(sys.argv[3]); threads = int(sys.argv[4])
init_taichi("cpu", "f64", threads=threads)
e = bench_engine(bench_workload(N)); e.compute_forces(); e.run(WARMUP_STEPS); ti.sync()
start = e.state.to_numpy(fields=("position", "velocity"))
rows = []
for k in range(K):
    if k % 50 == 0:
        e.state.load_numpy(start); e.invalidate(); e.compute_forces(); ti.sync()
    b0 = e.rebuilds; j0 = proc_stat(); t0 = time.perf_counter()
    e.run(P); ti.sync()
    dt = time.perf_counter() - t0; j1 = proc_stat()
    rows.append((dt / (N * P) * 1e9, e.rebuilds - b0, j1[1] - j0[1]))
a = np.array(rows)
print(f"N {N} threads {threads}: mean {a[:,0].mean():.2f} median {np.median(a[:,0]):.2f} p90 {np.percentile(a[:,0],90):.2f} max {a[:,0].max():.2f}")
for nb in sorted(set(a[:,1])):
    s = a[a[:,1] == nb]
    print(f"  rebuilds {int(nb)}: {len(s)} pieces, median {np.median(s[:,0]):.2f}, mean {s[:,0].mean():.2f}, steal jiffies {int(s[:,2].sum())}")
s = np.sort(a[:,0]); print("  deciles", " ".join(f"{x:.1f}" for x in np.percentile(s, range(10, 100, 10))), " top5", " ".join(f"{x:.1f}" for x in s[-5:]))
