"""Session 16: is Python's garbage collector in run()'s tail? run(P) in pieces on the bench
gas, Python's collections timed with ``gc.callbacks``, each piece's wall time logged with
the collections that fell inside it; then the same with ``gc.freeze()`` after the setup.

    # particles, pieces, piece steps:
    python docs/experiments/s16_gc_probe.py 10000 300 100
"""
import gc
import sys
import time

import numpy as np
import taichi as ti
from s15_common import warm_engine

N, pieces, P = (int(a) for a in sys.argv[1:4])
e = warm_engine(N, None)
gcs = []  # (generation, seconds)
t_start = {}


def cb(phase, info):
    if phase == "start":
        t_start[0] = time.perf_counter()
    else:
        gcs.append((info["generation"], time.perf_counter() - t_start[0], info["collected"]))


gc.callbacks.append(cb)
for mode in ("plain", "frozen", "plain", "frozen"):
    if mode == "frozen":
        gc.freeze()
    else:
        gc.unfreeze()
    print(f"{mode}: {gc.get_freeze_count()} objects frozen, gc counts {gc.get_count()}")
    t = []
    g0 = len(gcs)
    gin = []
    for _ in range(pieces):
        k0 = len(gcs)
        t0 = time.perf_counter()
        e.run(P)
        ti.sync()
        t.append(time.perf_counter() - t0)
        gin.append(sum(d for _, d, _ in gcs[k0:]))
    t = np.array(t) * 1e3
    gin = np.array(gin) * 1e3
    mine = gcs[g0:]
    by = {g: [d for gg, d, _ in mine if gg == g] for g in (0, 1, 2)}
    print(f"  pieces mean {t.mean():.3f} median {np.median(t):.3f} max {t.max():.3f} ms; "
          + "  ".join(f"gen{g}: {len(v)} x {1e3 * np.mean(v) if v else 0:.3f} ms "
                      f"(max {1e3 * max(v) if v else 0:.3f})" for g, v in by.items())
          + f"; gc in pieces {gin.sum():.1f} ms of {t.sum():.1f}")
    slow = np.argsort(-t)[:6]
    print("  slowest: " + ", ".join(f"{t[i]:.2f} (gc {gin[i]:.2f})" for i in slow))
