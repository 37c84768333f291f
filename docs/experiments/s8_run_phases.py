"""Session 8 probe: where DEMEngine.run()'s wall time goes at each size of the bench
workload: the pooled launches, the list rebuilds (synced), the rest
ns per particle-step.

    python docs/experiments/s8_run_phases.py 10000,100000,1000000 4
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=None)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

sizes = [int(s) for s in sys.argv[1].split(',')]
reps = int(sys.argv[2])
engs = {}
acc = {}
for n in sizes:
    w = bench_workload(n)
    e = bench_engine(w)
    e.compute_forces()
    e.run(20)
    ti.sync()
    t = {'pool': 0.0, 'rebuild': 0.0}
    acc[n] = t
    pool = e._fused_steps_pool
    def timed_pool(*a, _p=pool, _t=t):
        t0 = time.perf_counter()
        r = _p(*a)
        _t['pool'] += time.perf_counter() - t0
        return r
    e._fused_steps_pool = timed_pool
    rb = e.nlist.rebuild
    def timed_rb(*a, _r=rb, _t=t):
        t0 = time.perf_counter()
        _r(*a)
        ti.sync()
        _t['rebuild'] += time.perf_counter() - t0
    e.nlist.rebuild = timed_rb
    engs[n] = e
for r in range(reps):
    for n, e in engs.items():
        steps = max(500, int(5e7 / n))
        for k in acc[n]:
            acc[n][k] = 0.0
        t0 = time.perf_counter()
        e.run(steps)
        ti.sync()
        wall = time.perf_counter() - t0
        ps = e.state.n * steps / 1e9
        t = acc[n]
        rest = wall - t["pool"] - t["rebuild"]
        print(f"rep {r} N {n:>8} total {wall / ps:6.2f}  pool {t['pool'] / ps:6.2f}  "
              f"rebuild {t['rebuild'] / ps:5.2f}  rest {rest / ps:5.2f} ns", flush=True)
