"""Session 18: the Verlet list's row build (``VerletList._build``, the plain kernel, 2
threads) timed alone on the bench gas after its warm-up; the median of 40 builds. With
``s18_unroll_probes.patch`` applied (``git apply``), ``PROBE=1`` leaves out the candidate
loop, ``PROBE=2`` unrolls a range's first four candidates (masked), ``PROBE=3`` leaves out
the row stores (1 and 3 build wrong rows: timing only).

    PROBE=0 python docs/experiments/s18_build_time.py 100000
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import warm_engine

n = int(sys.argv[1])
e = warm_engine(n, 2)
nl = e.nlist
nl.rebuild(nl.run_chunk)
ts = []
for _ in range(40):
    ti.sync()
    t0 = time.perf_counter()
    nl._build(n, nl.n_active, nl.nbr, nl.K)
    ti.sync()
    ts.append(time.perf_counter() - t0)
print(f"build, {n} particles: median {np.median(ts) * 1e3:.3f} ms "
      f"(p10 {np.percentile(ts, 10) * 1e3:.3f})")
