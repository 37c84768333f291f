#!/usr/bin/env python3
"""What each DEM throughput idea buys: the bench workload with one idea switched off at a
time, all in one process (so the machine load is shared alike).

    python tools/dem_ablation.py [--particles 50000] [--steps 1000] [--threads T]

Variants: ``all`` (default engine, ``run``), ``substeps=1`` (one kernel launch per step),
``step()`` (three launches per step, kicks not fused: the Simulation's call pattern).
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.bench import TIME_UNIT_S, bench_workload, table1_contact  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=50_000)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args(argv)
    from taichi_shock.engine.backend import init_taichi

    init_taichi(args.arch, "f64", threads=args.threads)
    import numpy as np
    import taichi as ti

    from taichi_shock.engine.dem import DEMEngine
    from taichi_shock.engine.geometry import Box
    from taichi_shock.engine.state import ParticleState

    w = bench_workload(args.particles)
    n = len(w.positions_d)
    variants = [("all", {}, "run", None), ("substeps=1", {}, "run1", None),
                ("step() (3 launches/step)", {}, "step", None)]
    print(f"{n} particles, {args.steps} steps x {args.repeat} rounds (variants interleaved, "
          f"median), threads {args.threads or 'all'}")
    engines = []
    for name, kw, mode, order in variants:
        x, v = w.positions_d, w.velocities_m_s
        if order is not None:
            x, v = x[order], v[order]
        state = ParticleState(n)
        state.add(x, v)
        eng = DEMEngine(state, table1_contact(w.restitution), Box.periodic_cube(w.box_d),
                        dt=w.dt_s / TIME_UNIT_S, skin=w.skin_d, **kw)
        if mode == "run1":
            eng.SUBSTEPS = 1
        eng.compute_forces()
        _advance(eng, mode, 20)  # compile
        engines.append((name, eng, mode))
    times = {name: [] for name, _, _ in engines}
    for _ in range(args.repeat):
        for name, eng, mode in engines:
            ti.sync()
            t0 = time.perf_counter()
            _advance(eng, mode, args.steps)
            ti.sync()
            times[name].append((time.perf_counter() - t0) / (n * args.steps) * 1e9)
    base = float(np.median(times["all"]))
    for name, _, _ in engines:
        ns = float(np.median(times[name]))
        print(f"  {name:<28} {ns:8.2f} ns/particle-step   x{ns / base:5.2f} of 'all'")
    return 0


def _advance(eng, mode: str, steps: int) -> None:
    if mode == "step":
        for _ in range(steps):
            eng.step()
    else:
        eng.run(steps)


if __name__ == "__main__":
    sys.exit(main())
