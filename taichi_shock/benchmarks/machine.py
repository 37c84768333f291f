"""The machine's state around a benchmark: how much CPU time the hypervisor took ("steal")."""


def proc_stat():
    """(busy, steal, total) jiffies of the whole machine from Linux's /proc/stat, or None off
    Linux. Two readings' difference tells how much of the interval the hypervisor took from
    this VM's vCPUs ("steal"). Jiffies are 1/100 s: sum many intervals."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = v
    return user + nice + system + irq + softirq, steal, sum(v)
