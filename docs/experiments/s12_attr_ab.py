"""Session 12 A/B of a runtime setting of DEMEngine (``pool_follow``, ``pool_run_min``), one
engine, the values taking turns every PIECE steps (the same dynamics: each value's pieces
see the same particles), timing the pooled launches alone (the rebuilds between them fall
into whichever piece the criterion fires in, and at 1e4 particles one costs ~12 % of a
64-step piece, so timing whole pieces aliases their pattern with the turns). Blocks restart
from one state; which value leads rotates by block. Listing one value twice is an A/A
control: it shows the harness's resolution. ``run`` as an eighth argument times whole
``run()`` pieces less their rebuilds instead (the launches, the host's work between them,
the thread pool's wake-ups). ``POOL_SUBSTEPS`` (the most passes a launch) sizes the
kernel's counters: the engine is built for the largest value.

    # N, piece (steps), blocks, threads, pieces per block, attribute, values [run]:
    python docs/experiments/s12_attr_ab.py 10000 64 6 2 20 pool_follow 2,2,6,0
    python docs/experiments/s12_attr_ab.py 10000 100 8 2 16 POOL_SUBSTEPS 32,32,128 run
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from ab_engine import restart  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=int(sys.argv[4]))
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402
from taichi_shock.dem import DEMEngine  # noqa: E402

n, piece, blocks, per_block = (int(sys.argv[i]) for i in (1, 2, 3, 5))
attr = sys.argv[6]
values = [int(v) for v in sys.argv[7].split(",")]
whole = len(sys.argv) > 8 and sys.argv[8] == "run"
labels = [f"{v}" + "'" * values[:i].count(v) for i, v in enumerate(values)]  # 2, 2', ...
if attr == "POOL_SUBSTEPS":
    DEMEngine.POOL_SUBSTEPS = max(values)
e = bench_engine(bench_workload(n))
spent = {k: 0.0 for k in labels}
now = [labels[0]]


def timer(f, sign):
    def timed(*a):
        t0 = time.perf_counter()
        out = f(*a)  # the pooled launch returns a value; a rebuild is synced by run()
        spent[now[0]] += sign * (time.perf_counter() - t0)
        return out
    return timed


if whole:  # run() less its rebuilds
    e._rebuild = timer(e._rebuild, -1.0)
else:
    e._fused_steps_pool = timer(e._fused_steps_pool, 1.0)
e.compute_forces()
e.run(40)
ti.sync()
start = e.state.to_numpy()
tot = {k: 0.0 for k in labels}
ratios = {k: [] for k in labels}
for b in range(blocks):
    restart(e, start)
    for k in labels:
        spent[k] = 0.0
    order = labels[b % len(labels):] + labels[:b % len(labels)]
    for j in range(per_block):
        for k in (order if j % 2 == 0 else order[::-1]):
            now[0] = k
            setattr(e, attr, values[labels.index(k)])
            t0 = time.perf_counter()
            e.run(piece)
            ti.sync()
            if whole:
                spent[k] += time.perf_counter() - t0
    for k in labels:
        tot[k] += spent[k]
        ratios[k].append(spent[k] / spent[labels[0]])
    ps = n * piece * per_block
    print(f"block {b}: " + ", ".join(f"{attr} {k}: {spent[k] / ps * 1e9:.2f} ns"
                                     for k in labels), flush=True)
ps = n * piece * per_block * blocks
what = "run() less rebuilds" if whole else "pooled launches'"
print(f"N {n}, {what} time per particle-step (over {labels[0]}):")
for k in labels:
    r = np.array(ratios[k])
    print(f"  {attr} {k}: {tot[k] / ps * 1e9:.2f} ns, {tot[k] / tot[labels[0]]:.3f}; block "
          f"ratios median {np.median(r):.3f} ({r.min():.3f}-{r.max():.3f})")
