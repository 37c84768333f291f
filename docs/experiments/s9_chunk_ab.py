"""Session 9 A/B: run()'s chunk length (VerletList.run_chunk) at one size, engines with
different lengths alternating in one process from the same start; end states compared.

    python docs/experiments/s9_chunk_ab.py 10000 3000 8 2 9,32,64   # N steps repeats threads chunks
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=int(sys.argv[4]))
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n, steps, reps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
chunks = [int(c) for c in sys.argv[5].split(",")]
w = bench_workload(n)
engs = {}
for c in chunks:
    e = bench_engine(w)
    e.nlist.run_chunk = max(c, e.nlist.chunk)
    engs[c] = e
start = engs[chunks[0]].state.to_numpy()
rows = {c: [] for c in chunks}
for rep in range(reps):
    ends = {}
    for c, e in engs.items():
        e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
        e.invalidate()
        e.compute_forces()
        e.run(40 if rep == 0 else 5)
        ti.sync()
        t0 = time.perf_counter()
        e.run(steps)
        ti.sync()
        rows[c].append((time.perf_counter() - t0) / (e.state.n * steps) * 1e9)
        d = e.state.to_numpy()
        ends[c] = d["position"][np.argsort(d["pid"])]
    same = all(np.array_equal(ends[chunks[0]], v) for v in ends.values())
    print(rep, {c: round(rows[c][-1], 2) for c in chunks}, "equal" if same else "DIFFER",
          flush=True)
for c in chunks:
    print(f"chunk {c}: best {min(rows[c]):.2f} median {np.median(rows[c]):.2f} "
          f"nchunks {engs[c].nlist.nchunks[None]}")
