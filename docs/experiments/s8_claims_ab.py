"""Session 8 experiment: the pooled kernel's claim sizes, engines alternating in one process
from the same start (needs s8_claim_sizes.patch applied to 03bc40b).

    python docs/experiments/s8_claims_ab.py 1000000 200 4 c64,c16,c8,g1,g2

c64 is the default (64 claims a pass)
cK: K claims a pass
gG: guided, a claim takes
max(nch // 64, left // (2 G)) chunks. Prints ns per particle-step per variant and whether
the end states are equal bit for bit."""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
import numpy as np  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=None)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n, steps, reps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
variants = sys.argv[4].split(',')  # e.g. c64,c16,c8,g1,g2
w = bench_workload(n)
engs = {}
for v in variants:
    e = bench_engine(w)
    if v[0] == 'c':
        e.POOL_CLAIMS = int(v[1:])
    else:
        e.POOL_GUIDED = int(v[1:])
    engs[v] = e
start = next(iter(engs.values())).state.to_numpy()
res = {v: [] for v in variants}
for r in range(reps):
    ends = {}
    for v, e in engs.items():
        e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
        e.invalidate()
        e.compute_forces()
        e.run(40 if r == 0 else 5)
        ti.sync()
        t0 = time.perf_counter()
        e.run(steps)
        ti.sync()
        res[v].append((time.perf_counter() - t0) / steps / e.state.n * 1e9)
        d = e.state.to_numpy()
        o = np.argsort(d["pid"])
        ends[v] = d["position"][o]
    base = ends[variants[0]]
    same = all(np.array_equal(base, x) for x in ends.values())
    print(r, {v: round(x[-1], 2) for v, x in res.items()}, "equal", same, flush=True)
print("best", {v: round(min(x), 2) for v, x in res.items()},
      "median", {v: round(float(np.median(x)), 2) for v, x in res.items()})
