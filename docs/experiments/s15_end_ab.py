"""Session 15: run()'s end (the final forces and half kick) done by the pooled launch's
workers against the host's two launches (the launch's ``finish`` argument forced to 0),
pieces of run() taking turns on one engine (the order rotated every piece, each block
restarted from one state). Each mode is listed twice: the repeat is the A/A control. The
results are the same bit for bit (tests/test_dem.py::test_pooled_passes_equal_plain_passes);
only the time differs.

    # particles, threads, steps a piece, pieces a block, blocks:
    python docs/experiments/s15_end_ab.py 10000 2 100 20 16
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
import taichi as ti  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402
from taichi_shock.bench import WARMUP_STEPS, bench_engine, bench_workload  # noqa: E402

N, threads, P, pieces, blocks = (int(a) for a in sys.argv[1:6])
init_taichi("cpu", "f64", threads=threads)
e = bench_engine(bench_workload(N))
e.compute_forces()
e.run(WARMUP_STEPS)
ti.sync()
nl = e.nlist
start = e.state.to_numpy(fields=("position", "velocity"))
kernel = e._fused_steps_pool


def host_end(*a):  # the same launch, run()'s end left to the host
    return kernel(*a[:10], 0, a[11])


modes = {"host": host_end, "pool": kernel, "host (A/A)": host_end,
         "pool (A/A)": kernel}
names = list(modes)
tot = {k: 0.0 for k in modes}
builds = {k: 0 for k in modes}
for b in range(blocks):
    e.state.load_numpy(start)
    e.invalidate()
    e.compute_forces()
    ti.sync()
    blk = {k: 0.0 for k in modes}
    for p in range(pieces):
        r = (p + b) % len(names)
        for k in names[r:] + names[:r]:
            e._fused_steps_pool = modes[k]
            b0 = e.rebuilds
            t0 = time.perf_counter()
            e.run(P)
            ti.sync()
            blk[k] += time.perf_counter() - t0
            builds[k] += e.rebuilds - b0
    for k in modes:
        tot[k] += blk[k]
    print(f"block {b}: " + "  ".join(f"{k} {blk[k] / (pieces * P * N) * 1e9:.2f}"
                                     for k in modes) + " ns", flush=True)
ns = {k: tot[k] / (blocks * pieces * P * N) * 1e9 for k in modes}
print("total: " + "  ".join(f"{k} {ns[k]:.2f} ns ({builds[k]} builds)" for k in modes))
pair1 = ns["pool"] / ns["host"]
pair2 = ns["pool (A/A)"] / ns["host (A/A)"]
print(f"in the pool / on the host: {pair1:.3f} and {pair2:.3f} (A/A: host "
      f"{ns['host (A/A)'] / ns['host']:.3f}, pool {ns['pool (A/A)'] / ns['pool']:.3f})")
