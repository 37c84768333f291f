"""Session 17: the pooled kernels' idle loop iterations. Each thread runs its range of
POOL_BLOCK iterations of a pooled kernel's loop; the first becomes the worker and the
other 511 used to run the body after it, finding the work done, each with its round of
atomic operations on the stage counters (at the same time as the other thread's). With
``taichi_shock.pool.is_worker`` they skip it. Needs the runtime switch of
``s17_idle_iterations_switch.patch`` (``_xdead`` 1: the old walk through the body).

Three things timed, skipping and walking taking turns (pairs, the order swapped every
pair): a pooled launch of no passes (``m0``), one that also does run()'s start and end
stages (``m0 start+finish``), and run(2) calls (one launch each, and their rebuilds).

    # particles, threads, pairs:
    python docs/experiments/s17_idle_iterations_ab.py 10000 2 60
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import pool_launch, warm_engine

N, T, pairs = (int(a) for a in sys.argv[1:4])
e = warm_engine(N, T)
nl = e.nlist


def use(v):
    e._xdead[None] = v
    nl._xdead[None] = v


cases = {"m0": lambda: pool_launch(e, 0), "m0 start+finish": lambda: pool_launch(e, 0, 1, 1),
         "run(2)": lambda: e.run(2)}
for c in cases.values():  # compile and load outside the timing
    for v in (0, 1):
        use(v)
        c()
ti.sync()
res = {(k, v): [] for k in cases for v in (0, 1)}
for r in range(pairs):
    for k, c in cases.items():
        for v in ((0, 1) if r % 2 == 0 else (1, 0)):
            use(v)
            t0 = time.perf_counter()
            for _ in range(20):
                c()
            ti.sync()
            res[(k, v)].append((time.perf_counter() - t0) / 20 * 1e6)
for k in cases:
    a, b = np.array(res[(k, 0)]), np.array(res[(k, 1)])
    print(f"{k:16s}: skip median {np.median(a):7.1f} min {a.min():7.1f} us | walk median "
          f"{np.median(b):7.1f} min {b.min():7.1f} us | skip / walk, median of the pairs "
          f"{np.median(a / b):.3f}")
