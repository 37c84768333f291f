"""Session 18: the force rows' first entries unrolled (masked, then the loop for the rest),
against the plain loop. Needs ``s18_unroll_probes.patch`` applied (``git apply``: it adds
``ContactForces.UNROLL``). One engine per value listed (list a value twice for an A/A
control), all from the same bench gas; they take turns in pieces of run(), the order
rotated every piece, all restarted every 20 pieces. Prints ns per particle-step, each
mode's time over the first's, and whether all ended on the same positions bit for bit.

    python docs/experiments/s18_row_unroll_ab.py 100000 100 40 0,0,2,3   # N steps pieces U,..
"""
import sys
import time

import numpy as np
import taichi as ti
from s15_common import warm_engine

from taichi_shock.bench import WARMUP_STEPS, bench_engine, bench_workload

n, steps, pieces = (int(a) for a in sys.argv[1:4])
values = [int(a) for a in sys.argv[4].split(",")]
warm_engine(1000, 2)  # Taichi on the CPU in f64, 2 threads
w = bench_workload(n)
engines = []
for u in values:
    e = bench_engine(w)
    e.forces.UNROLL = u  # before the first compilation
    e.compute_forces()
    e.run(WARMUP_STEPS)
    engines.append(e)
ti.sync()
start = [e.state.to_numpy(fields=("position", "velocity")) for e in engines]
tot = [0.0] * len(engines)
for p in range(pieces):
    if p % 20 == 0:
        for e, s in zip(engines, start, strict=True):
            e.state.load_numpy(s)
            e.invalidate()
            e.compute_forces()
        ti.sync()
    r = p % len(engines)
    for k in list(range(r, len(engines))) + list(range(r)):
        t0 = time.perf_counter()
        engines[k].run(steps)
        ti.sync()
        tot[k] += time.perf_counter() - t0
x = [e.state.to_numpy(fields=("position",))["position"] for e in engines]
same = all(np.array_equal(x[0], y) for y in x)
print(f"{n} particles: " + "  ".join(
    f"U{u} {t / (pieces * steps * n) * 1e9:.2f} ns" for u, t in zip(values, tot, strict=True))
    + "  over the first: " + " ".join(f"{t / tot[0]:.3f}" for t in tot[1:])
    + f"  same bits: {same}")
