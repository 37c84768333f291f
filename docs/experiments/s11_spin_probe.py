"""Session 11 probe: how much of the pooled kernel's time its workers spend spinning, at
dependency waits (a second pass waiting for the first pass's runs) and at sweep ends
(waiting for the last worker to finish a sweep and run its checks). Needs
``s11_spin_counters.patch`` applied (per-thread poll counters in
``DEMEngine._fused_steps_pool``); a poll's cost is calibrated with the same load, delay
loop and counter increment.

    git apply docs/experiments/s11_spin_counters.patch
    # sizes, particle-steps per size and round, threads, rounds:
    python docs/experiments/s11_spin_probe.py 10000,100000,1000000 5e7 2 4

Prints per size and round: ns per particle-step, and the spinning as a share of the
threads' time (threads x wall). A host that takes a vCPU away shows here only as the
other thread's spinning while it waits.
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

threads = int(sys.argv[3])
init_taichi("cpu", "f64", threads=threads)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

sizes = [int(x) for x in sys.argv[1].split(",")]
work = float(sys.argv[2])
engines = {}
for n in sizes:
    e = bench_engine(bench_workload(n))
    e.compute_forces()
    e.run(20)
    engines[n] = e
e0 = engines[sizes[0]]
line = ti.field(ti.i32, 16)
count = ti.field(ti.i64, 16)


@ti.kernel
def calibrate(k: ti.i32) -> ti.i32:
    c = 0
    for _ in range(1):
        for _q in range(k):
            count[0] += 1
            got = ti.atomic_add(line[0], 0)
            if e0._pool_delay(got):
                c += 1
    return c


calibrate(10)
t0 = time.perf_counter()
calibrate(2_000_000)
tp = (time.perf_counter() - t0) / 2e6
print(f"one poll {tp * 1e9:.1f} ns")
for rep in range(int(sys.argv[4])):
    for n, e in engines.items():
        e._polls.fill(0)
        steps = max(10, int(work / n))
        ti.sync()
        t0 = time.perf_counter()
        e.run(steps)
        ti.sync()
        w = time.perf_counter() - t0
        p = e._polls.to_numpy().reshape(-1, 16)[:threads, :3]
        print(f"round {rep} N {n:8d} {w / n / steps * 1e9:6.2f} ns/particle-step  "
              f"dependency waits {p[:, 0].sum() * tp / (threads * w) * 100:5.1f} %  "
              f"sweep-end waits {p[:, 1].sum() * tp / (threads * w) * 100:5.1f} %  "
              f"sweeps ended per thread {p[:, 2].tolist()}", flush=True)
