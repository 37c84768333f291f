#!/usr/bin/env python3
"""Where a Taichi CPU kernel spends its time, instruction by instruction (perf + gdb).

    python tools/jit_profile.py voronoi [--seconds 5] [--windows 6] [--out FILE]
    python tools/jit_profile.py dem     [--seconds 5] [--windows 6] [--out FILE]

Taichi's JIT code has no symbols, so ``perf report`` shows bare addresses. This runs a
workload in a child process (one thread, compiled and warmed up first), attaches ``perf
record`` to it for ``--seconds``, disassembles the hottest pages of JIT code with ``gdb`` while
the child still runs, and prints the ``--windows`` hottest 40-instruction windows with the
share of samples on each instruction. Reading the windows against the kernel source (loads
from the scratch fields, divisions, the loop compare) tells which loop they are.

Workloads: ``voronoi``: the Taichi Voronoi backend on the shock-like 149k configuration of
``tools/voronoi_bench.py`` (cached in /tmp/shock_final.npy when present); ``dem``: the bench
workload (``--particles``, default 100k). Needs ``perf`` and ``gdb`` (Debian: linux-perf, gdb).
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import sys, time
import numpy as np
sys.path.insert(0, {root!r})
from taichi_shock.engine.backend import init_taichi
init_taichi("cpu", "f64", 1)
ready = {ready!r}
if {workload!r} == "voronoi":
    from taichi_shock.domain.voronoi.taichi_cells import TaichiVoronoi
    sys.path.insert(0, {tools!r})
    import voronoi_bench as vb
    cache = "/tmp/shock_final.npy"
    try:
        pts = np.load(cache)
    except OSError:
        pts = vb.shock_like()
    tv = TaichiVoronoi()
    tv.volumes(pts, vb.BOUNDS, vb.PERIODIC)
    open(ready, "w").write("1")
    t_end = time.time() + {run_s}
    while time.time() < t_end:
        tv.volumes(pts, vb.BOUNDS, vb.PERIODIC)
else:
    from taichi_shock.benchmarks.bench import bench_engine, bench_workload
    engine = bench_engine(bench_workload({particles}))
    engine.compute_forces()
    engine.run(50)
    open(ready, "w").write("1")
    t_end = time.time() + {run_s}
    while time.time() < t_end:
        engine.run(200)
'''


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workload", choices=("voronoi", "dem"))
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--windows", type=int, default=6)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--particles", type=int, default=100_000, help="dem: particle count")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="jitprof_"))
    ready = tmp / "ready"
    src = CHILD.format(root=str(ROOT), tools=str(ROOT / "tools"), ready=str(ready),
                       workload=a.workload, run_s=a.seconds + 60,
                       particles=a.particles)
    child = subprocess.Popen([sys.executable, "-c", src], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        while not ready.exists():
            if child.poll() is not None:
                raise SystemExit("the workload exited before it was ready")
            time.sleep(0.2)
        data = tmp / "perf.data"
        subprocess.run(["perf", "record", "-F", "1999", "-p", str(child.pid), "-o", str(data),
                        "--", "sleep", str(a.seconds)], check=True, capture_output=True)
        ips = subprocess.run(["perf", "script", "-i", str(data), "-F", "ip"], check=True,
                             capture_output=True, text=True).stdout.split()
        count = collections.Counter(int(x, 16) for x in ips)
        total = sum(count.values())
        pages = collections.Counter()
        for addr, k in count.items():
            if addr < 0x7FFF00000000:  # user space (JIT pages live there)
                pages[addr >> 12] += k
        hot = sorted(p for p, k in pages.most_common(8) if k / total > 0.02)
        cmds = []
        for p in hot:  # page by page: JIT code of different kernels lies far apart
            cmds += ["-ex", f"disassemble {p << 12:#x},{(p + 1) << 12:#x}"]
        dis = subprocess.run(["gdb", "-p", str(child.pid), "-batch", *cmds],
                             capture_output=True, text=True, timeout=300).stdout
    finally:
        child.kill()
    rows = []
    for line in dis.splitlines():
        m = re.match(r"\s*(0x[0-9a-f]+)", line)
        if m:
            addr = int(m.group(1), 16)
            rows.append((100.0 * count.get(addr, 0) / total, line.strip()))
    in_pages = sum(k for p, k in pages.items() if p in hot) / total
    out = [f"# {a.workload}: {total} samples over {a.seconds:g} s, {in_pages:.0%} in the "
           f"{len(hot)} hottest JIT pages"]
    w = 40
    sums = [sum(r[0] for r in rows[i:i + w]) for i in range(max(0, len(rows) - w))]
    used: list[int] = []
    for _ in range(a.windows):
        cand = [i for i in range(len(sums)) if all(abs(i - u) >= w for u in used)]
        if not cand:
            break
        i = max(cand, key=lambda j: sums[j])
        used.append(i)
        out.append(f"--- window {sums[i]:.1f}% of samples")
        out += [f"{s:5.2f} {txt}" for s, txt in rows[i:i + w]]
    text = "\n".join(out) + "\n"
    if a.out:
        a.out.write_text(text)
    print(text if not a.out else out[0] + f" -> {a.out}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TI_LOG_LEVEL", "warn")
    raise SystemExit(main())
