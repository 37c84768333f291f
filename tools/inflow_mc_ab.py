#!/usr/bin/env python3
"""The inflow's Monte Carlo batches: NumPy checkerboard against the Taichi kernel, one run.

    python tools/inflow_mc_ab.py [--width 30] [--phi0 0.1] [--batch 5] [--sweeps 60]
                                 [--batches 8] [--repeat 2] [--json FILE]

Defaults are the full-size case 1 inflow (30 d x 30 d cross-section, phi0 = 0.1, 5 d
batches of ~860 particles, the scene default of 60 sweeps). Each backend streams the same
number of batches after an initial fill (compilation excluded), alternating, ``--repeat``
times; prints ms per batch and the ratio, plus the tuned step and a structure check (the
smallest pair distance of the generated material, which must be >= 1 d).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def stream(backend: str, width: float, phi0: float, batch: float, sweeps: int, batches: int,
           seed: int) -> dict:
    import numpy as np

    from taichi_shock.domain.boundaries import InflowInserter
    from taichi_shock.domain.hard_spheres import minimum_pair_distance

    ins = InflowInserter(x_in=-50.0, width=width, phi0=phi0, u0=1.0, batch_width=batch,
                         mc_sweeps=sweeps, rng=seed, mc_backend=backend)
    ins.initial_fill(-50.0 - 2 * batch, -50.0)
    b0, n0 = ins.batches, ins.generated
    out, dt, elapsed = [], 0.5, 0.0
    t = time.perf_counter()
    while ins.batches - b0 < batches:
        p, _ = ins.advance(dt)
        elapsed += dt
        if len(p):
            out.append(p - np.array([ins.u0 * elapsed, 0.0, 0.0]))  # material frame
    wall = time.perf_counter() - t
    pos = np.concatenate(out)
    return {"backend": backend, "batches": ins.batches - b0,
            "particles": ins.generated - n0, "ms_per_batch": wall / (ins.batches - b0) * 1e3,
            "us_per_particle": wall / (ins.generated - n0) * 1e6, "step": ins.mc_step,
            "min_pair_distance": minimum_pair_distance(pos, width)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=float, default=30.0)
    ap.add_argument("--phi0", type=float, default=0.1)
    ap.add_argument("--batch", type=float, default=5.0)
    ap.add_argument("--sweeps", type=int, default=60)
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)

    from taichi_shock.engine.backend import init_taichi

    init_taichi("cpu", "f64", threads=a.threads)
    stream("taichi", a.width, a.phi0, a.batch, 2, 1, 0)  # compile
    rows = []
    for r in range(a.repeat):
        for be in ("numpy", "taichi"):
            rows.append(stream(be, a.width, a.phi0, a.batch, a.sweeps, a.batches, 1 + r))
            print(json.dumps({k: round(v, 4) if isinstance(v, float) else v
                              for k, v in rows[-1].items()}))
    best = {be: min(x["ms_per_batch"] for x in rows if x["backend"] == be)
            for be in ("numpy", "taichi")}
    summary = {"numpy_ms_per_batch": best["numpy"], "taichi_ms_per_batch": best["taichi"],
               "numpy_over_taichi": best["numpy"] / best["taichi"], "runs": rows}
    print(f"best of {a.repeat}: numpy {best['numpy']:.1f} ms / batch, taichi "
          f"{best['taichi']:.1f} ms / batch: {summary['numpy_over_taichi']:.1f}x")
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
