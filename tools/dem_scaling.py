#!/usr/bin/env python3
"""Time per particle-step of the bench workload from 1e4 to 1e6 particles, in one process.

    python tools/dem_scaling.py [--sizes 10000 100000 1000000] [--arch cpu] [--repeat 2]
                                [--threads T] [--work W] [--interleave P]
                                [--keep-awake K]

Each size: the bench workload (random sequential addition start, phi 0.30), ``warmup``
steps, then max(500, W / N) timed steps (``--work W``, 5e7; several list rebuilds), best of
``--repeat`` rounds; each round runs every size once, in turn, so drifting machine load
weighs on all sizes alike.

The flatness target's measurement is ``--repeat 15 --interleave 100`` (docs/performance.md):
five rounds sample only ~3 s of the small sizes, and this shared VM's speed changes from one
second to the next.

``--interleave P`` measures the same rounds in pieces of P steps, the sizes' pieces
interleaved (each size gets its next piece when it is the furthest behind in its round), and
times the total per size over all rounds: every size then sees the same spells of a noisy
machine, where a best round per size favours the sizes whose rounds are short. Each round
still starts every size from the same state (the same dynamics as without it); a piece
costs about one extra pass of run()'s start and end, the same at every size. It also
prints, per size, the share of its pieces' CPU time the hypervisor took from this VM
(``steal``, Linux's /proc/stat): on 2 threads a vCPU taken away
stalls the other thread at the next dependency, which comes within microseconds at 1e4,
so a run's spread is to be read with it.

With ``--json`` the interleaved measurement also lists every piece in order (``pieces``:
its size, the size run before it in its round, its ns per particle-step, list builds and
steal share), for a look at the spread piece by piece.

``--keep-awake K`` is a diagnostic: K idle-priority spinners for the whole measurement
at Linux's SCHED_IDLE priority, which keep idle vCPUs from halting.
"""

import argparse
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.bench import bench_workload, run_bench  # noqa: E402
from taichi_shock.benchmarks.machine import proc_stat  # noqa: E402


def _spin() -> None:  # pragma: no cover - runs in a child process
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    while True:
        pass


def keep_awake(k: int) -> list:
    """Start k spinning processes at Linux's SCHED_IDLE priority: they get a core only when
    nothing else wants it, but keep idle vCPUs from halting. Stop them with terminate()."""
    procs = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(k)]
    for p in procs:
        p.start()
    return procs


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
    ap.add_argument("--work", type=float, default=5e7,
                    help="particle-steps per size and round (at least 500 steps): 5e7")
    ap.add_argument("--interleave", type=int, default=0, metavar="P",
                    help="pieces of P steps, the sizes interleaved; totals over all rounds")
    ap.add_argument("--kernels", action="store_true",
                    help="Taichi's kernel profiler: per-task min / mean / max after each round")
    args = ap.parse_args(argv)
    if args.kernels:  # run_bench initialises Taichi; ask it for the kernel profiler
        import taichi as ti

        init = ti.init
        ti.init = lambda **kw: init(**kw, kernel_profiler=True)
    spinners = keep_awake(args.keep_awake)
    try:
        return _measure_interleaved(args) if args.interleave > 0 else _measure(args)
    finally:
        for p in spinners:
            p.terminate()


def _measure(args) -> int:
    """Rounds of one run per size, sizes in turn (not all repeats of one size, then the
    next): a machine that slows down or speeds up during the measurement then weighs on
    every size alike. Best of the rounds per size; the median is printed beside it."""
    sizes = list(args.sizes)
    work = {n: bench_workload(n) for n in sizes}
    steps = {n: max(500, int(args.work / n)) for n in sizes}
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


