"""Session 12 A/B: the pooled kernel without barriers between sweeps (``s12_stream.patch``:
the next sweep starts while the last items of one are still running, each sweep's runs
rotated) against main's sweeps (each sweep's last worker checks both passes while the
others wait, then opens the next). The patch adds the new kernel beside the sweeps
(``DEMEngine.pool_stream`` picks it). One engine: checks that both give the same state bit for
bit, then alternates the two every PIECE steps (the same dynamics, so every piece of both
sees the same particles), summing each one's pooled launches' time (the rebuilds between
them left out) over blocks restarted from one state. Needs ``s12_stream.patch`` applied
(main keeps the sweeps); ``aa`` as a sixth argument times the sweeps against themselves.

    git apply docs/experiments/s12_stream.patch
    # N, piece (steps), blocks, threads, pieces per block [aa]:
    python docs/experiments/s12_stream_ab.py 10000 64 6 2 25
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from ab_engine import end_state, restart  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=int(sys.argv[4]))
from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n, piece, blocks, per_block = (int(sys.argv[i]) for i in (1, 2, 3, 5))
aa = len(sys.argv) > 6 and sys.argv[6] == "aa"  # the old kernel against itself
e = bench_engine(bench_workload(n))
names = ("sweeps", "stream")
use_stream = {"sweeps": False, "stream": not aa}
spent = {k: 0.0 for k in names}
now = ["sweeps"]


def timer(f):  # time the pooled launches alone: the rebuilds between them fall into
    # whichever piece the criterion fires in, and at 1e4 one costs ~12 % of a 64-step
    # piece, so with pieces timed whole their pattern aliased with the alternation (an
    # A/A run gave 1.07)
    def timed(*a):
        t0 = time.perf_counter()
        code = f(*a)  # returns a value: the launch has finished
        spent[now[0]] += time.perf_counter() - t0
        return code
    return timed


e._fused_steps_pool = timer(e._fused_steps_pool)
e._fused_steps_stream = timer(e._fused_steps_stream)


def use(k):
    now[0] = k
    e.pool_stream = use_stream[k]


e.compute_forces()
for k in names:
    use(k)
    e.run(20)
start = e.state.to_numpy()


ends = []
for k in names:
    restart(e, start)
    use(k)
    e.run(10 * piece)
    ends.append(end_state(e))
print("bit for bit:", all(np.array_equal(a, b) for a, b in zip(*ends, strict=True)),
      "(A/A: the sweeps against themselves)" if aa else "")
tot = {k: 0.0 for k in names}
ratios = []
for b in range(blocks):
    restart(e, start)
    for k in names:
        spent[k] = 0.0
    first = names if b % 2 == 0 else names[::-1]  # which one leads alternates by block
    for j in range(per_block):
        for k in (first if j % 2 == 0 else first[::-1]):
            use(k)
            e.run(piece)
    for k in names:
        tot[k] += spent[k]
    ratios.append(spent["stream"] / spent["sweeps"])
    ps = n * piece * per_block
    print(f"block {b}: sweeps {spent['sweeps'] / ps * 1e9:.2f} ns, stream "
          f"{spent['stream'] / ps * 1e9:.2f} ns, ratio {ratios[-1]:.3f}", flush=True)
ps = n * piece * per_block * blocks
print(f"N {n}: pooled launches' time per particle-step: sweeps {tot['sweeps'] / ps * 1e9:.2f}"
      f" ns, stream {tot['stream'] / ps * 1e9:.2f} ns, stream / sweeps "
      f"{tot['stream'] / tot['sweeps']:.3f}; block ratios median {np.median(ratios):.3f} "
      f"({min(ratios):.3f}-{max(ratios):.3f})")
