#!/usr/bin/env python3
"""Run a command while K idle-priority processes spin (a diagnostic for thread wake-up cost).

    python tools/keep_awake.py K -- COMMAND [ARGS...]

The spinners run at Linux's SCHED_IDLE priority: they get a core only when nothing else
wants it, so they take no time from the engine's threads, but they keep idle vCPUs from
halting. On a VM, waking a halted vCPU is what makes starting a 2-thread parallel loop cost
~50 us (docs/performance.md); if a measurement changes under ``keep_awake.py``, that cost
is in it. ``tools/dem_scaling.py --keep-awake K`` does the same inside one process.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys


def _spin() -> None:  # pragma: no cover - runs in a child process
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    while True:
        pass


def keep_awake(k: int) -> list:
    """Start k idle-priority spinning processes; stop them with ``p.terminate()``."""
    procs = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(k)]
    for p in procs:
        p.start()
    return procs


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 3 or argv[1] != "--":
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    procs = keep_awake(int(argv[0]))
    try:
        return subprocess.run(argv[2:]).returncode
    finally:
        for p in procs:
            p.terminate()


if __name__ == "__main__":
    raise SystemExit(main())
