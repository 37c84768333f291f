"""``taichi-shock bench --scene``: the shock run's own step timed by phase on a formed bed.

The DEM workload of ``taichi-shock bench`` takes the engine's fused multi-step path; a shock
run steps through the whole :meth:`Simulation.step` (boundaries, list check, contact and gas
forces, Voronoi refreshes every N steps). This benchmark times that step as users run it:

- the bed: a checkpoint of a run (``--checkpoint RUN/checkpoints/ckpt_*.tsck``: a formed bed,
  relaxed behind the shock), or else the scene's initial fill advanced ``form_steps`` steps
  (not formed: the relaxation zone has not built up; said in the result);
- ``warmup`` untimed steps (kernel compilation, first list build), continued until an
  inflow batch has been inserted (its kernels compile at the first one, about a second that
  would otherwise land in the timed steps' boundaries phase), then ``steps`` timed steps;
  the phase timers synchronise the device on CUDA (``profile``) so that each phase's
  seconds are its own.

The result gives ms per step and ns per particle-step for every phase, and the DEM phase's
particle-steps per second (what ``tools/liggghts_run_bench.py`` sets beside LIGGGHTS 3.8 on
the same particles).
"""

import time
from pathlib import Path

from taichi_shock.running.scene import Scene

PHASES = ("dem", "gas", "boundaries", "voronoi", "observers")


def load_bed(sim, checkpoint: str | Path | None, form_steps: int) -> str:
    """Put a bed into ``sim``: the checkpoint's, or the initial fill advanced ``form_steps``
    steps. Returns a description of the bed."""
    if checkpoint is not None:
        from taichi_shock.io.checkpoint import read_checkpoint

        arrays, meta = read_checkpoint(checkpoint)
        sim.load_state_dict(arrays, meta)
        return f"checkpoint {Path(checkpoint).name} (step {sim.step_count})"
    sim.initialise()
    sim.run(form_steps)
    return f"initial fill + {form_steps} steps (not formed: pass --checkpoint for a formed bed)"


def warm_up(sim, steps: int, max_steps: int = 5000) -> None:
    """``steps`` untimed steps, then more (up to ``max_steps`` in all) until an inflow batch
    has been inserted since the start: every kernel of a step has then compiled."""
    b0 = sim.inflow.batches
    sim.run(steps)
    done = steps
    while sim.inflow.batches == b0 and done < max_steps:
        sim.run(10)
        done += 10


def bench_scene(scene: Scene, checkpoint: str | Path | None = None, steps: int = 200,
                warmup: int = 20, form_steps: int = 0, arch: str | None = None,
                threads: int | None = None, precision: str | None = None) -> dict:
    """Time ``steps`` shock steps of ``scene`` after ``warmup`` untimed ones; a result dict
    (see the module docstring)."""
    from taichi_shock.engine.backend import compile_settings, cpu_settings
    from taichi_shock.running.simulation import PhaseTimer, Simulation

    sim = Simulation(scene, arch=arch, threads=threads, precision=precision, health=True,
                     profile=True)
    bed = load_bed(sim, checkpoint, form_steps)
    warm_up(sim, warmup)
    import taichi as ti

    sim.timer = PhaseTimer(sync=sim.timer.sync)  # profile: synchronised on a GPU
    ps0, builds0, s0 = sim.particle_steps, sim.dem.rebuilds, sim.step_count
    vor0 = {k: getattr(sim.voronoi, k, 0) for k in ("cells_built", "cells_retried",
                                                    "cells_from_host")}
    if sim.arch == "cuda":
        ti.sync()
    t0 = time.perf_counter()
    sim.run(steps)
    if sim.arch == "cuda":
        ti.sync()
    wall = time.perf_counter() - t0
    ps = sim.particle_steps - ps0
    n_steps = sim.step_count - s0
    phases = {}
    for ph in PHASES:
        s = sim.timer.seconds.get(ph, 0.0)
        phases[ph] = {"s": s, "ms_per_step": 1e3 * s / n_steps,
                      "ns_per_particle_step": 1e9 * s / max(1, ps), "share": s / wall}
    other = wall - sum(v["s"] for v in phases.values())
    phases["other"] = {"s": other, "ms_per_step": 1e3 * other / n_steps,
                       "ns_per_particle_step": 1e9 * other / max(1, ps), "share": other / wall}
    dem_s = phases["dem"]["s"]
    return {
        "scene": scene.name,
        "bed": bed,
        "arch": sim.arch,
        "precision": sim.precision,
        **cpu_settings(),
        **compile_settings(),
        "particles_mean": ps / n_steps,
        "steps": n_steps,
        "wall_s": wall,
        "ms_per_step": 1e3 * wall / n_steps,
        "ns_per_particle_step": 1e9 * wall / max(1, ps),
        "particle_steps_per_s": ps / wall,
        "dem_particle_steps_per_s": ps / dem_s if dem_s > 0 else float("nan"),
        "list_builds": sim.dem.rebuilds - builds0,
        "voronoi_backend": getattr(sim.voronoi.backend, "name", "?"),
        "voronoi_fallback": getattr(sim.voronoi.backend, "fallback_reason", None),
        # the timed steps' cells: built, redone with larger storage, taken from the host
        **{f"voronoi_{k}": getattr(sim.voronoi, k, 0) - v for k, v in vor0.items()},
        "phases": phases,
        "gas_in_dem_phase": bool(sim.fused and sim.gas is not None),
        "dt": sim.params.dt,
        "state": sim,
    }


