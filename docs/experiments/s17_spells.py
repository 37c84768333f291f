"""Session 17: how the VM's slow spells weigh on each size with two workers and with one
(the pooled kernel's ``workers`` argument, on the same 2-thread pool). The modes take turns
in pieces of run() (order rotated every round) for ``seconds``; each round is then classed
by its 1e5 piece with two workers (the VM's speed at that moment), and the ns per
particle-step of each mode is printed for the fast and the slow half of the rounds. The
results are the same bit for bit with one worker or two; only the time differs.

    # seconds, then steps a piece for each size (0 leaves the size out):
    python docs/experiments/s17_spells.py 300 100 20 10      # 1e4, 1e5, 1e6
"""
import sys
import time

import numpy as np
from s15_common import warm_engine, worker_piece

seconds = float(sys.argv[1])
steps = dict(zip((10_000, 100_000, 1_000_000), (int(a) for a in sys.argv[2:5]), strict=False))
engines = {n: warm_engine(n, 2) for n, p in steps.items() if p > 0}
full = engines[100_000]._pool_workers()


piece = worker_piece


modes = {}
for n, e in engines.items():
    tag = f"1e{len(str(n)) - 1}"
    modes[f"{tag} two"] = (e, steps[n], full)
    modes[f"{tag} one"] = (e, steps[n], 1)
for e, p, w in modes.values():  # untimed: every mode once
    piece(e, p, w)
rounds = []
t_end = time.perf_counter() + seconds
k = 0
while time.perf_counter() < t_end:
    names = list(modes)
    names = names[k % len(names):] + names[:k % len(names)]
    rounds.append({n: piece(*modes[n]) for n in names})
    k += 1
speed = np.array([r["1e5 two"] for r in rounds])
cut = np.median(speed)
print(f"{len(rounds)} rounds; 1e5 pieces median {cut:.2f} ns (p10 {np.percentile(speed, 10):.2f},"
      f" p90 {np.percentile(speed, 90):.2f})")
for label, sel in (("fast half", speed <= cut), ("slow half", speed > cut), ("all", speed > 0)):
    m = {n: np.mean([r[n] for r, s in zip(rounds, sel, strict=True) if s]) for n in modes}
    print(f"{label:9s}: " + "  ".join(f"{n} {v:6.2f}" for n, v in m.items())
          + "   one / two: " + "  ".join(
              f"{n[:3]} {m[n[:3] + ' one'] / m[n]:.3f}" for n in modes if n.endswith("two")))
