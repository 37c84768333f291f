#!/usr/bin/env python3
"""Which part of a DEM pass pays for size? The force pass against a streams-only kernel.

    python tools/dem_pass_parts.py [--sizes 100000 1000000] [--threads 1] [--rounds 3]

For each size (the bench workload, list built once), ns per particle of:

- ``force``: ``ContactForces.compute`` (reads each particle's position and velocity, its
  list row, its neighbours' positions, and their velocities on contact; writes the force);
- ``gather``: the same streams plus every neighbour's position, summed, with no contact
  arithmetic;
- ``stream``: the same per-particle streams (position, velocity, row offsets, row entries
  read, force written) without any neighbour access.

Rounds alternate the sizes; best and all rounds are printed. A benchmark, not a test.
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.bench import bench_engine, bench_workload  # noqa: E402
from taichi_shock.engine.backend import init_taichi  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    init_taichi("cpu", "f64", threads=a.threads)
    import taichi as ti


    @ti.kernel
    def streams(n: ti.i32, x: ti.template(), v: ti.template(), rs: ti.template(),
                csr: ti.template(), f: ti.template(), gather: ti.template()):
        """The per-particle streams; with ``gather`` also every neighbour's position."""
        for i in range(n):
            acc = x[i] + v[i]
            for k in range(rs[i], rs[i + 1]):
                if ti.static(gather):
                    acc += x[csr[k]] * 1e-30
                else:
                    acc[0] += ti.cast(csr[k], ti.f64) * 1e-30
            f[i] = acc

    work = {n: bench_workload(n) for n in a.sizes}
    engines = {}
    for n, w in work.items():
        e = bench_engine(w)
        e.compute_forces()
        engines[n] = e
    ti.sync()
    res = {}
    for _ in range(a.rounds):
        for n, e in engines.items():
            st, nl = e.state, e.nlist
            m = st.n
            parts = {
                "force": lambda e=e, nl=nl, m=m: e.forces.compute(m, nl.n_active, nl.csr),
                "gather": lambda st=st, nl=nl, m=m: streams(m, st.position, st.velocity,
                                                            nl.row_start, nl.csr, st.force,
                                                            True),
                "stream": lambda st=st, nl=nl, m=m: streams(m, st.position, st.velocity,
                                                            nl.row_start, nl.csr, st.force,
                                                            False),
            }
            reps = max(3, int(3e7 / m))
            for name, fn in parts.items():
                fn()
                ti.sync()
                t = time.perf_counter()
                for _ in range(reps):
                    fn()
                ti.sync()
                res.setdefault((name, n), []).append((time.perf_counter() - t) / (reps * m) * 1e9)
    for (name, n), v in sorted(res.items()):
        print(f"{name:6s} N {n:>8}  best {min(v):6.2f} ns/particle  rounds "
              + " ".join(f"{x:.2f}" for x in v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
