#!/usr/bin/env python3
"""Where the time of a full-size run goes, from one of its checkpoints (CPU or CUDA).

    python tools/full_profile.py RUN_DIR [--checkpoint STEP] [--steps K] [--threads T]
                                 [--set KEY=VALUE ...] [--kernels] [--json FILE]

Loads ``RUN_DIR/scene.toml`` (with ``--set`` overrides, e.g. ``numerics.neighbor_skin_d=0.25``)
and the checkpoint of step STEP (default: the latest), runs K steps with the run's own
observers replaced by what matters for cost: the Voronoi refresh on its trigger and a full
refresh every ``output.stats_interval`` steps (what the sampler does), and prints wall ms per
step by phase, neighbour-list rebuilds, and with ``--kernels`` Taichi's kernel profiler table
(top kernels by total time).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def simulation_at(run_dir: Path, checkpoint: int | None = None, overrides=(), **kw):
    """A Simulation of ``run_dir``'s scene (with ``--set``-style overrides) loaded from the
    checkpoint of step ``checkpoint`` (default: the latest); returns (sim, step)."""
    from taichi_shock.io.checkpoint import list_checkpoints, read_checkpoint
    from taichi_shock.running.runner import parse_overrides
    from taichi_shock.running.scene import load_scene
    from taichi_shock.running.simulation import Simulation

    scene = load_scene(run_dir / "scene.toml")
    if overrides:
        scene = scene.with_overrides(parse_overrides(list(overrides)))
    ckpts = dict(list_checkpoints(run_dir / "checkpoints"))
    step = checkpoint if checkpoint is not None else max(ckpts)
    arrays, meta = read_checkpoint(ckpts[step])
    sim = Simulation(scene, **kw)
    sim.load_state_dict(arrays, meta)
    return sim, step


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--checkpoint", type=int, default=None)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--kernels", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)

    import taichi as ti

    from taichi_shock.running.triggers import Periodic

    if a.kernels:  # Simulation initialises Taichi; ask it for the kernel profiler
        init = ti.init
        ti.init = lambda **kw: init(**kw, kernel_profiler=True)
    sim, step = simulation_at(a.run_dir, a.checkpoint, a.set, arch=a.arch, threads=a.threads)
    stats = sim.scene.output.stats_interval
    if stats:
        sim.add_observer("sample", Periodic(stats), lambda s: s.ensure_fresh_voronoi())
    sim.run(40)  # compile
    if a.kernels:
        ti.profiler.clear_kernel_profiler_info()
    sim.timer.seconds = dict.fromkeys(sim.timer.seconds, 0.0)
    r0, ins0 = sim.dem.rebuilds, sim.inflow.seconds
    n0 = sim.state.n
    t0, c0 = time.perf_counter(), time.process_time()
    sim.run(a.steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    per = {k: v / a.steps * 1e3 for k, v in sim.timer.seconds.items()}
    per["other"] = wall / a.steps * 1e3 - sum(per.values())
    out = {"run_dir": str(a.run_dir), "checkpoint": step, "steps": a.steps, "overrides": a.set,
           "n": (n0 + sim.state.n) / 2, "wall_ms_per_step": wall / a.steps * 1e3,
           "cpu_over_wall": cpu / wall, "phases_ms_per_step": per,
           "rebuilds": sim.dem.rebuilds - r0,
           "inflow_batches_ms_per_step": (sim.inflow.seconds - ins0) / a.steps * 1e3,
           "ns_per_particle_step": wall / a.steps / ((n0 + sim.state.n) / 2) * 1e9}
    print(json.dumps(out, indent=1))
    if a.kernels:
        ti.profiler.print_kernel_profiler_info("count")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
