"""Session 18: the list build on one worker against two, at one size (the rebuild's pooled
kernels' ``workers`` argument, on the same 2-thread pool; the fused steps keep two). The
modes take turns in pieces of run() (``s15_common.pieces_ab``); each list build is also
timed on its own. The results are the same bit for bit either way.

    python docs/experiments/s18_rebuild_workers.py 10000 100 20 8   # N, steps, pieces, blocks
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import pieces_ab, warm_engine

n, steps, pieces, blocks = (int(a) for a in sys.argv[1:5])
e = warm_engine(n, 2)
nl = e.nlist
full = nl._pool_workers()
builds = {"two": [], "one": []}
mode = {"name": "two"}
rebuild = nl.rebuild


def timed_rebuild(*a, **k):
    t0 = time.perf_counter()
    rebuild(*a, **k)
    builds[mode["name"]].append(time.perf_counter() - t0)


nl.rebuild = timed_rebuild


def use(name):
    mode["name"] = name
    w = full if name == "two" else 1
    nl._pool_workers = lambda: w


ns = pieces_ab(e, {"two": "two", "one": "one"}, use, steps, pieces, blocks)
for k, t in builds.items():
    t = np.array(t[1:]) * 1e3
    print(f"{k}: {len(t)} builds, median {np.median(t):.3f} ms (p10 {np.percentile(t, 10):.3f},"
          f" p90 {np.percentile(t, 90):.3f}); run() {ns[k]:.2f} ns/particle-step")
ti.sync()
