"""Session 18: where a list build's time goes. The bench gas after its warm-up, 20 builds
timed through the pooled kernels (the CPU default), then, in a second process, through the
plain kernels (``VerletList.POOLED_REBUILD = False``: one parallel task per loop) under
Taichi's kernel profiler, which times each task.

    python docs/experiments/s18_rebuild_profile.py 100000 pooled
    python docs/experiments/s18_rebuild_profile.py 100000 plain
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
import taichi as ti  # noqa: E402

from taichi_shock.bench import WARMUP_STEPS, bench_engine, bench_workload  # noqa: E402
from taichi_shock.neighbors import VerletList  # noqa: E402

n = int(sys.argv[1])
pooled = sys.argv[2] == "pooled"
ti.init(arch=ti.cpu, default_fp=ti.f64, cpu_max_num_threads=2, kernel_profiler=not pooled)
if not pooled:
    VerletList.POOLED_REBUILD = False
e = bench_engine(bench_workload(n))
e.compute_forces()
e.run(WARMUP_STEPS)
nl = e.nlist
for _ in range(3):  # compiled outside the timing
    nl.rebuild(nl.run_chunk)
ti.sync()
if not pooled:
    ti.profiler.clear_kernel_profiler_info()
K = 20
t0 = time.perf_counter()
for _ in range(K):
    nl.rebuild(nl.run_chunk)
ti.sync()
dt = (time.perf_counter() - t0) / K
print(f"{n} particles, {sys.argv[2]} kernels: {dt * 1e3:.3f} ms a build "
      f"({dt / n * 1e9:.1f} ns a particle)")
if not pooled:
    ti.profiler.print_kernel_profiler_info("count")
