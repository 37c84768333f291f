#!/usr/bin/env python3
"""A/B (benchmark, not a test): two variants of DEMEngine.run() alternating in one process
from the same start.

    python tools/dem_pool_ab.py [--particles 10000] [--steps 3000] [--repeat 4] [--threads T]
                                [--compare pool|image|follow]

``--compare pool`` (default): the plain launches (``_fused_steps``: one parallel task per
pass, plus the serial rebuild check) against the pooled one (``_fused_steps_pool``: up to
``DEMEngine.POOL_SUBSTEPS`` passes in one parallel task), on one engine; with
``--threads 1`` the pooled kernel has a single worker (run()'s path there).
``--compare image``: the minimum image in every force row and displacement
(``VerletList.IMAGE_FREE = False``) against the image-free rows away from the periodic
faces (the default), on two engines.
``--compare follow``: the pooled kernel's second pass of each sweep after the first
(``DEMEngine.pool_follow = 0``) against a few runs behind it (the default), on one
engine.

The bench workload (``taichi_shock.benchmarks.bench.bench_workload``) is loaded; each repeat runs
``--steps`` steps of each variant from the same start. Prints ns per particle-step (wall
and process CPU), the list rebuilds, and whether the two end states are equal bit for bit.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.bench import bench_engine, bench_workload  # noqa: E402
from taichi_shock.engine.backend import init_taichi  # noqa: E402


def _no_pool() -> int:
    return 0  # DEMEngine._pool_workers for "no pool": the plain launches


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--compare", choices=("pool", "image", "follow"), default="pool")
    a = ap.parse_args(argv)
    init_taichi("cpu", "f64", threads=a.threads)
    import taichi as ti

    w = bench_workload(a.particles)
    n = len(w.positions_d)
    eng = bench_engine(w)
    start = eng.state.to_numpy()
    pooled = eng._pool_workers
    if a.compare == "pool":
        if pooled() == 0:
            print("a GPU: run() never pools; nothing to compare")
            return 1
        f = eng.pool_follow
        variants = {"plain": (eng, _no_pool, f), "pooled": (eng, pooled, f)}
    elif a.compare == "follow":
        variants = {"after": (eng, pooled, 0), "following": (eng, pooled, eng.pool_follow)}
    else:
        other = bench_engine(w)
        other.nlist.IMAGE_FREE = False  # read when its passes compile
        variants = {"image": (other, other._pool_workers, other.pool_follow),
                    "image-free": (eng, pooled, eng.pool_follow)}
    names = list(variants)
    rows = {k: [] for k in names}
    for rep in range(a.repeat):
        ends = {}
        for mode, (e, workers, follow) in variants.items():
            state = e.state
            state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
            e.invalidate()
            e.compute_forces()
            e._pool_workers = workers
            e.pool_follow = follow
            e.run(40 if rep == 0 else 5)  # compiles every kernel the timed part uses
            ti.sync()
            r0 = e.rebuilds
            t0, c0 = time.perf_counter(), time.process_time()
            e.run(a.steps)
            ti.sync()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            d = state.to_numpy()
            o = np.argsort(d["pid"])
            ends[mode] = (d["position"][o], d["velocity"][o])
            ns, cns = wall / (n * a.steps) * 1e9, cpu / (n * a.steps) * 1e9
            rows[mode].append(ns)
            print(f"repeat {rep}  {mode:10s}  N {n}  {ns:7.2f} ns/particle-step "
                  f"(CPU {cns:6.2f})  rebuilds {e.rebuilds - r0}", flush=True)
        same = all(np.array_equal(x, y) for x, y in zip(ends[names[0]], ends[names[1]],
                                                          strict=True))
        print(f"repeat {rep}  end states equal bit for bit: {same}")
    bp, bq = min(rows[names[0]]), min(rows[names[1]])
    print(f"best: {names[0]} {bp:.2f}, {names[1]} {bq:.2f} ns/particle-step; "
          f"{names[0]} / {names[1]} = {bp / bq:.2f}; medians "
          f"{np.median(rows[names[0]]):.2f} / {np.median(rows[names[1]]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
