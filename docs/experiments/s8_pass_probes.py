"""Session 8 probe (timing only, wrong physics in some variants): what the minimum image
costs in the fused pass, on commit 03bc40b (before the image-free rows).

    python docs/experiments/s8_pass_probes.py 100000 1000 5
    python docs/experiments/s8_pass_probes.py 1000000 100 5

Engines of the bench workload, one per variant, each timing ``passes`` bare plain launches
of one fused pass (``DEMEngine._fused_steps(1)``
the list is never rebuilt), alternating:
ref (the code), floor (minimum image by floor instead of compare-and-select), small (the
displacement's build positions read from a 4,096-slot window that stays in cache), none
(no displacement at all), nomin (no image in the displacement since the build), noimg (no
image anywhere: forces across the periodic faces are lost)."""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
import numpy as np  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=None)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402
from taichi_shock.integrate import VelocityVerlet  # noqa: E402
from taichi_shock.neighbors import VerletList  # noqa: E402


def make_list_cls(mode):
    class L(VerletList):
        @ti.func
        def min_image(self, d):
            if ti.static(mode == "floor"):
                for a in ti.static(range(3)):
                    if ti.static(self.periodic[a]):
                        L_ = ti.static(self.length[a])
                        d[a] -= L_ * ti.floor(d[a] * ti.static(1.0 / L_) + 0.5)
            return d
    return L

class SmallRef(VelocityVerlet):
    @ti.func
    def _widen(self, nl: ti.template(), i, x, lo, hi, m2):
        d = nl.min_image(x - nl.x_ref[i & 4095])
        return ti.min(lo, d), ti.max(hi, d), ti.max(m2, d.dot(d))


class NoRef(VelocityVerlet):
    @ti.func
    def _widen(self, nl: ti.template(), i, x, lo, hi, m2):
        d = x * 1e-9
        return ti.min(lo, d), ti.max(hi, d), ti.max(m2, d.dot(d))


class NoMin(VelocityVerlet):
    @ti.func
    def _widen(self, nl: ti.template(), i, x, lo, hi, m2):
        d = x - nl.x_ref[i]
        return ti.min(lo, d), ti.max(hi, d), ti.max(m2, d.dot(d))

n, passes, reps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
w = bench_workload(n)
engs = {}
for name in ("ref", "floor", "small", "none", "nomin", "noimg"):
    e = bench_engine(w)
    if name in ("floor", "noimg"):
        e.nlist.__class__ = make_list_cls(name)
    if name in ("small", "none", "nomin"):
        cls = {"small": SmallRef, "none": NoRef, "nomin": NoMin}[name]
        e.integrator = cls(e.state, e.nlist.box)
    e.compute_forces()
    e.first_half()
    engs[name] = e
res = {k: [] for k in engs}
for r in range(reps):
    for k, e in engs.items():
        nl = e.nlist
        e._fused_steps(1, e.dt, e.dt, nl.csr)
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(passes):
            e._fused_steps(1, e.dt, e.dt, nl.csr)
        ti.sync()
        res[k].append((time.perf_counter() - t0) / passes / len(w.positions_d) * 1e9)
    print(r, {k: round(v[-1], 2) for k, v in res.items()}, flush=True)
print("best", {k: round(min(v), 2) for k, v in res.items()}, "median",
      {k: round(float(np.median(v)), 2) for k, v in res.items()})
