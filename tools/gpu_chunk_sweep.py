#!/usr/bin/env python3
"""DEM throughput of the bench workload against the GPU's chunk length (benchmark, not a
test): ``VerletList.GPU_CHUNK`` slots per chunk, one GPU thread per chunk (by default the
length follows the capacity, :func:`taichi_shock.engine.verlet.gpu_chunk`; the sweep fixes
it to each value in turn, and the row of the default rule is marked).

    python tools/gpu_chunk_sweep.py --particles 1000000 --steps 500 --chunks 4 8 16 32 \\
        [--arch cuda] [--json]

Every chunk length runs the same start for the same steps, so the end states agree bit for
bit when the list is rebuilt at the same steps (the chunks only group the displacement
bounds; in f64 the stepped bounds of a chunk exceed the measured ones by ~1e-12 relative, so
two lengths may rebuild a pass apart, and then the states differ by rounding): the script
checks that, prints one row per length, and exits 1 when two runs with the same number of
builds end in different states. On the CPU the chunk length of ``run()``
is at least 64 whatever ``GPU_CHUNK`` says, so there the rows differ only by noise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")  # --json: stdout is the object

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--chunks", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--arch", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--json", action="store_true", help="one JSON object")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.particles < 21 or min(a.chunks) < 1:
        ap.error("need --steps >= 1, --particles >= 21, --chunks >= 1")

    import numpy as np
    import taichi as ti

    from taichi_shock.benchmarks.bench import WARMUP_STEPS, bench_engine, bench_workload
    from taichi_shock.engine.backend import init_taichi
    from taichi_shock.engine.verlet import VerletList, gpu_chunk

    arch = init_taichi(a.arch, "f64")
    workload = bench_workload(a.particles)
    rule = gpu_chunk(int(workload.positions_d.shape[0]))  # bench_engine: capacity = n
    rows, first = [], None
    default = VerletList.GPU_CHUNK
    try:
        for chunk in a.chunks:
            VerletList.GPU_CHUNK = chunk
            eng = bench_engine(workload)
            eng.compute_forces()
            eng.run(WARMUP_STEPS)
            ti.sync()
            t0 = time.perf_counter()
            eng.run(a.steps)
            ti.sync()
            wall = time.perf_counter() - t0
            d = eng.state.to_numpy()
            end = d["position"][np.argsort(d["pid"])]
            if first is None:
                first, first_builds = end, eng.rebuilds
            same = bool(np.array_equal(end, first))
            rows.append({"chunk": chunk, "slots_per_chunk": eng.nlist.chunk,
                         "particle_steps_per_s": eng.state.n * a.steps / wall,
                         "wall_s": wall, "rebuilds": eng.rebuilds,
                         "end_state_equals_first": same,
                         "builds_equal_first": eng.rebuilds == first_builds,
                         "default_rule": chunk == rule})
    finally:
        VerletList.GPU_CHUNK = default
    out = {"arch": arch, "particles": int(workload.positions_d.shape[0]), "steps": a.steps,
           "rows": rows}
    if a.json:
        print(json.dumps(out))
    else:
        print(f"{out['particles']} particles, {a.steps} steps, arch {arch}")
        for r in rows:
            print(f"  chunk {r['chunk']:4d} ({r['slots_per_chunk']} slots): "
                  f"{r['particle_steps_per_s']:.4g} particle-steps/s, {r['rebuilds']} builds, "
                  f"end state {'equal' if r['end_state_equals_first'] else 'DIFFERENT'}"
                  f"{'' if r['builds_equal_first'] else ' (another build count: rounding)'}"
                  f"{' (the default rule)' if r['default_rule'] else ''}")
    return 0 if all(r["end_state_equals_first"] or not r["builds_equal_first"]
                    for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
