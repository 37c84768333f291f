#!/usr/bin/env python3
"""The gas-force kernel's two forms timed on a run's real state, alternating, in one process.

    python tools/gas_kernel_ab.py RUN_DIR [--checkpoint STEP] [--calls 50] [--repeat 3]

Loads ``RUN_DIR/scene.toml`` and a checkpoint (default: the latest), then times
``FusedGasForces.apply`` with ``single_pass=False`` (one loop per law, bitwise the per-force
kernels) and ``single_pass=True`` (one loop for the three laws, the default), ``--calls``
calls each, ``--repeat`` times in turn. Prints ms per call.
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--checkpoint", type=int, default=None)
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)

    import taichi as ti
    from full_profile import simulation_at

    sim, step = simulation_at(a.run_dir, a.checkpoint, threads=a.threads)
    sim.run(5)
    fused = sim.gas.fused
    print(f"{a.run_dir} step {step}: {sim.state.n} particles")
    for _ in range(a.repeat):
        for single in (False, True):
            fused.apply(sim.state, single)
            ti.sync()
            t0 = time.perf_counter()
            for _ in range(a.calls):
                fused.apply(sim.state, single)
            ti.sync()
            ms = (time.perf_counter() - t0) / a.calls * 1e3
            print(f"single_pass={single!s:5}  {ms:6.2f} ms per call", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
