"""Session 16 probe: what streaming alone costs at each size. A pass that reads one position /
velocity pair and writes the other (x' = x + dt v, v' = v; no neighbours, no list), the
pairs alternating as in run()'s passes, timed per element at 1e4, 1e5 and 1e6 elements,
sizes taking turns. Beside the bench's 1e6 / 1e5 ratio of ~1.2 in the median pieces: the
share of 1e6's excess that is the memory's.

    # threads, passes a timing, rounds:
    python docs/experiments/s16_stream_probe.py 2 20 10
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from taichi_shock.backend import init_taichi  # noqa: E402

threads, passes, rounds = (int(a) for a in sys.argv[1:4])
init_taichi("cpu", "f64", threads=threads)
import taichi as ti  # noqa: E402

sizes = [10_000, 100_000, 1_000_000]
fields = {n: [ti.Vector.field(3, ti.f64, n) for _ in range(4)] for n in sizes}


@ti.kernel
def stream(x_in: ti.template(), v_in: ti.template(), x_out: ti.template(),
           v_out: ti.template(), dt: ti.f64):
    for i in x_in:
        v = v_in[i]
        x_out[i] = x_in[i] + dt * v
        v_out[i] = v


def timing(n):
    x, v, xb, vb = fields[n]
    t0 = time.perf_counter()
    for p in range(passes):
        if p % 2 == 0:
            stream(x, v, xb, vb, 1e-3)
        else:
            stream(xb, vb, x, v, 1e-3)
    ti.sync()
    return (time.perf_counter() - t0) / (passes * n) * 1e9


for n in sizes:
    for f in fields[n]:
        f.from_numpy(np.random.default_rng(0).random((n, 3)))
    timing(n)
res = {n: [] for n in sizes}
for _ in range(rounds):
    for n in sizes:
        res[n].append(timing(n))
med = {n: float(np.median(v)) for n, v in res.items()}
for n in sizes:
    print(f"N {n:>8}: median {med[n]:.2f} ns an element-pass (best {min(res[n]):.2f}), "
          f"{96 / med[n]:.1f} GB/s at 96 B")
print(f"1e6 / 1e5: {med[1_000_000] / med[100_000]:.2f}, 1e4 / 1e5: "
      f"{med[10_000] / med[100_000]:.2f}")
