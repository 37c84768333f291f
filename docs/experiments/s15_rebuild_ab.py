"""Session 15: one list rebuild, the plain kernels (~20 parallel tasks) against the pooled
ones (VerletList.POOLED_REBUILD: three tasks), taking turns on one engine of the bench gas.
Each mode is listed twice: the repeat is the A/A control.

    # particles, threads, rebuilds a mode:
    python docs/experiments/s15_rebuild_ab.py 10000 2 300
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import warm_engine

N, threads, R = (int(a) for a in sys.argv[1:4])
e = warm_engine(N, threads)
nl = e.nlist
pooled = nl._pool_workers
modes = {"plain": lambda: 0, "pooled": pooled, "plain (A/A)": lambda: 0, "pooled (A/A)": pooled}
times = {k: [] for k in modes}
for w in modes.values():  # compile both
    nl._pool_workers = w
    nl.rebuild(nl.run_chunk)
for _ in range(R):
    for k, w in modes.items():
        nl._pool_workers = w
        ti.sync()
        t0 = time.perf_counter()
        nl.rebuild(nl.run_chunk)
        ti.sync()
        times[k].append(time.perf_counter() - t0)
med = {}
for k, v in times.items():
    v = np.array(v) * 1e3
    med[k] = np.median(v)
    print(f"N {N} threads {threads} {k:13s} min {v.min():.3f}  median {med[k]:.3f}  "
          f"mean {v.mean():.3f} ms")
print(f"pooled / plain, medians: {med['pooled'] / med['plain']:.3f} "
      f"(A/A: {med['pooled (A/A)'] / med['pooled']:.3f}, {med['plain (A/A)'] / med['plain']:.3f})")
