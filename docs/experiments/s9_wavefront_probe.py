"""Session 9 probe (timing only: no rebuild checks, the list goes stale): two fused passes
of the bench workload as work items (pass, run) of R runs of chunks, in three orders,
alternating in one process:

- ``dyn seq``: claimed from one counter, all of the first pass, then the second;
- ``dyn lagL``: claimed from one counter in wavefront order, the second pass's run r right
  after the first pass's run r + L (it waits until the first has finished runs r-1..r+1,
  which assumes runs of at least one x-layer: R = 64 at 1e6);
- ``static ...``: thread t does its own contiguous R / T runs, in either order.

    python docs/experiments/s9_wavefront_probe.py 1000000 64 16 2   # N, R, repeats, threads

(ns per particle and pass). Its one-thread result (the wavefront 9-11 % faster at 1e6)
led to the sweeps of two of DEMEngine._fused_steps_pool.
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

T = int(sys.argv[4])
init_taichi("cpu", "f64", threads=T)
import taichi as ti  # noqa: E402

from taichi_shock.bench import bench_engine, bench_workload  # noqa: E402

n = int(sys.argv[1])
R = int(sys.argv[2])
reps = int(sys.argv[3])
e = bench_engine(bench_workload(n))
e.compute_forces()
e.run(30)
ti.sync()
nl, st, itg, fo, h = e.nlist, e.state, e.integrator, e.forces, e.dt
PAD = 16
done = ti.field(ti.i32, R * PAD)
ctr = ti.field(ti.i32, PAD)
seq_p = ti.field(ti.i32, 2 * R)
seq_r = ti.field(ti.i32, 2 * R)
lagf = ti.field(ti.i32, ())


def seq(lag):
    s = []
    for r in range(R + lag):
        if r < R:
            s.append((0, r))
        if 1 <= r - lag < R:
            s.append((1, r - lag))
    s.append((1, 0))
    seq_p.from_numpy(np.array([a for a, b in s], np.int32))
    seq_r.from_numpy(np.array([b for a, b in s], np.int32))


@ti.func
def run_pass(par: ti.template(), r, run, nch):
    for c in range(r * run, ti.min((r + 1) * run, nch)):
        if ti.static(par == 0):
            itg.force_kick_drift_chunk(nl, fo, nl.csr, h, h, c, st.position, st.velocity,
                                       e._xb, e._vb, 0, 0)
        else:
            itg.force_kick_drift_chunk(nl, fo, nl.csr, h, h, c, e._xb, e._vb,
                                       st.position, st.velocity, 0, 0)


@ti.func
def wait_first(r):
    for k in ti.static(range(3)):
        rr = (r + k - 1 + R) % R
        while ti.atomic_add(done[rr * PAD], 0) == 0:
            pass


@ti.func
def reset():
    ti.loop_config(serialize=True)
    for _ in range(1):
        ctr[0] = 0
        for r in range(R):
            done[r * PAD] = 0


@ti.kernel
def wave_dyn(workers: ti.i32):
    reset()
    for _w in range(workers):
        nch = nl.nchunks[None]
        run = (nch + R - 1) // R
        q = ti.atomic_add(ctr[0], 1)
        while q < 2 * R:
            p = seq_p[q]
            r = seq_r[q]
            if p == 0:
                run_pass(0, r, run, nch)
                ti.atomic_add(done[r * PAD], 1)
            else:
                wait_first(r)
                run_pass(1, r, run, nch)
            q = ti.atomic_add(ctr[0], 1)


@ti.kernel
def wave_static(workers: ti.i32):
    reset()
    for _w in range(workers):
        nch = nl.nchunks[None]
        run = (nch + R - 1) // R
        lag = lagf[None]
        t = ti.atomic_add(ctr[0], 1)
        if t < T:
            a = t * R // T
            b = (t + 1) * R // T
            for k in range(b - a + lag):
                r = a + k
                if r < b:
                    run_pass(0, r, run, nch)
                    ti.atomic_add(done[r * PAD], 1)
                r2 = r - lag
                if r2 >= a + 1 and r2 < b:
                    wait_first(r2)
                    run_pass(1, r2, run, nch)
            wait_first(a)
            run_pass(1, a, run, nch)


W = 512 * T if T > 1 else 1
variants = {"dyn seq": ("d", R), "static seq": ("s", R), "dyn lag3": ("d", 3),
            "static lag3": ("s", 3)}


def prepare(v):
    """The variant's order (outside the timing: from_numpy costs ~0.1 ms)."""
    kind, lag = variants[v]
    if kind == "d":
        seq(lag)
    else:
        lagf[None] = min(lag, R)


def go(v):
    if variants[v][0] == "d":
        wave_dyn(W)
    else:
        wave_static(W)


for v in variants:
    prepare(v)
    go(v)
ti.sync()
res = {v: [] for v in variants}
for rep in range(reps):
    for v in variants:
        prepare(v)
        ti.sync()
        t0 = time.perf_counter()
        go(v)
        ti.sync()
        res[v].append((time.perf_counter() - t0) / (2 * st.n) * 1e9)
    print(rep, {k: round(x[-1], 2) for k, x in res.items()}, flush=True)
for k, x in res.items():
    print(f"{k:>12}: best {min(x):.2f} median {np.median(x):.2f} ns per particle-pass")
