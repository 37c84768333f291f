#!/usr/bin/env python3
"""Cost of one parallel loop on Taichi's CPU backend, against the same loop serialised.

    python tools/parallel_overhead.py [--threads 2] [--sizes 1100 2048 11000 110000]

A kernel of 8 consecutive loops ``a[i] += 1`` over n items, launched 100 times (best of 5):
once as ordinary (parallel) range-fors, once with ``ti.loop_config(serialize=True)``. The
difference per loop is what the thread pool costs each time a parallel loop starts and ends
(waking the worker threads, waiting for the last one), paid once per loop whatever its size.
The DEM makes one parallel pass per step, so at small N this fixed cost is a visible part of
the time per particle-step (docs/performance.md, "Time per particle-step").
"""

import argparse
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1100, 2048, 11000, 110000])
    a = ap.parse_args(argv)

    import taichi as ti

    ti.init(arch=ti.cpu, cpu_max_num_threads=a.threads, log_level=ti.WARN)
    field = ti.field(ti.f64, max(a.sizes))

    @ti.kernel
    def parallel(n: ti.i32, reps: ti.template()):
        for _ in ti.static(range(reps)):
            for i in range(n):
                field[i] += 1.0

    @ti.kernel
    def serial(n: ti.i32, reps: ti.template()):
        for _ in ti.static(range(reps)):
            ti.loop_config(serialize=True)
            for i in range(n):
                field[i] += 1.0

    print(f"threads {a.threads}: microseconds per loop of 8 in one kernel, best of 5 x 100")
    for n in a.sizes:
        per = {}
        for f in (parallel, serial):
            f(n, 8)
            best = 1e9
            for _ in range(5):
                t0 = time.perf_counter()
                for _ in range(100):
                    f(n, 8)
                best = min(best, (time.perf_counter() - t0) / 100)
            per[f.__name__] = best / 8 * 1e6
        print(f"n {n:>7}: parallel {per['parallel']:7.1f} us, serialised {per['serial']:7.1f} us, "
              f"difference {per['parallel'] - per['serial']:7.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
