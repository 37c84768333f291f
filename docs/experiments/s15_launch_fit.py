"""Session 15: a pooled launch's fixed cost and its cost a pass, from launches of 1 to 64
passes, each from the same state just rebuilt (a straight-line fit of the medians).

    # particles, threads, repeats:
    python docs/experiments/s15_launch_fit.py 10000 2 10
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import pool_launch, warm_engine

N, threads, reps = (int(a) for a in sys.argv[1:4])
e = warm_engine(N, threads)
nl = e.nlist
start = e.state.to_numpy(fields=("position", "velocity"))
ms = [1, 2, 4, 8, 16, 32, 64]
res = {m: [] for m in ms}
for _ in range(reps):
    for m in ms:
        e.state.load_numpy(start)
        e.invalidate()
        e.compute_forces()
        e.first_half()
        if not e._list_current() or nl.needs_rebuild():
            e._rebuild(nl.run_chunk)
        ti.sync()
        t0 = time.perf_counter()
        code = pool_launch(e, m)  # without run()'s start and end, as in session 15
        ti.sync()
        res[m].append((time.perf_counter() - t0) * 1e3)
        assert code == m, code
for m in ms:
    a = np.array(res[m])
    print(f"m {m:3d}  min {a.min():.3f}  median {np.median(a):.3f} ms")
c, L = np.polyfit(np.array(ms, float), np.array([np.median(res[m]) for m in ms]), 1)
print(f"fit: {L:.3f} ms a launch + {c * 1e3:.1f} us a pass")
