"""Work pools inside one parallel task of Taichi's CPU backend.

A Taichi kernel runs each top-level loop as a parallel task: the host wakes the thread pool,
waits for it, and goes on. On a small system a task's work is shorter than that wake-up
(tens of microseconds on a VM whose idle vCPU halts), so a sequence of small loops costs
its wake-ups more than its work. The pooled kernels (``DEMEngine._fused_steps_pool``,
``VerletList._pool_stages``) run a whole sequence as ONE task instead: its loop has one
iteration per thread that becomes a *worker*, and workers claim work items with atomic
counters, waiting (spinning) only on items that running workers have claimed, so a pool
never deadlocks, whatever the number of threads and however Taichi hands out the loop's
iterations (one thread may run every item itself).
"""

import taichi as ti

POOL_BLOCK = 512
"""Taichi's CPU range-for gives each thread a contiguous range of at least this many
iterations (measured; ``loop_config(block_dim)`` is not honoured there): a pooled kernel asks
for one such range per thread, and the first iteration of each range becomes a worker (the
others skip the body, :func:`is_worker`)."""

BACKOFF = 64
"""Delay-loop iterations between two polls of a waiting worker."""

PAD = 16
"""i32 per 64-byte cache line: counters that threads spin on share no line."""


def pool_workers() -> int:
    """Loop iterations of a pooled kernel on the current runtime: one :data:`POOL_BLOCK` per
    thread on a CPU with two threads or more, 1 on one thread (one worker: a single task
    still saves the launches of the loops it replaces), 0 on a GPU (no pool: its kernels
    launch their loops as they are)."""
    cfg = ti.lang.impl.current_cfg()
    if cfg.arch not in (ti.x64, ti.arm64):
        return 0
    threads = int(cfg.cpu_max_num_threads)
    return POOL_BLOCK * threads if threads >= 2 else 1


@ti.func
def is_worker(w):
    """Whether iteration ``w`` of a pooled kernel's loop (``pool_workers()`` iterations)
    works: the first of each thread's range. The other iterations of the range run after
    it on the same thread, once the task's work is done, and skip the body. Run through
    it, each of them found the work done only after a round of atomic operations on the
    stage counters (511 a thread, up to ~8 each in run()'s pooled launch), at the same
    time as the other thread's and on the same cache lines: 30-70 us a launch at 1e4
    particles on 2 threads (``docs/experiments/s17_idle_iterations_ab.py``). Correct for
    any split of the range: a worker only waits on items that a running worker claimed."""
    return w % POOL_BLOCK == 0


@ti.func
def spin_delay(q):
    """A short busy wait between polls (never true: the result keeps the loop alive)."""
    acc = ti.cast(q, ti.f64)
    for _k in range(BACKOFF):
        acc = acc * 0.5 + 1.0
    return acc < -1.0


@ti.func
def wait_at_least(counter: ti.template(), k, target):
    """Spin until ``counter[k]`` (a count that only grows, bumped by running workers) reaches
    ``target``; returns the value seen."""
    got = ti.atomic_add(counter[k], 0)
    while got < target:
        if spin_delay(got):
            got = -1
        got = ti.atomic_add(counter[k], 0)
    return got
