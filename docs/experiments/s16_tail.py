"""Session 16: where 1e4's tail in the interleaved flatness run comes from. The sizes'
pieces interleaved as ``tools/dem_scaling.py --interleave`` runs them, each piece logged
with the size that ran before it, its list builds and its steal jiffies.

    # rounds, piece steps, sizes:
    python docs/experiments/s16_tail.py 3 100 10000 100000 1000000
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
import taichi as ti  # noqa: E402
from proc_stat import proc_stat  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402
from taichi_shock.bench import WARMUP_STEPS, bench_engine, bench_workload  # noqa: E402

rounds, P = int(sys.argv[1]), int(sys.argv[2])
sizes = [int(a) for a in sys.argv[3:]]
init_taichi("cpu", "f64")
engines, starts = {}, {}
for n in sizes:
    e = bench_engine(bench_workload(n))
    e.compute_forces()
    e.run(WARMUP_STEPS)
    ti.sync()
    engines[n] = e
    starts[n] = e.state.to_numpy(fields=("position", "velocity"))
steps = {n: -(-max(500, int(5e7 / n)) // P) * P for n in sizes}
log = []  # (size, previous size, ns per particle-step, builds, steal share)
for _k in range(rounds):
    done = {}
    for n, e in engines.items():
        e.state.load_numpy(starts[n])
        e.invalidate()
        e.compute_forces()
        done[n] = 0
    ti.sync()
    prev = None
    while any(done[n] < steps[n] for n in sizes):
        n = min((m for m in sizes if done[m] < steps[m]), key=lambda m: done[m] / steps[m])
        e = engines[n]
        b0 = e.rebuilds
        j0 = proc_stat()
        t0 = time.perf_counter()
        e.run(P)
        ti.sync()
        dt = time.perf_counter() - t0
        j1 = proc_stat()
        st = (j1[1] - j0[1]) / max(1, j1[2] - j0[2]) if j0 and j1 else 0.0
        log.append((n, prev, dt / (e.state.n * P) * 1e9, e.rebuilds - b0, st))
        done[n] += P
        prev = n
for n in sizes:
    rows = [r for r in log if r[0] == n]
    t = np.array([r[2] for r in rows])
    print(f"N {n}: total {t.mean():.2f} ns  median {np.median(t):.2f}  pieces {len(t)}")
    for what, sel in (("after itself", lambda r, n=n: r[1] == n),
                      ("after another size", lambda r, n=n: r[1] not in (n, None)),
                      ("with a build", lambda r: r[3] > 0),
                      ("without a build", lambda r: r[3] == 0),
                      ("after itself, no build", lambda r, n=n: r[1] == n and r[3] == 0),
                      ("after another, no build",
                       lambda r, n=n: r[1] not in (n, None) and r[3] == 0)):
        s = np.array([r[2] for r in rows if sel(r)])
        if len(s):
            print(f"  {what:26s} n {len(s):4d}  mean {s.mean():6.2f}  median {np.median(s):6.2f}"
                  f"  max {s.max():6.2f}")
    worst = sorted(rows, key=lambda r: -r[2])[:8]
    print("  slowest: " + ", ".join(f"{r[2]:.1f} (after {r[1]}, {r[3]} b, st {100*r[4]:.0f}%)"
                                    for r in worst))
