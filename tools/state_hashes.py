"""Hash the particle state of two fixed workloads, to show a refactor changed no bit.

The workloads: the default scene (``Simulation``, CPU, f64) advanced a few hundred steps
(inflow batches, outflow checks, list rebuilds, Voronoi refreshes and the gas forces all
run), and the bench workload (``DEMEngine.run``'s fused passes and single ``step()`` calls).
Each hash is SHA-256 over the arrays' bytes, rows ordered by particle id.

    python tools/state_hashes.py --write tests/data/state_hashes.json   # on the old tree
    python tools/state_hashes.py --check tests/data/state_hashes.json   # on the new tree

``--check`` exits 1 when a hash differs. The compile mode (``TAICHI_SHOCK_COMPILE``) is
part of the key: the fast and full modes may round a last bit differently in some kernels.
Hashes are those of one CPU model's code generation; take both sides on one machine.
"""

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

SCENE_STEPS = 300
BENCH_N = 20_000
BENCH_RUN_STEPS = 150
BENCH_SINGLE_STEPS = 7


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    order = np.argsort(arrays["pid"], kind="stable")
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name][order])
        h.update(name.encode())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def scene_hash(steps: int = SCENE_STEPS) -> dict:
    import taichi_shock as ts
    from taichi_shock.running.simulation import Simulation

    sim = Simulation(ts.load_scene(), arch="cpu", precision="f64")
    sim.run(steps)
    snap = sim.snapshot(("position", "velocity", "phi_v", "pid"))
    return {"steps": steps, "particles": int(len(snap["pid"])), "sha256": _digest(snap)}


def bench_hash() -> dict:
    from taichi_shock.benchmarks.bench import bench_engine, bench_workload
    from taichi_shock.engine.backend import init_taichi

    init_taichi("cpu", "f64")
    eng = bench_engine(bench_workload(BENCH_N, seed=3))
    eng.run(BENCH_RUN_STEPS)
    for _ in range(BENCH_SINGLE_STEPS):
        eng.step()
    arrays = eng.state.to_numpy(only_active=True, fields=("position", "velocity", "pid"))
    return {"particles": int(len(arrays["pid"])),
            "steps": BENCH_RUN_STEPS + BENCH_SINGLE_STEPS, "sha256": _digest(arrays)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--workload", choices=["scene", "bench"], default=None,
                    help="one workload only (each runs in its own process by default)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--write", metavar="FILE", help="store the hashes under this mode's key")
    g.add_argument("--check", metavar="FILE", help="compare with the stored hashes")
    args = ap.parse_args(argv)
    mode = os.environ.get("TAICHI_SHOCK_COMPILE", "full")
    if args.workload is None:
        import subprocess

        out = {}
        for w in ("scene", "bench"):
            r = subprocess.run([sys.executable, __file__, "--workload", w], check=True,
                               capture_output=True, text=True)
            out[w] = json.loads(r.stdout.strip().splitlines()[-1])
    else:
        res = scene_hash() if args.workload == "scene" else bench_hash()
        print(json.dumps(res))
        return 0
    print(json.dumps({mode: out}, indent=1))
    if args.write:
        p = Path(args.write)
        stored = json.loads(p.read_text()) if p.exists() else {}
        stored[mode] = out
        p.write_text(json.dumps(stored, indent=1, sort_keys=True) + "\n")
    if args.check:
        stored = json.loads(Path(args.check).read_text())
        if mode not in stored:
            print(f"no stored hashes for compile mode {mode!r}", file=sys.stderr)
            return 1
        bad = [w for w in out if out[w] != stored[mode][w]]
        for w in bad:
            print(f"{w}: differs: {out[w]} != {stored[mode][w]}", file=sys.stderr)
        print("identical" if not bad else "DIFFERENT")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