GAS_LAWS = ("quasi_steady", "pressure_gradient", "inviscid_unsteady")
"""The gas laws' switches in a scene's ``[forces]``."""


def with_gas_laws(scene: Scene, laws=()) -> Scene:
    """``scene`` with only the gas laws named in ``laws`` (of :data:`GAS_LAWS`) switched on;
    the default: none (the DEM alone)."""
    import dataclasses

    bad = [k for k in laws if k not in GAS_LAWS]
    if bad:
        raise ValueError(f"gas laws must be some of {GAS_LAWS}, got {bad!r}")
    return dataclasses.replace(scene, forces=dataclasses.replace(
        scene.forces, **{k: k in laws for k in GAS_LAWS}))


VARIANTS = {
    "fused": "the shock step as runs take it (gas laws in the contact pass, kicks fused)",
    "reference": "Simulation(fused=False): gas forces in a launch of their own, every "
                 "half-kick its own pass",
    "no-gas": "the fused step with the gas forces switched off (the DEM part alone)",
}
"""The steps :func:`bench_variants` sets side by side."""


def bench_variants(scene: Scene, checkpoint: str | Path | None = None,
                   variants: tuple[str, ...] = ("fused", "reference", "no-gas"),
                   steps: int = 100, rounds: int = 5, warmup: int = 20, form_steps: int = 0,
                   arch: str | None = None, threads: int | None = None,
                   precision: str | None = None) -> dict:
    """The shock step in several ``variants`` (:data:`VARIANTS`), each a Simulation of its
    own on the same bed, timed in ``rounds`` interleaved rounds of ``steps`` steps (so
    every variant sees the same spells of a noisy machine); medians per variant, ratios to
    the first, and the gas laws' marginal cost in the fused pass (fused - no-gas) when both
    are given. The variants drift apart (the no-gas bed feels no drag), so keep ``steps x
    rounds`` short against the bed's relaxation (hundreds of steps)."""
    import statistics

    from taichi_shock.running.simulation import Simulation

    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise ValueError(f"variants must be some of {tuple(VARIANTS)}, got {variants!r}")
    sims = {}
    for v in variants:
        sc = with_gas_laws(scene) if v == "no-gas" else scene
        sim = Simulation(sc, arch=arch, threads=threads, precision=precision, health=True,
                         fused=v != "reference")
        bed = load_bed(sim, checkpoint, form_steps)
        warm_up(sim, warmup)
        sims[v] = sim
    import taichi as ti

    times = {v: [] for v in variants}
    forces = {v: [] for v in variants}  # the DEM and gas phases: the force passes and kicks
    parts = {v: [] for v in variants}
    for _ in range(int(rounds)):
        for v, sim in sims.items():
            ps0 = sim.particle_steps
            f0 = sim.timer.seconds["dem"] + sim.timer.seconds["gas"]
            ti.sync()
            t0 = time.perf_counter()
            sim.run(steps)
            ti.sync()
            times[v].append((time.perf_counter() - t0) / steps)
            forces[v].append((sim.timer.seconds["dem"] + sim.timer.seconds["gas"] - f0) / steps)
            parts[v].append((sim.particle_steps - ps0) / steps)
    first = variants[0]
    med = {v: statistics.median(t) for v, t in times.items()}
    fmed = {v: statistics.median(t) for v, t in forces.items()}
    out = {"scene": scene.name, "bed": bed, "arch": next(iter(sims.values())).arch,
           "steps_per_round": steps, "rounds": rounds,
           "variants": {v: {"ms_per_step": 1e3 * med[v],
                            "dem_gas_ms_per_step": 1e3 * fmed[v],
                            "particles_mean": statistics.mean(parts[v]),
                            "ratio_to_" + first: med[v] / med[first],
                            "dem_gas_ratio_to_" + first: fmed[v] / fmed[first],
                            "rounds_ms": [1e3 * t for t in times[v]]} for v in variants}}
    if "fused" in med and "no-gas" in med:
        out["gas_ms_per_step_in_fused_pass"] = 1e3 * (fmed["fused"] - fmed["no-gas"])
    return out


