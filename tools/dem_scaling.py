#!/usr/bin/env python3
"""Time per particle-step of the bench workload from 1e4 to 1e6 particles, in one process.

    python tools/dem_scaling.py [--sizes 10000 100000 1000000] [--arch cpu] [--repeat 2]
                                [--threads T] [--keep-awake K]

Each size: the bench workload (random sequential addition start, phi 0.30), ``warmup``
steps, then max(500, 5e7 / N) timed steps (several list rebuilds), best of ``--repeat``
rounds; each round runs every size once, in turn, so drifting machine load weighs on all
sizes alike.

``--keep-awake K`` is a diagnostic: K idle-priority spinners for the whole measurement
(``tools/keep_awake.py``), which keep idle vCPUs from halting.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from keep_awake import keep_awake  # noqa: E402

from taichi_shock.bench import bench_workload, run_bench  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--precision", default="f64")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (all cores)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep-awake", type=int, default=0, metavar="K",
                    help="K idle-priority spinners keep idle vCPUs awake (diagnostic)")
    ap.add_argument("--kernels", action="store_true",
                    help="Taichi's kernel profiler: per-task min / mean / max after each round")
    args = ap.parse_args(argv)
    if args.kernels:  # run_bench initialises Taichi; ask it for the kernel profiler
        import taichi as ti

        init = ti.init
        ti.init = lambda **kw: init(**kw, kernel_profiler=True)
    spinners = keep_awake(args.keep_awake)
    try:
        return _measure(args)
    finally:
        for p in spinners:
            p.terminate()


def _measure(args) -> int:
    """Rounds of one run per size, sizes in turn (not all repeats of one size, then the
    next): a machine that slows down or speeds up during the measurement then weighs on
    every size alike. Best of the rounds per size; the median is printed beside it."""
    sizes = list(args.sizes)
    work = {n: bench_workload(n) for n in sizes}
    steps = {n: max(500, int(5e7 / n)) for n in sizes}
    runs = {n: [] for n in sizes}
    for k in range(args.repeat):
        for n in sizes:
            r = run_bench(steps=steps[n], arch=args.arch, precision=args.precision,
                          workload=work[n], threads=args.threads)
            runs[n].append(r)
            if not args.json:
                print(f"  round {k + 1}: N {n:>8}  {r['ns_per_particle_step']:7.2f} ns",
                      flush=True)
        if args.kernels:
            import taichi as ti

            ti.profiler.print_kernel_profiler_info("count")
    rows = []
    for n in sizes:
        best = min(runs[n], key=lambda r: r["wall_s"])
        ns = sorted(r["ns_per_particle_step"] for r in runs[n])
        best = dict(best, median_ns_per_particle_step=ns[len(ns) // 2],
                    all_ns_per_particle_step=[r["ns_per_particle_step"] for r in runs[n]])
        rows.append(best)
        if not args.json:
            print(f"N {len(work[n].positions_d):>8}  steps {steps[n]:>5}  ns/particle-step "
                  f"{best['ns_per_particle_step']:7.2f} "
                  f"(median {best['median_ns_per_particle_step']:6.2f}, "
                  f"CPU {best['cpu_ns_per_particle_step']:6.2f})"
                  f"  particle-steps/s {best['particle_steps_per_s']:.4g}  rebuilds "
                  f"{best['rebuilds']}  bytes/particle {best['bytes_per_particle']:.0f}",
                  flush=True)
    t = [r["ns_per_particle_step"] for r in rows]
    spread = max(t) / min(t) - 1.0
    c = [r["cpu_ns_per_particle_step"] for r in rows]
    cpu_spread = max(c) / min(c) - 1.0
    if args.json:
        print(json.dumps({"rows": rows, "spread": spread, "cpu_spread": cpu_spread}))
    else:
        print(f"max/min - 1 of time per particle-step: wall {100 * spread:.1f} %, "
              f"CPU {100 * cpu_spread:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
