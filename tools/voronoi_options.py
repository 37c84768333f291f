#!/usr/bin/env python3
"""Benchmark (not a test): Taichi Voronoi backends with different options, alternating in one
process on the same points, each checked against the host backend.

    python tools/voronoi_options.py "" "points_per_cell=1.0,first_radius=None" \
        [--config shock|uniform] [--repeat 4] [--cache /tmp/shock_final.npy]

Each positional argument is a set of ``TaichiVoronoi`` keyword arguments ("" = defaults).
Prints, per option set, the largest relative difference from Voro++, the first-pass
statuses, the mean per-cell diagnostics (points buffered, bisectors tested, clips, rings + 1)
and the best and all call times (full ``volumes`` calls, compiled first).
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import voronoi_bench as vb  # noqa: E402

from taichi_shock.engine.backend import init_taichi  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("options", nargs="+")
    ap.add_argument("--config", choices=("shock", "uniform"), default="shock")
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--cache", default=None, help="shock-like points (.npy), made if missing")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    if a.config == "uniform":
        p = vb.uniform(150_000)
    elif a.cache and Path(a.cache).exists():
        p = np.load(a.cache)
    else:
        p, _ = vb.shock_like()
        if a.cache:
            np.save(a.cache, p)
    init_taichi("cpu", "f64", threads=a.threads)
    from taichi_shock.domain.voronoi.host import HostVoronoi
    from taichi_shock.domain.voronoi.taichi_cells import TaichiVoronoi

    ref = HostVoronoi().volumes(p, vb.BOUNDS, vb.PERIODIC)
    kws = [eval(f"dict({o})") for o in a.options]  # noqa: S307 - a benchmark's own argv
    backs = [TaichiVoronoi(**kw) for kw in kws]
    for o, be in zip(a.options, backs, strict=True):
        v = be.volumes(p, vb.BOUNDS, vb.PERIODIC)
        print(f"[{o}]  max rel diff {np.max(np.abs(v - ref) / ref):.2e}  "
              f"{be.stats['first_pass_status']}  diag {be.last_diag.mean(axis=0).round(2)}")
    times = [[] for _ in backs]
    for _ in range(a.repeat):
        for k, be in enumerate(backs):
            t0 = time.perf_counter()
            be.volumes(p, vb.BOUNDS, vb.PERIODIC)
            times[k].append(time.perf_counter() - t0)
    for o, t in zip(a.options, times, strict=True):
        print(f"[{o}]  best {min(t):.3f} s  all {' '.join(f'{x:.3f}' for x in t)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
