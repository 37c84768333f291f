"""Shared by the session-15 experiments: the bench gas's engine after its warm-up, and the
A/B of run() in pieces with modes taking turns on one engine."""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
import taichi as ti  # noqa: E402

from taichi_shock.backend import init_taichi  # noqa: E402
from taichi_shock.bench import WARMUP_STEPS, bench_engine, bench_workload  # noqa: E402


def warm_engine(n: int, threads: int):
    """Taichi on the CPU in f64, the bench gas of ``n`` particles after run_bench's warm-up."""
    init_taichi("cpu", "f64", threads=threads)
    e = bench_engine(bench_workload(n))
    e.compute_forces()
    e.run(WARMUP_STEPS)
    ti.sync()
    return e


def pool_launch(e, m: int, start: int = 0, finish: int = 0) -> int:
    """One launch of run()'s pooled kernel with run()'s own settings: ``m`` passes, with
    run()'s first half-step (``start``) and its end (``finish``) or without; returns its
    code (:meth:`DEMEngine.run`)."""
    nl = e.nlist
    return e._fused_steps_pool(m, e.dt, e.dt, nl.csr, e._pool_workers(), e.pool_follow,
                               e.pool_run_min, int(e.stepped_bounds),
                               int(e.skip_still_velocities), e.state.n, start, finish,
                               0.5 * e.dt)


def worker_piece(e, steps: int, workers: int) -> float:
    """ns per particle-step of run(steps) with the pooled kernel given ``workers`` loop
    iterations (one worker or one a thread on the same pool: the same result bit for bit)."""
    e._pool_workers = lambda: workers
    t0 = time.perf_counter()
    e.run(steps)
    ti.sync()
    return (time.perf_counter() - t0) / (e.state.n * steps) * 1e9


def pieces_ab(e, modes: dict, use, steps: int, pieces: int, blocks: int) -> dict:
    """run(steps) in turns over ``modes`` (name -> value; ``use(value)`` sets one), the
    order rotated every piece, every block restarted from the engine's state on entry
    (each mode runs one untimed piece first, so that no timing holds a compilation).
    Prints each block and the totals; returns ns per particle-step by mode. List a mode
    twice under two names for an A/A control."""
    start = e.state.to_numpy(fields=("position", "velocity"))
    for v in modes.values():  # compile (or load) every mode's kernels outside the timing
        use(v)
        e.run(steps)
    ti.sync()
    names = list(modes)
    tot = {k: 0.0 for k in modes}
    builds = {k: 0 for k in modes}
    per = pieces * steps * e.state.n
    for b in range(blocks):
        e.state.load_numpy(start)
        e.invalidate()
        e.compute_forces()
        ti.sync()
        blk = {k: 0.0 for k in modes}
        for p in range(pieces):
            r = (p + b) % len(names)
            for k in names[r:] + names[:r]:
                use(modes[k])
                b0 = e.rebuilds
                t0 = time.perf_counter()
                e.run(steps)
                ti.sync()
                blk[k] += time.perf_counter() - t0
                builds[k] += e.rebuilds - b0
        for k in modes:
            tot[k] += blk[k]
        print(f"block {b}: " + "  ".join(f"{k} {blk[k] / per * 1e9:.2f}" for k in modes)
              + " ns", flush=True)
    ns = {k: tot[k] / (blocks * per) * 1e9 for k in modes}
    print("total: " + "  ".join(f"{k} {ns[k]:.2f} ns ({builds[k]} builds)" for k in modes))
    return ns


def timed(obj, name: str, tag: str, log: list, sync: bool = True) -> None:
    """Wrap method ``name`` of ``obj`` so that each call appends (tag, seconds, result) to
    ``log`` (the result only for the pooled launch, tag "pool": its code); with ``sync`` a
    ti.sync() before and after each call (on the CPU a launch returns when it is done, so
    either way the time is the launch's own)."""
    f = getattr(obj, name)

    def g(*a, **k):
        if sync:
            ti.sync()
        t0 = time.perf_counter()
        r = f(*a, **k)
        if sync:
            ti.sync()
        log.append((tag, time.perf_counter() - t0, r if tag == "pool" else None))
        return r
    setattr(obj, name, g)


def print_ab(ns: dict) -> None:
    """The ratios of an A/B whose modes are host, pool and their A/A repeats."""
    print(f"in the pool / on the host: {ns['pool'] / ns['host']:.3f} and "
          f"{ns['pool (A/A)'] / ns['host (A/A)']:.3f} (A/A: host "
          f"{ns['host (A/A)'] / ns['host']:.3f}, pool {ns['pool (A/A)'] / ns['pool']:.3f})")
