"""Does 1e4's second thread pay off when a cache line moves fast between the two vCPUs,
and not when it moves slowly? (The host places the vCPUs on physical cores it may change:
two cores sharing an L3, or not.)

    python docs/experiments/s19_handoff_spells.py SECONDS [N] [STEPS]

One process, 2 threads: rounds of (a hand-off probe: ``s19_handoff_probe.handoff_ns``,
20,000 turns; run(STEPS) of the bench gas of N particles with two workers; the same with
one worker on the same pool), the order of the two pieces alternating, for SECONDS. The
rounds are then put in thirds by their hand-off time; prints each third's mean hand-off,
ns per particle-step with two workers and with one, and one / two (the second worker's
gain), and the rank correlation of hand-off time with the two-worker time. Defaults:
N = 10000, STEPS = 100.
"""

import sys
import time

import numpy as np
from s15_common import warm_engine, worker_piece
from s19_handoff_probe import handoff_ns

seconds = float(sys.argv[1])
n = int(sys.argv[2]) if len(sys.argv) > 2 else 10_000
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 100
e = warm_engine(n, 2)
full = e._pool_workers()


def piece(w: int) -> float:
    return worker_piece(e, steps, w)


handoff_ns(2000)  # compile
piece(full)
piece(1)
rows = []
t_end = time.perf_counter() + seconds
k = 0
while time.perf_counter() < t_end:
    h = handoff_ns(20_000)
    if k % 2 == 0:
        two, one = piece(full), piece(1)
    else:
        one, two = piece(1), piece(full)
    rows.append((h, two, one))
    k += 1
a = np.array(rows)
order = np.argsort(a[:, 0])
print(f"{len(a)} rounds, N = {n}, run({steps}) pieces; hand-off p10 / median / p90: "
      f"{np.percentile(a[:, 0], 10):.1f} / {np.median(a[:, 0]):.1f} / "
      f"{np.percentile(a[:, 0], 90):.1f} ns")
for label, idx in zip(("fast third", "middle third", "slow third"),
                      np.array_split(order, 3), strict=True):
    h, two, one = a[idx].mean(axis=0)
    print(f"{label:12s}: hand-off {h:6.1f} ns, two workers {two:6.2f}, one {one:6.2f} ns per "
          f"particle-step, one / two {one / two:.3f}")


def ranks(x):
    return np.argsort(np.argsort(x))


rho = np.corrcoef(ranks(a[:, 0]), ranks(a[:, 1]))[0, 1]
rho1 = np.corrcoef(ranks(a[:, 0]), ranks(a[:, 2]))[0, 1]
print(f"rank correlation of the hand-off with two workers' time {rho:.2f}, with one's {rho1:.2f}")
