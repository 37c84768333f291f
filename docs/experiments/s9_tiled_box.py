"""Session 9 probe: the bench workload's cube against a smaller block of it tiled k times
along x (same N, density and work per particle; velocities flipped in every other tile), so
that a particle's x-neighbours lie a few thousand slots away in memory instead of a whole
cross-section away. Alternating in one process, 2 threads, ns per particle-step of run().

    python docs/experiments/s9_tiled_box.py 100000 4,10 4
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=2)
import taichi as ti  # noqa: E402

from taichi_shock.bench import TIME_UNIT_S, VELOCITY_UNIT, bench_workload, table1_contact  # noqa: E402
from taichi_shock.dem import Box, DEMEngine  # noqa: E402
from taichi_shock.state import ParticleState  # noqa: E402

base = int(sys.argv[1])
ks = [int(k) for k in sys.argv[2].split(",")]
reps = int(sys.argv[3])


def engine(pos, vel, lengths, w):
    st = ParticleState(len(pos), dtype=ti.f64)
    st.add(pos, vel / VELOCITY_UNIT)
    box = Box((0.0, 0.0, 0.0), tuple(lengths), (True, True, True))
    return DEMEngine(st, table1_contact(w.restitution), box, dt=w.dt_s / TIME_UNIT_S,
                     skin=w.skin_d)


engs = {}
wb = bench_workload(base)
L = wb.box_d
engs[f"cube {base}"] = engine(wb.positions_d, wb.velocities_m_s, (L, L, L), wb)
for k in ks:
    w = bench_workload(base * k)
    engs[f"cube {base * k}"] = engine(w.positions_d, w.velocities_m_s, (w.box_d,) * 3, w)
    pos = np.concatenate([wb.positions_d + [i * L, 0, 0] for i in range(k)])
    vel = np.concatenate([wb.velocities_m_s * (1 if i % 2 == 0 else -1) for i in range(k)])
    engs[f"tiled {base}x{k}"] = engine(pos, vel, (k * L, L, L), wb)
for e in engs.values():
    e.compute_forces()
    e.run(30)
    ti.sync()
res = {k: [] for k in engs}
for r in range(reps):
    for name, e in engs.items():
        n = e.state.n
        steps = max(200, int(4e7 / n))
        t0 = time.perf_counter()
        e.run(steps)
        ti.sync()
        res[name].append((time.perf_counter() - t0) / (n * steps) * 1e9)
    print(r, {k: round(v[-1], 2) for k, v in res.items()}, flush=True)
for k, v in res.items():
    print(f"{k:>16}: best {min(v):.2f} median {np.median(v):.2f}")
