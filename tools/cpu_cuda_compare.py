#!/usr/bin/env python3
"""Two runs of one scene from one seed, compared particle by particle (by id).

    python tools/cpu_cuda_compare.py --a cuda --b cpu [--steps 20] [--scene SCENE.toml]
        [--inflow numpy] [--rtol 1e-9] [--json]

Each side is ``ARCH[:SCHEDULE[:INFLOW]]`` (ARCH cpu or cuda; SCHEDULE auto, plain or pooled;
INFLOW one of the Monte Carlo backends, default ``--inflow``): e.g. ``--a cpu:plain --b
cpu:pooled`` compares the GPU's launches with the CPU's on the CPU (equal bit for bit), and
``--a cuda --b cpu`` the GPU with the CPU. Both sides run in f64 and take the same inflow
Monte Carlo (``numpy`` by default: the host's chain, the same numbers on every arch), so what
differs is the engine: the gas and contact kernels, the list, the integration.

Prints the largest position and velocity differences, relative to the box length and to the
largest speed, and exits 1 when either exceeds ``--rtol`` (the kernels of two arches round
differently: about 1e-15 a step, growing through the contacts' sensitivity over the steps)
or the two runs do not hold the same particles.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")  # --json: stdout is the object

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_side(scene, spec: str, steps: int, inflow: str) -> dict:
    """Run ``steps`` steps of ``scene`` as ``spec`` says; the active particles by id."""
    import numpy as np

    from taichi_shock.running.simulation import Simulation

    parts = spec.split(":")
    arch = parts[0]
    schedule = parts[1] if len(parts) > 1 and parts[1] else "auto"
    backend = parts[2] if len(parts) > 2 and parts[2] else inflow
    sim = Simulation(scene, arch=arch, precision="f64", schedule=schedule,
                     inflow_backend=backend)
    sim.run(steps)
    a = sim.snapshot(("position", "velocity", "pid"))
    k = np.argsort(a["pid"])
    led = sim.ledger.as_dict()
    return {"spec": spec, "arch": sim.arch, "schedule": sim.dem.schedule,
            "inflow": sim.inflow.mc_backend, "pid": a["pid"][k], "x": a["position"][k],
            "v": a["velocity"][k], "ledger": led, "length": float(sim.box.lengths[0])}


def compare(a: dict, b: dict) -> dict:
    import numpy as np

    same_ids = a["pid"].shape == b["pid"].shape and bool(np.array_equal(a["pid"], b["pid"]))
    out = {"a": {k: a[k] for k in ("spec", "arch", "schedule", "inflow")},
           "b": {k: b[k] for k in ("spec", "arch", "schedule", "inflow")},
           "particles": [len(a["pid"]), len(b["pid"])], "same_ids": same_ids,
           "ledger_a": a["ledger"], "ledger_b": b["ledger"]}
    if same_ids and len(a["pid"]):
        vmax = max(float(np.abs(a["v"]).max()), 1e-300)
        out["x_rel"] = float(np.abs(a["x"] - b["x"]).max()) / a["length"]
        out["v_rel"] = float(np.abs(a["v"] - b["v"]).max()) / vmax
        out["bitwise"] = bool(np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"]))
    else:
        out["x_rel"] = out["v_rel"] = float("inf")
        out["bitwise"] = False
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", default="cuda", help="ARCH[:SCHEDULE[:INFLOW]] (default cuda)")
    ap.add_argument("--b", default="cpu", help="ARCH[:SCHEDULE[:INFLOW]] (default cpu)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--scene", default=None, help="a scene file (default: the default scene)")
    ap.add_argument("--seed", type=int, default=None, help="numerics.seed (default: the scene's)")
    ap.add_argument("--inflow", default="numpy", help="the inflow's Monte Carlo on both sides")
    ap.add_argument("--rtol", type=float, default=1e-9)
    ap.add_argument("--json", action="store_true", help="one JSON object")
    a = ap.parse_args(argv)
    if a.steps < 1:
        ap.error("--steps must be >= 1")

    from taichi_shock import default_scene, load_scene

    scene = load_scene(a.scene) if a.scene else default_scene()
    if a.seed is not None:
        scene = scene.with_overrides({"numerics.seed": a.seed})
    ra = run_side(scene, a.a, a.steps, a.inflow)
    rb = run_side(scene, a.b, a.steps, a.inflow)
    r = compare(ra, rb)
    r["steps"] = a.steps
    r["rtol"] = a.rtol
    ok = r["same_ids"] and r["x_rel"] <= a.rtol and r["v_rel"] <= a.rtol
    r["ok"] = bool(ok)
    if a.json:
        print(json.dumps(r))
    else:
        print(f"{scene.name}: {a.steps} steps, {r['particles'][0]} / {r['particles'][1]} "
              f"particles, same ids: {r['same_ids']}")
        for side in ("a", "b"):
            s = r[side]
            led = r[f"ledger_{side}"]
            print(f"  {side}: {s['spec']} -> arch {s['arch']}, schedule {s['schedule']}, inflow "
                  f"{s['inflow']}; ledger inserted {led['inserted']} deleted {led['deleted']} "
                  f"active {led['active']} checks {led['checks']}")
        print(f"  max |dx| / L = {r['x_rel']:.3g}, max |dv| / max |v| = {r['v_rel']:.3g}"
              f"{' (bitwise equal)' if r['bitwise'] else ''}: "
              f"{'within' if ok else 'BEYOND'} {a.rtol:g}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
