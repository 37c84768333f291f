"""Session 15: where a piece of run() goes at one size, each of its launches timed alone
(a sync before and after each, so the parts add up to a little more than run() takes): the
first half-step, the criterion, the pooled launches (those a rebuild ends, those after a
rebuild, the others), the copy of the second buffers, the rebuilds, the final forces and
half kick. Since session 16 the first pooled launch does the first half-step and the
criterion itself when the list is current (``DEMEngine.pooled_start``), and its last one
the copy, final forces and kick (session 15), so those host launches appear only when the
list was stale or the last launch's criterion fired.

    # particles, threads, pieces (of 100 steps):
    python docs/experiments/s15_run_parts.py 10000 2 200
"""
import collections
import sys
import time

import numpy as np
import taichi as ti
from s15_common import timed, warm_engine

N, threads, pieces = (int(a) for a in sys.argv[1:4])
e = warm_engine(N, threads)
nl = e.nlist
log = []
timed(e, "_fused_steps_pool", "pool", log)
timed(nl, "rebuild", "rebuild", log)
timed(e.integrator, "copy_back", "copy", log)
timed(e.forces, "compute", "forces", log)
timed(e.integrator, "kick", "kick", log)
timed(e.integrator, "kick_drift_tracked", "kick_drift", log)
timed(nl, "needs_rebuild", "check", log)
total = []
for _ in range(pieces):
    t0 = time.perf_counter()
    e.run(100)
    ti.sync()
    total.append(time.perf_counter() - t0)
print(f"N {N} threads {threads}: piece median {np.median(total) * 1e3:.3f} ms, "
      f"sum {sum(total) * 1e3:.1f} ms")
parts = collections.defaultdict(list)
prev = None
for tag, dt, r in log:
    key = tag
    if tag == "pool":
        key = "pool after a rebuild" if prev == "rebuild" else "pool"
        key += ", fired" if r < 0 else ""
        parts[key + ": passes"].append(abs(r))
    parts[key].append(dt * 1e3)
    prev = tag
for k, v in sorted(parts.items()):
    v = np.array(v)
    if k.endswith(": passes"):
        print(f"  {k:30s} n {len(v):5d}  mean {v.mean():.1f}")
    else:
        print(f"  {k:30s} n {len(v):5d}  sum {v.sum():8.1f}  median {np.median(v):.3f}  "
              f"mean {v.mean():.3f} ms")
