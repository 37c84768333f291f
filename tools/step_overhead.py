#!/usr/bin/env python3
"""Per-step cost and kernel launches of ``Simulation.step()`` on the default scene (CPU).

    python tools/step_overhead.py [SOURCE_TREE] [STEPS]

``SOURCE_TREE`` (default: this checkout) is a directory holding a ``taichi_shock`` package,
e.g. an earlier commit unpacked with ``git archive <commit> taichi_shock | tar -x -C DIR``, so
two versions can be timed back to back on the same machine (run them interleaved). Prints wall
and CPU ms per step, the wall ms per step without inflow batch generation (host Monte Carlo,
a few batches per thousand steps, noisy), Taichi kernel launches per step and the per-phase
ms per step (``boundaries`` without batch generation).
"""

import os
import sys
import time
from pathlib import Path

here = Path(__file__).resolve().parents[1]
tree = Path(sys.argv[1] if len(sys.argv) > 1 and sys.argv[1] else here).resolve()
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 2000
sys.path.insert(0, str(tree))

import taichi.lang.kernel_impl as ki  # noqa: E402

import taichi_shock  # noqa: E402
from taichi_shock import default_scene  # noqa: E402
from taichi_shock.running.simulation import Simulation  # noqa: E402

assert Path(taichi_shock.__file__).resolve().is_relative_to(tree), taichi_shock.__file__

sim = Simulation(default_scene().with_overrides({"numerics.arch": "cpu"}))
sim.run(300)  # compile, fill the pipeline

launches = [0]
orig = ki.Kernel.__call__


def counting(self, *a, **k):
    launches[0] += 1
    return orig(self, *a, **k)


ki.Kernel.__call__ = counting
sim.run(200)
ki.Kernel.__call__ = orig
per_step = launches[0] / 200

ins0, ph0 = sim.inflow.seconds, dict(sim.timer.seconds)
c0, t0 = time.process_time(), time.perf_counter()
sim.run(steps)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
ins = sim.inflow.seconds - ins0
ph = {k: (v - ph0.get(k, 0.0)) / steps * 1e3 for k, v in sim.timer.seconds.items()}
ph["boundaries"] -= ins / steps * 1e3
print(f"{tree.name}: {wall / steps * 1e3:.3f} ms/step wall, {cpu / steps * 1e3:.3f} ms/step cpu, "
      f"{(wall - ins) / steps * 1e3:.3f} ms/step wall without batch generation, "
      f"{per_step:.2f} launches/step, phases ms/step: "
      + " ".join(f"{k}={v:.3f}" for k, v in ph.items() if v)
      + f", n={sim.state.n}, load={os.getloadavg()[0]:.2f}")
