"""Session 9 probe: the rebuild check's own cost (VerletList.check_body, 2000 times inside
one kernel, one thread) on the bench workload at N particles, the list cut into chunks of C.

    python docs/experiments/s9_check_merge.py 10000 9
    python docs/experiments/s9_check_merge.py 10000 32
    python docs/experiments/s9_check_merge.py 10000 9 old   # in a tree before 808834f

(``old``: the check before the chunk-bound sets, ``check_body()`` without an argument; on
that tree the rebuild takes no chunk length either, so C must be its default.)
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=1)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n = int(sys.argv[1])
chunk = int(sys.argv[2])
OLD = len(sys.argv) > 3 and sys.argv[3] == "old"
e = bench_engine(bench_workload(n))
if OLD:
    e.nlist.chunk = chunk  # read when the rebuild compiles
e.compute_forces()
if not OLD:
    e.nlist.rebuild(max(chunk, e.nlist.chunk))
nl = e.nlist


@ti.kernel
def many(reps: ti.i32):
    ti.loop_config(serialize=True)
    for _ in range(1):
        for _r in range(reps):
            nl.flag[None] = 0
            if ti.static(OLD):
                nl.check_body()
            else:
                nl.check_body(0, 0, 0)  # (0) in trees before session 13's stepped bounds


many(10)
best = 1e9
for _ in range(5):
    t0 = time.perf_counter()
    many(2000)
    ti.sync()
    best = min(best, (time.perf_counter() - t0) / 2000)
print(n, "chunks", nl.nchunks[None], "slabs", nl.nslab, f"check_body {best * 1e6:.2f} us")
