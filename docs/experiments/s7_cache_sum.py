#!/usr/bin/env python3
"""Session 7: the cache one thread sees. Sums a float64 array of each size over and over
and prints GB/s; the rate falls where the array stops fitting in the cache this thread gets.

    python docs/experiments/s7_cache_sum.py
"""
import time

import numpy as np

for mb in [0.5, 1, 2, 4, 8, 12, 16, 24, 32, 48, 64, 128, 256]:
    n = int(mb * 2**20 / 8)
    a = np.ones(n)
    reps = max(3, int(2e9 / (n * 8)))
    a.sum()
    t = time.perf_counter()
    for _ in range(reps):
        a.sum()
    dt = time.perf_counter() - t
    print(f"{mb:6.1f} MB  {reps * n * 8 / dt / 1e9:6.1f} GB/s")
