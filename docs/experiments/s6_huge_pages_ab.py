"""Experiment (session 6, not kept): the bench workload with its Taichi memory collapsed into
2 MiB transparent huge pages (madvise MADV_HUGEPAGE + MADV_COLLAPSE, Linux >= 6.1) or not.

    python docs/experiments/s6_huge_pages_ab.py {thp,plain} N STEPS

Prints the process's AnonHugePages and three timed runs of STEPS steps (ns per
particle-step). Alternate the two modes in separate processes to compare.
"""
import ctypes
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from taichi_shock.backend import init_taichi
init_taichi("cpu", "f64")
import taichi as ti
libc = ctypes.CDLL(None, use_errno=True)
libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
def collapse():
    res = []
    for line in open("/proc/self/maps"):
        p = line.split()
        a, b = (int(x, 16) for x in p[0].split("-"))
        if len(p) < 6 and p[1].startswith("rw") and b - a >= (64 << 20):
            a2 = (a + (2 << 20) - 1) & ~((2 << 20) - 1); b2 = b & ~((2 << 20) - 1)
            r1 = libc.madvise(a2, b2 - a2, 14)
            t = time.perf_counter()
            r2 = libc.madvise(a2, b2 - a2, 25)
            res.append(((b2 - a2) >> 20, r1, r2, ctypes.get_errno(), round(time.perf_counter() - t, 2)))
    return res
mode = sys.argv[1]
from taichi_shock.bench import bench_workload, table1_contact, VELOCITY_UNIT, TIME_UNIT_S
from taichi_shock.dem import Box, DEMEngine
from taichi_shock.state import ParticleState
n = int(sys.argv[2]); steps = int(sys.argv[3])
w = bench_workload(n)
st = ParticleState(len(w.positions_d)); st.add(w.positions_d, w.velocities_m_s / VELOCITY_UNIT)
e = DEMEngine(st, table1_contact(w.restitution), Box.periodic_cube(w.box_d), dt=w.dt_s / TIME_UNIT_S, skin=w.skin_d)
e.compute_forces(); e.run(20); ti.sync()
if mode == "thp":
    print(collapse())
hp = [l.strip() for l in open("/proc/self/smaps_rollup") if l.startswith(("Rss", "AnonHuge"))]
out = []
for r in range(3):
    t0 = time.perf_counter(); e.run(steps); ti.sync()
    out.append((time.perf_counter() - t0) / (len(w.positions_d) * steps) * 1e9)
print(mode, n, hp, " ".join("%.2f" % x for x in out), flush=True)