def format_variants(r: dict) -> str:
    lines = [f"bench --scene {r['scene']} --variants: bed {r['bed']}, arch {r['arch']}, "
             f"{r['rounds']} interleaved rounds of {r['steps_per_round']} steps (medians)"]
    lines.append("  variant     step ms  ratio   DEM+gas ms  ratio   particles")
    for v, d in r["variants"].items():
        ratio = next(val for key, val in d.items() if key.startswith("ratio_to_"))
        fratio = next(val for key, val in d.items() if key.startswith("dem_gas_ratio_to_"))
        lines.append(f"  {v:<10} {d['ms_per_step']:8.3f}  x{ratio:.3f}  "
                     f"{d['dem_gas_ms_per_step']:9.3f}  x{fratio:.3f}  "
                     f"{d['particles_mean']:9.0f}   {VARIANTS[v]}")
    if "gas_ms_per_step_in_fused_pass" in r:
        lines.append(f"  gas laws in the fused pass: {r['gas_ms_per_step_in_fused_pass']:.3f}"
                     " ms/step (DEM+gas phases, fused - no-gas)")
    return "\n".join(lines)


def format_result(r: dict) -> str:
    lines = [f"bench --scene {r['scene']}: {r['particles_mean']:.0f} particles, {r['steps']} "
             f"steps, arch {r['arch']} {r['precision']}, bed: {r['bed']}",
             f"  {r['ms_per_step']:.3f} ms/step, {r['ns_per_particle_step']:.1f} ns per "
             f"particle-step, {r['particle_steps_per_s']:.3g} particle-steps/s",
             f"  DEM phase alone: {r['dem_particle_steps_per_s']:.3g} particle-steps/s, "
             f"{r['list_builds']} list builds; Voronoi backend {r['voronoi_backend']}"
             + (f" ({r['voronoi_fallback']})" if r.get("voronoi_fallback") else "")
             + f", {r['voronoi_cells_built']} cells built, {r['voronoi_cells_retried']} "
             f"retried, {r['voronoi_cells_from_host']} from the host",
             "  phase        ms/step   ns/particle-step   share"]
    for ph, v in r["phases"].items():
        if ph == "gas" and r.get("gas_in_dem_phase"):
            lines.append("  gas         (in the DEM phase's force pass; --variants fused "
                         "no-gas gives its cost)")
            continue
        lines.append(f"  {ph:<11} {v['ms_per_step']:>8.3f} {v['ns_per_particle_step']:>12.2f}"
                     f"      {100 * v['share']:5.1f} %")
    return "\n".join(lines)
