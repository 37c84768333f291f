#!/usr/bin/env python3
"""Time the neighbour-list build alone (benchmark, not a test): the rows kernel
``VerletList._build`` on a run's checkpoint, or on the bench workload.

    python tools/list_build_bench.py runs/full6/case1_full_e0.7 [--checkpoint STEP]
                                     [--threads T] [--repeat 7]
    python tools/list_build_bench.py --bench 100000 [--threads T] [--repeat 7]
    python tools/list_build_bench.py RUN_DIR --ab [--threads T] [--repeat 9]

With a run directory, its scene and checkpoint are loaded as ``tools/full_profile.py`` does
(a shock run's dense bed: ~9 list neighbours per particle, skin 0.3 d), a few steps are run,
then the build is timed ``--repeat`` times on the same sorted state. With ``--bench N`` the
bench workload of N particles is used (the dilute gas, skin 0.1 d). Prints the best and the
median, in ms and in ns per particle, and the mean list length.

``--ab`` times the build against a second list on the same state that takes the minimum
image per candidate (``VerletList.IMAGE_SHIFT = False``), alternating in one process, after
checking that both build the same rows.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _engine(a):
    if a.bench:
        from taichi_shock.benchmarks.bench import bench_engine, bench_workload
        from taichi_shock.engine.backend import init_taichi

        init_taichi("cpu", "f64", threads=a.threads)
        eng = bench_engine(bench_workload(a.bench))
        eng.compute_forces()
        eng.run(3)
        return eng, eng.state
    from full_profile import simulation_at

    sim, _ = simulation_at(a.run_dir, a.checkpoint, arch="cpu", threads=a.threads)
    sim.run(3)
    return sim.dem, sim.state


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, nargs="?")
    ap.add_argument("--checkpoint", type=int, default=None)
    ap.add_argument("--bench", type=int, default=0, metavar="N",
                    help="the bench workload of N particles instead of a run")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--ab", action="store_true",
                    help="against the per-candidate minimum image, alternating")
    a = ap.parse_args(argv)
    if not a.bench and a.run_dir is None:
        ap.error("give a run directory or --bench N")
    import taichi as ti

    eng, state = _engine(a)
    lists = {"build": eng.nlist}
    if a.ab:
        import numpy as np

        from taichi_shock.engine.neighbors import VerletList

        nl = eng.nlist
        ref = VerletList(state, nl.box, cutoff=nl.cutoff, skin=nl.skin, max_neighbors=nl.K,
                         slab_cells=nl.slab_cells)
        ref.IMAGE_SHIFT = False
        nl.rebuild()
        ref.rebuild()  # the state is sorted already: the same slots, the same cells
        K, n = nl.K, state.n
        rows = [L.nbr.to_numpy().reshape(-1, K + 1)[:n] for L in (nl, ref)]
        counts = [L.nbr_count.to_numpy()[:n] for L in (nl, ref)]
        mask = np.arange(K + 1)[None, :] < counts[0][:, None]
        same = ref.K == K and np.array_equal(counts[0], counts[1]) \
            and np.array_equal(rows[0][mask], rows[1][mask])
        print(f"same rows as the per-candidate minimum image: {same}")
        lists = {"image shift": nl, "per-candidate image": ref}
    n = state.n
    for nl in lists.values():
        nl._build(n, nl.n_active, nl.nbr, nl.K)  # compiles
    ti.sync()
    ts = {k: [] for k in lists}
    for _ in range(a.repeat):
        for k, nl in lists.items():
            t0 = time.perf_counter()
            nl._build(n, nl.n_active, nl.nbr, nl.K)
            ti.sync()
            ts[k].append(time.perf_counter() - t0)
    mean = float(eng.nlist.nbr_count.to_numpy()[:n].mean())
    for k, v in ts.items():
        v.sort()
        print(f"{k}: N {n}  list neighbours {mean:.2f}  best {v[0] * 1e3:.2f} ms "
              f"({v[0] / n * 1e9:.0f} ns/particle)  median {v[len(v) // 2] * 1e3:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
