#!/usr/bin/env python3
"""A/B (benchmark, not a test): DEMEngine.run() with the pooled single-task kernel against the
plain per-pass kernel, alternating in one process on the same state.

    python tools/dem_pool_ab.py [--particles 10000] [--steps 3000] [--repeat 4] [--threads T]

The bench workload (``taichi_shock.bench.bench_workload``) is loaded into one engine; each
repeat runs ``--steps`` steps with the plain launches (``_fused_steps``: one parallel task
per pass, plus the serial rebuild check) and then with the pooled one
(``_fused_steps_pool``: up to ``DEMEngine.POOL_SUBSTEPS`` passes in one parallel task),
from the same start. Prints ns per particle-step (wall and process CPU), the list rebuilds,
and whether the two end states are equal bit for bit.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.backend import init_taichi  # noqa: E402
from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    init_taichi("cpu", "f64", threads=a.threads)
    import taichi as ti

    w = bench_workload(a.particles)
    n = len(w.positions_d)
    eng = bench_engine(w)
    state = eng.state
    start = state.to_numpy()
    pooled = eng._pool_workers
    if pooled() == 0:
        print("one thread: run() never pools; nothing to compare")
        return 1
    rows = {"plain": [], "pooled": []}
    for rep in range(a.repeat):
        ends = {}
        for mode in ("plain", "pooled"):
            state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
            eng.invalidate()
            eng.compute_forces()
            eng._pool_workers = (lambda: 0) if mode == "plain" else pooled
            eng.run(40 if rep == 0 else 5)  # compiles every kernel the timed part uses
            ti.sync()
            r0 = eng.rebuilds
            t0, c0 = time.perf_counter(), time.process_time()
            eng.run(a.steps)
            ti.sync()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            d = state.to_numpy()
            o = np.argsort(d["pid"])
            ends[mode] = (d["position"][o], d["velocity"][o])
            ns, cns = wall / (n * a.steps) * 1e9, cpu / (n * a.steps) * 1e9
            rows[mode].append(ns)
            print(f"repeat {rep}  {mode:6s}  N {n}  {ns:7.2f} ns/particle-step (CPU {cns:6.2f})"
                  f"  rebuilds {eng.rebuilds - r0}", flush=True)
        same = all(np.array_equal(x, y) for x, y in zip(ends["plain"], ends["pooled"],
                                                          strict=True))
        print(f"repeat {rep}  end states equal bit for bit: {same}")
    bp, bq = min(rows["plain"]), min(rows["pooled"])
    print(f"best: plain {bp:.2f}, pooled {bq:.2f} ns/particle-step; plain / pooled = "
          f"{bp / bq:.2f}; medians {np.median(rows['plain']):.2f} / "
          f"{np.median(rows['pooled']):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
