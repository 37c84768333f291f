"""What one cache line passed between the two threads of the pooled kernel's pool costs.

    python docs/experiments/s19_handoff_probe.py [ROUNDS] [K]

In one pooled launch (2 threads, :mod:`taichi_shock.pool`'s workers) the two workers:

- ``pingpong``: take turns on one counter (worker w waits until it is even / odd, then
  adds 1): each turn moves the line from one core to the other; the time of a turn is one
  hand-off (a claim the other thread made last costs about that);
- ``contended``: both add 1 to one counter K times as fast as they can (the claims of the
  pooled kernel's work items, back to back), once both have arrived;
- ``private``: the same, each on its own counter and cache line.

A worker that sees no progress for ~1e8 polls gives up (the two workers must run on two
threads at once; the kernel reports it). Defaults: ROUNDS = 5, K = 200000. Prints ns per
turn / per add.
"""

import statistics
import sys
import time


def kernels():
    """The probe's kernels and counters on the live runtime (two CPU threads):
    ``(pingpong, adds, counters, stuck)``."""
    import taichi as ti

    from taichi_shock.pool import PAD, is_worker

    c = ti.field(ti.i32, 4 * PAD)
    stuck = ti.field(ti.i32, ())

    @ti.func
    def wait_for(k, target):
        """Spin until ``c[k]`` reaches ``target``, or give up after ~1e8 polls (flagged)."""
        polls = 0
        while ti.atomic_add(c[k], 0) < target and polls < 100_000_000:
            polls += 1
        if polls >= 100_000_000:
            stuck[None] = 1

    @ti.kernel
    def pingpong(k: ti.i32, workers: ti.i32):
        for w in range(workers):
            if is_worker(w):
                me = w // 512
                for i in range(k):
                    wait_for(0, 2 * i + me)
                    ti.atomic_add(c[0], 1)

    @ti.kernel
    def adds(k: ti.i32, workers: ti.i32, private: ti.i32):
        for w in range(workers):
            if is_worker(w):
                slot = 0
                if private != 0:
                    slot = (w // 512 + 1) * PAD
                ti.atomic_add(c[3 * PAD], 1)  # start together
                wait_for(3 * PAD, 2)
                for _i in range(k):
                    ti.atomic_add(c[slot], 1)

    return pingpong, adds, c, stuck


def handoff_ns(k: int) -> float:
    """ns per turn of ``pingpong`` over k turns each (kernels compiled on first use)."""
    global _kernels
    import taichi as ti

    from taichi_shock.pool import pool_workers

    if _kernels is None:
        _kernels = kernels()
    pingpong, _, c, stuck = _kernels
    c.fill(0)
    stuck[None] = 0
    ti.sync()
    t0 = time.perf_counter()
    pingpong(k, pool_workers())
    ti.sync()
    dt = time.perf_counter() - t0
    assert stuck[None] == 0, "the workers did not run at once"
    return dt / (2 * k) * 1e9


_kernels = None


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    k = int(sys.argv[2]) if len(sys.argv) > 2 else 200_000
    from taichi_shock.backend import init_taichi

    init_taichi("cpu", "f64", threads=2)
    import taichi as ti

    from taichi_shock.pool import pool_workers

    workers = pool_workers()
    assert workers == 1024, "two threads expected"
    _, adds, c, stuck = kernels()
    res = {"pingpong": [], "contended": [], "private": []}
    for r in range(rounds):
        for name in res:
            if name == "pingpong":
                res[name].append(handoff_ns(k))
                continue
            c.fill(0)
            stuck[None] = 0
            ti.sync()
            t0 = time.perf_counter()
            adds(k, workers, int(name == "private"))
            ti.sync()
            dt = time.perf_counter() - t0
            assert stuck[None] == 0, "the workers did not run at once"
            res[name].append(dt / k * 1e9)  # both add k times at once: one add each
        print(f"round {r}: " + ", ".join(f"{n} {v[-1]:.1f} ns" for n, v in res.items()),
              flush=True)
    for name, v in res.items():
        print(f"{name}: median {statistics.median(v):.1f} ns (min {min(v):.1f})")


if __name__ == "__main__":
    main()
