"""The whole machine's CPU time from Linux's /proc/stat, for benchmarks on a shared VM.

``proc_stat()`` gives (busy, steal, total) jiffies summed over every CPU since boot, or
None off Linux. The difference of two readings tells how much of that interval the
hypervisor took from this VM's vCPUs ("steal"): time the engine's threads wanted a core
and had none, which a benchmark on a shared host should report beside its numbers.
Jiffies are 1/100 s, so a short interval reads 0 or 1; sum many intervals.
"""

from __future__ import annotations


def proc_stat() -> tuple[int, int, int] | None:
    """(busy, steal, total) jiffies of the whole machine, or None off Linux."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = v
    return user + nice + system + irq + softirq, steal, sum(v)