def _measure_interleaved(args) -> int:
    """``--interleave P``: one engine per size, all alive at once. Each round resets every
    size to its start (the bench workload after ``warmup`` steps), then runs the sizes'
    steps in pieces of P, always the size with the smallest fraction of its round done, so
    the sizes' pieces alternate throughout the round. Time per particle-step of a size: its
    pieces' total wall time over all rounds; the median of its pieces is printed beside it."""
    import taichi as ti

    from taichi_shock.benchmarks.bench import WARMUP_STEPS, bench_engine
    from taichi_shock.engine.backend import init_taichi

    init_taichi(args.arch, args.precision, threads=args.threads)
    sizes = list(args.sizes)
    P = args.interleave
    steps = {n: -(-max(500, int(args.work / n)) // P) * P for n in sizes}  # _measure's
    engines, starts = {}, {}
    for n in sizes:
        e = bench_engine(bench_workload(n), args.precision)
        e.compute_forces()
        e.run(WARMUP_STEPS)  # run_bench's warmup: compiles, and the same start as its rounds
        ti.sync()
        engines[n] = e
        starts[n] = e.state.to_numpy(fields=("position", "velocity"))
    wall = {n: 0.0 for n in sizes}
    stolen = {n: [0, 0] for n in sizes}  # steal and total jiffies during the size's pieces
    kinetic = {n: [] for n in sizes}  # per round, at its end (m = 1)
    log = []  # every piece in order: its size, the size before it in its round, ...
    for k in range(args.repeat):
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
            steal = None
            if j0 and j1:
                stolen[n][0] += j1[1] - j0[1]
                stolen[n][1] += j1[2] - j0[2]
                if j1[2] > j0[2]:
                    steal = (j1[1] - j0[1]) / (j1[2] - j0[2])
            wall[n] += dt
            log.append({"particles": e.state.n, "round": k, "after": prev,
                        "ns_per_particle_step": dt / (e.state.n * P) * 1e9,
                        "rebuilds": e.rebuilds - b0, "steal_share": steal})
            prev = e.state.n
            done[n] += P
        for n, e in engines.items():  # outside the timing: the round's end state
            v = e.state.to_numpy(fields=("velocity",))["velocity"]
            kinetic[n].append(float(0.5 * np.sum(v * v)))
        if not args.json:
            print(f"  round {k + 1}: " + "  ".join(
                f"N {n}: {wall[n] / (engines[n].state.n * steps[n] * (k + 1)) * 1e9:.2f} ns"
                for n in sizes) + " (totals so far)", flush=True)
    rows = []
    for n in sizes:
        e = engines[n]
        ps = e.state.n * steps[n] * args.repeat
        mine = [q for q in log if q["particles"] == e.state.n]  # the size's pieces
        builds = [sum(q["rebuilds"] for q in mine if q["round"] == k)
                  for k in range(args.repeat)]
        rows.append({"particles": e.state.n, "steps": steps[n], "rounds": args.repeat,
                     "piece_steps": P, "wall_s": wall[n],
                     "ns_per_particle_step": wall[n] / ps * 1e9,
                     "median_piece_ns_per_particle_step": float(np.median(
                         [q["ns_per_particle_step"] for q in mine])),
                     "particle_steps_per_s": ps / wall[n], "rebuilds": sum(builds),
                     "rebuilds_per_round": builds, "end_kinetic_per_round": kinetic[n],
                     "bytes_per_particle": e.bytes_per_particle(),
                     "steal_jiffies": stolen[n][0], "jiffies": stolen[n][1],
                     # None when no clock tick (1/100 s) fell inside the size's pieces
                     "steal_share": stolen[n][0] / stolen[n][1] if stolen[n][1] else None})
    t = [r["ns_per_particle_step"] for r in rows]
    spread = max(t) / min(t) - 1.0
    if args.json:
        print(json.dumps({"rows": rows, "spread": spread, "pieces": log}))
        return 0
    for r in rows:
        steal = "" if r["steal_share"] is None else f"  steal {100 * r['steal_share']:.1f} %"
        print(f"N {r['particles']:>8}  steps {r['steps']:>5} x {r['rounds']} in pieces of {P}"
              f"  ns/particle-step {r['ns_per_particle_step']:7.2f} (median piece "
              f"{r['median_piece_ns_per_particle_step']:6.2f})  rebuilds {r['rebuilds']}"
              + steal, flush=True)
    print(f"max/min - 1 of time per particle-step (interleaved totals): {100 * spread:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
