"""Session 16: what a slow piece of run() is made of: every launch of each piece timed
(as ``s15_run_parts.py``), then the slowest pieces' launches printed beside a median
piece's, to tell a stall in one launch (a thread descheduled while the other waits) from a
machine that runs slow throughout.

    # particles, threads, pieces (of 100 steps):
    python docs/experiments/s16_slow_pieces.py 10000 2 400
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import timed, warm_engine

N, threads, pieces = (int(a) for a in sys.argv[1:4])
e = warm_engine(N, threads)
nl = e.nlist
log = []
timed(e, "_fused_steps_pool", "pool", log, sync=False)
timed(nl, "rebuild", "rebuild", log, sync=False)
timed(e.integrator, "kick_drift_tracked", "kick_drift", log, sync=False)
timed(nl, "needs_rebuild", "check", log, sync=False)
rows = []
for _ in range(pieces):
    k0 = len(log)
    t0 = time.perf_counter()
    e.run(100)
    ti.sync()
    rows.append((time.perf_counter() - t0, log[k0:]))
t = np.array([r[0] for r in rows]) * 1e3
print(f"N {N} threads {threads}: pieces mean {t.mean():.3f} median {np.median(t):.3f} ms")
pool = [(d, abs(r)) for _, lg in rows for tag, d, r in lg if tag == "pool"]
us = np.array([d / p for d, p in pool]) * 1e6
print(f"pooled launches: us a pass median {np.median(us):.1f}, p90 {np.percentile(us, 90):.1f}, "
      f"max {us.max():.1f}")


def show(i):
    s = "  ".join(f"{tag}{'' if r is None else f'[{r}]'} {d * 1e3:.2f}" for tag, d, r in rows[i][1])
    print(f"  piece {i:4d} {t[i]:7.2f} ms: {s}")


order = np.argsort(t)
print("median pieces:")
for i in order[len(order) // 2: len(order) // 2 + 3]:
    show(i)
print("slowest pieces:")
for i in order[::-1][:12]:
    show(i)
