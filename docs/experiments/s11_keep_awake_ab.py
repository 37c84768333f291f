"""Session 11 A/B: does waking a halted vCPU cost 1e4 its time on two threads? Two
idle-priority spinners (``tools/keep_awake.py``) keep the vCPUs from halting; here they are
started once and then stopped (SIGSTOP) or let run (SIGCONT) in alternate pieces of
``run()`` on one engine per size, each block restarted from one state, and each setting's
time is summed.

    # sizes, particle-steps per piece, blocks, pieces per block:
    python docs/experiments/s11_keep_awake_ab.py 10000,100000 3e6 4 10
"""
import os
import signal
import sys
import time
from pathlib import Path

root = Path(__file__).resolve().parents[2]  # the repository root
sys.path.insert(0, str(root))
sys.path.insert(0, str(root / "tools"))
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=2)
import taichi as ti  # noqa: E402
from keep_awake import keep_awake  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

sizes = [int(x) for x in sys.argv[1].split(",")]
work = float(sys.argv[2])
blocks, pieces = int(sys.argv[3]), int(sys.argv[4])
engines = {}
for n in sizes:
    e = bench_engine(bench_workload(n))
    e.compute_forces()
    e.run(20)
    engines[n] = (e, e.state.to_numpy())
procs = keep_awake(2)
time.sleep(0.5)


def spinners(on):
    for p in procs:
        os.kill(p.pid, signal.SIGCONT if on else signal.SIGSTOP)


spinners(False)
total = {(n, a): 0.0 for n in sizes for a in (0, 1)}
try:
    for b in range(blocks):
        for n, (e, start) in engines.items():
            e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
            e.invalidate()
            e.compute_forces()
            steps = max(2, int(work / n))
            bt = {0: 0.0, 1: 0.0}
            for k in range(pieces):
                for a in ((0, 1) if k % 2 == 0 else (1, 0)):
                    spinners(a == 1)
                    time.sleep(0.002)
                    ti.sync()
                    t0 = time.perf_counter()
                    e.run(steps)
                    ti.sync()
                    bt[a] += time.perf_counter() - t0
                    spinners(False)
            for a in (0, 1):
                total[(n, a)] += bt[a]
            ps = n * steps * pieces
            print(f"block {b} N {n:8d}: stopped {bt[0] / ps * 1e9:6.2f} ns, spinning "
                  f"{bt[1] / ps * 1e9:6.2f} ns, ratio {bt[1] / bt[0]:.3f}", flush=True)
finally:
    for p in procs:
        os.kill(p.pid, signal.SIGCONT)
        p.terminate()
for n in sizes:
    ps = n * max(2, int(work / n)) * pieces * blocks
    print(f"N {n}: spinners stopped {total[(n, 0)] / ps * 1e9:.2f} ns, running "
          f"{total[(n, 1)] / ps * 1e9:.2f} ns, ratio {total[(n, 1)] / total[(n, 0)]:.3f}")
