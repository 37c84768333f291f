"""Session 10 probe (timing only: no rebuild checks, the list goes stale): K fused passes of
the bench workload as one wavefront of work items (pass j, run r) over R runs of chunks,
for several depths K, alternating in one process. Two buffer pairs as in run(): pass j
reads pair j % 2 and writes the other.

Pass j may run run r once pass j - 1 has finished every run r's rows read (the list's
``row_reach``, cyclic over a periodic x): then its inputs are written and nobody still
reads the slots it overwrites. Items are claimed from one counter in an order where every
item's dependencies come first (wavefront order, pass j's run r after pass j - 1's run
r + lag; items whose dependencies come later are deferred): no deadlock.

    python docs/experiments/s10_depth_probe.py 1000000 256 8 2 1,2,4,8   # N, R, reps, T, Ks

``K+`` keeps pass 0's input: pass 0 reads pair 0 and writes pair 1, later passes alternate
between pairs 1 and 2 (a third pair), the price of a rollback when a check fires inside a
wavefront of K > 2. (ns per particle and pass). The question: do deeper wavefronts than
session 9's sweeps of two keep more of 1e6's data in the cache from one pass to the next?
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
variants = sys.argv[5].split(",")  # K (two pairs) or K+ (three pairs, pass 0's input kept)
depths = [int(k.rstrip("+")) for k in variants]
KMAX = max(depths)
e = bench_engine(bench_workload(n))
e.compute_forces()
e.run(30)
ti.sync()
nl, st, itg, fo, h = e.nlist, e.state, e.integrator, e.forces, e.dt
PAD = 16
done = ti.field(ti.i32, R * PAD)
ctr = ti.field(ti.i32, PAD)
item_p = ti.field(ti.i32, KMAX * R)
item_r = ti.field(ti.i32, KMAX * R)
reach = ti.field(ti.i32, (R, 2))
bounds = ti.field(ti.i32, R + 1)


@ti.kernel
def plan_reach(nch: ti.i32):
    for r in range(R):
        a = nl.chunk_start[r * nch // R]
        b = nl.chunk_start[(r + 1) * nch // R]
        bounds[r] = a
        lo, hi = nl.row_reach(a, b)
        reach[r, 0] = lo
        reach[r, 1] = hi
    bounds[R] = nl.chunk_start[nch]


nch = int(nl.nchunks[None])
plan_reach(nch)
rb = reach.to_numpy()
starts = bounds.to_numpy()
na = starts[-1]


def deps_of(r):
    lo, hi = rb[r]
    if hi - lo >= na:
        return list(range(R))
    out = set()
    for q in range(R):  # runs whose slots meet [lo, hi) (cyclic)
        a, b = starts[q], starts[q + 1]
        for off in (-na, 0, na):
            if a + off < hi and b + off > lo:
                out.add(q)
    return sorted(out)


DEPS = [deps_of(r) for r in range(R)]
dep_lo = ti.field(ti.i32, R)
dep_n = ti.field(ti.i32, R)
dep_idx = ti.field(ti.i32, (R, R))
di = np.zeros((R, R), np.int32)
for r, d in enumerate(DEPS):
    di[r, :len(d)] = d
dep_idx.from_numpy(di)
dep_n.from_numpy(np.array([len(d) for d in DEPS], np.int32))
lag = max(max((d - r) % R if (d - r) % R < R // 2 else 0 for d in ds) for r, ds in enumerate(DEPS))
print(f"N {st.n}  R {R}  runs of ~{st.n // R} particles  deps per run "
      f"{np.mean([len(d) for d in DEPS]):.1f}  forward reach {lag} runs", flush=True)


def order(K, L):
    """Items (j, r) in wavefront order by key r + j * L, each placed after its deps."""
    keyed = sorted((r + j * L, j, r) for j in range(K) for r in range(R))
    placed = np.zeros((K, R), bool)
    seq, waiting = [], []

    def ready(j, r):
        return j == 0 or all(placed[j - 1, d] for d in DEPS[r])

    for _, j, r in keyed:
        waiting.append((j, r))
        progress = True
        while progress:
            progress = False
            for it in list(waiting):
                if ready(*it):
                    seq.append(it)
                    placed[it] = True
                    waiting.remove(it)
                    progress = True
    assert not waiting and len(seq) == K * R
    return seq


xc = ti.Vector.field(3, ti.f64, st.capacity)
vc = ti.Vector.field(3, ti.f64, st.capacity)
PAIRS = [(st.position, st.velocity), (e._xb, e._vb), (xc, vc)]
three = ti.field(ti.i32, ())  # 1: pass 0 reads pair 0 and writes 1, then 1 -> 2, 2 -> 1, ...


@ti.func
def run_pass(j, r):
    src = j % 2
    if three[None] == 1:
        src = 0 if j == 0 else 2 - j % 2
    dst = 1 - src if three[None] == 0 else (1 if src != 1 else 2)
    for c in range(r * nch // R, (r + 1) * nch // R):
        for a in ti.static(range(3)):
            for b in ti.static(range(3)):
                if ti.static(a != b):
                    if src == a and dst == b:
                        itg.force_kick_drift_chunk(nl, fo, nl.csr, h, h, c, PAIRS[a][0],
                                                   PAIRS[a][1], PAIRS[b][0], PAIRS[b][1], 0,
                                                   0)


@ti.kernel
def wave(workers: ti.i32, nitems: ti.i32):
    ti.loop_config(serialize=True)
    for _ in range(1):
        ctr[0] = 0
        for r in range(R):
            done[r * PAD] = 0
    for _w in range(workers):
        q = ti.atomic_add(ctr[0], 1)
        while q < nitems:
            j = item_p[q]
            r = item_r[q]
            if j > 0:
                for k in range(dep_n[r]):
                    d = dep_idx[r, k]
                    while ti.atomic_add(done[d * PAD], 0) < j:
                        pass
            run_pass(j, r)
            ti.atomic_add(done[r * PAD], 1)
            q = ti.atomic_add(ctr[0], 1)


W = 512 * T if T > 1 else 1
L = lag + 1
orders = {K: order(K, L) for K in set(depths)}
# per depth: KMAX passes as KMAX // K wavefronts of K (the same work for every depth)
for K in depths:
    assert KMAX % K == 0


def go(v):
    K = int(v.rstrip("+"))
    three[None] = 1 if v.endswith("+") else 0
    s = orders[K]
    item_p.from_numpy(np.array([a for a, b in s] + [0] * (KMAX - K) * R, np.int32))
    item_r.from_numpy(np.array([b for a, b in s] + [0] * (KMAX - K) * R, np.int32))
    ti.sync()
    t0 = time.perf_counter()
    for _ in range(KMAX // K):
        wave(W, K * R)
    ti.sync()
    return time.perf_counter() - t0


for v in variants:
    go(v)
res = {v: [] for v in variants}
for rep in range(reps):
    for v in variants:
        res[v].append(go(v) / (KMAX * st.n) * 1e9)
    print(rep, {k: round(x[-1], 2) for k, x in res.items()}, flush=True)
for k, x in res.items():
    print(f"K {k:>3}: best {min(x):.2f} median {np.median(x):.2f} ns per particle-pass")
