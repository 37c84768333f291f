"""Session 16: how often this VM takes a vCPU away. One spinning process per vCPU, pinned,
reads the clock in a tight loop and records every gap over a threshold (the time it did not
run: the hypervisor's steal, interrupts, other tasks). Two threads in step at 1e4 particles
stall together whenever either is away, so the union of the gaps is what they lose.

    # seconds, threshold in microseconds:
    python docs/experiments/s16_gaps.py 20 50
"""
import multiprocessing as mp
import os
import sys
import time

import numpy as np


def spin(cpu, seconds, thr, q):
    os.sched_setaffinity(0, {cpu})
    gaps = []
    t = time.perf_counter()
    end = t + seconds
    while t < end:
        u = time.perf_counter()
        if u - t > thr:
            gaps.append((t, u - t))
        t = u
    q.put((cpu, gaps))


if __name__ == "__main__":
    seconds, thr_us = float(sys.argv[1]), float(sys.argv[2])
    q = mp.Queue()
    cpus = sorted(os.sched_getaffinity(0))
    ps = [mp.Process(target=spin, args=(c, seconds, thr_us * 1e-6, q)) for c in cpus]
    for p in ps:
        p.start()
    res = dict(q.get() for _ in ps)
    for p in ps:
        p.join()
    iv = []
    for c in cpus:
        g = np.array([d for _, d in res[c]]) * 1e3
        iv += [(t, t + d) for t, d in res[c]]
        edges = [0.05, 0.1, 0.5, 1, 5, 1e9]
        hist = np.histogram(g, bins=edges)[0] if len(g) else [0] * 5
        print(f"cpu {c}: {len(g)} gaps > {thr_us:g} us, {g.sum():.1f} ms "
              f"({100 * g.sum() / 1e3 / seconds:.2f} % of the time), longest "
              f"{g.max() if len(g) else 0:.2f} ms; by length (ms) "
              + ", ".join(f"{a:g}-{b:g}: {h}"
                          for a, b, h in zip(edges[:-1], edges[1:], hist, strict=True)))
    iv.sort()
    union, cur = 0.0, None
    for a, b in iv:
        if cur is None or a > cur[1]:
            if cur:
                union += cur[1] - cur[0]
            cur = [a, b]
        else:
            cur[1] = max(cur[1], b)
    if cur:
        union += cur[1] - cur[0]
    print(f"either vCPU away: {union * 1e3:.1f} ms ({100 * union / seconds:.2f} % of the time)")
