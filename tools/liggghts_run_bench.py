#!/usr/bin/env python3
"""The shock run's DEM part against LIGGGHTS 3.8 on the same particles, in one script.

taichi_shock side: ``bench --scene`` (:func:`taichi_shock.benchmarks.shock_bench.bench_scene`)
steps the real shock run (boundaries, list, contact and gas forces, Voronoi) on a bed (a
checkpoint's formed bed, or the initial fill advanced ``--form-steps``), and its DEM phase
(drift, list checks and builds, contacts, kicks) gives particle-steps per second.

LIGGGHTS side: the same particles at that moment (positions and velocities, SI) are written
to a LIGGGHTS data file, periodic in y and z and shrink-wrapped in x, with the same Hertz
law (``gran model hertz``, frictionless, ``hard_particles yes``), skin and dt, and stepped
by ``nve/sphere`` alone (no gas): its whole loop is the DEM part. Warm-up steps first, then
the timed run's "Loop time".

    python tools/liggghts_run_bench.py --scene scenes/case1_full_e0.7.toml \\
        [--checkpoint RUN/checkpoints/ckpt_*.tsck | --form-steps K] [--steps 300] \\
        [--ranks 2] [--repeat 3] [--no-gas] [--json]

Each round runs taichi_shock's timed steps, then LIGGGHTS with each rank count in each of
its settings (:data:`SETTINGS`); the ratio is the median over rounds of taichi_shock's DEM
particle-steps/s over LIGGGHTS' fastest setting in the same round (the VM is shared:
compare only inside one script). ``--no-gas`` times taichi_shock's step without the gas
forces: the DEM alone, as LIGGGHTS steps it.
"""

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from liggghts_bench import run_liggghts  # noqa: E402

from taichi_shock.running.scene import load_scene  # noqa: E402


class _Bed:
    """What ``run_liggghts`` needs of a workload, for the shock bed (SI conversion here)."""

    def __init__(self, positions_d, velocities_a0, scene, params):
        self.positions_d = positions_d
        self.velocities_a0 = velocities_a0
        self.scene = scene
        self.params = params
        self.skin_d = scene.numerics.neighbor_skin_d
        self.restitution = scene.particles.restitution
        self.dt_s = params.dt_s


def write_bed_data(path: Path, bed: _Bed) -> None:
    """A LIGGGHTS ``read_data`` file of the bed: SI units, x spanning the particles (the
    box is shrink-wrapped there), y and z the periodic width centred on 0."""
    s = bed.params.scales
    d = s.length_m
    x = bed.positions_d * d
    v = bed.velocities_a0 * s.velocity_m_s
    w = bed.params.width * d
    n = len(x)
    pc = bed.scene.particles
    lo, hi = x[:, 0].min() - d, x[:, 0].max() + d
    with open(path, "w") as f:
        f.write("taichi_shock shock bed\n\n")
        f.write(f"{n} atoms\n1 atom types\n\n")
        f.write(f"{lo!r} {hi!r} xlo xhi\n{-w / 2!r} {w / 2!r} ylo yhi\n"
                f"{-w / 2!r} {w / 2!r} zlo zhi\n\nAtoms\n\n")
        ids = np.arange(1, n + 1)
        np.savetxt(f, np.column_stack([ids, np.ones(n), np.full(n, pc.diameter_m),
                                       np.full(n, pc.density_kg_m3), x]),
                   fmt=["%d", "%d", "%.17g", "%.17g", "%.17g", "%.17g", "%.17g"])
        f.write("\nVelocities\n\n")
        np.savetxt(f, np.column_stack([ids, v, np.zeros((n, 3))]), fmt=["%d"] + ["%.17g"] * 6)


INPUT = """# LIGGGHTS 3.8: the taichi_shock shock bed, DEM only (tools/liggghts_run_bench.py)
units           si
atom_style      granular
atom_modify     map array
boundary        s p p
newton          ${NEWTON}
processors      ${PROCESSORS}
communicate     single vel yes
hard_particles  yes
read_data       bench.data
neighbor        ${SKIN} bin
neigh_modify    delay 0 every 1 check yes
fix m1 all property/global youngsModulus peratomtype ${YOUNG}
fix m2 all property/global poissonsRatio peratomtype ${POISSON}
fix m3 all property/global coefficientRestitution peratomtypepair 1 ${REST}
fix m4 all property/global coefficientFriction peratomtypepair 1 0.0
pair_style      gran model hertz tangential ${TANGENTIAL}
pair_coeff      * *
timestep        ${DT}
fix integr all nve/sphere
thermo          100000
run             ${WARMUP}
run             ${STEPS}
"""


SETTINGS = tuple((nw, tg, grid) for grid in ("* * *", "1 * 1")
                 for nw, tg in (("off", "off"), ("on", "off"), ("off", "history")))
"""LIGGGHTS' (newton, tangential, processors) settings each round runs: frictionless Hertz
exactly (``tangential off``) with newton off and on, and ``tangential history`` with zero
friction (the same forces; in LIGGGHTS' optimised whitelist, where ``off`` is not; it needs
newton off); each on LIGGGHTS' default processor grid (which cuts the long x axis, so the
dense bed downstream falls mostly to one rank) and on ``1 * 1`` (cut across the periodic y
and z: the ranks hold equal shares). The fastest of them is the reference."""


def liggghts_round(workdir: Path, bed: _Bed, ranks: int, steps: int, warmup: int,
                   binary: str, newton: str = "off", tangential: str = "off",
                   processors: str = "* * *") -> dict:
    """One LIGGGHTS run of the bed (default newton off, tangential off: exactly
    frictionless; LIGGGHTS' own processor grid)."""
    pc = bed.scene.particles
    text = INPUT
    for k, v in {"NEWTON": newton, "TANGENTIAL": tangential, "PROCESSORS": processors,
                 "SKIN": repr(bed.skin_d * pc.diameter_m), "YOUNG": repr(pc.youngs_modulus_pa),
                 "POISSON": repr(pc.poisson_ratio), "REST": repr(pc.restitution),
                 "DT": repr(bed.dt_s), "WARMUP": str(warmup), "STEPS": str(steps)}.items():
        text = text.replace("${" + k + "}", v)
    write_bed_data(workdir / "bench.data", bed)
    return run_liggghts(workdir, ranks, bed, steps, warmup, newton, tangential, binary,
                        input_text=text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--scene", required=True, help="the scene file of the shock run")
    ap.add_argument("--checkpoint", help="a checkpoint of a run of the scene (a formed bed)")
    ap.add_argument("--form-steps", type=int, default=0,
                    help="without --checkpoint: steps run from the initial fill first (0)")
    ap.add_argument("--steps", type=int, default=300, help="timed steps per side (300)")
    ap.add_argument("--warmup", type=int, default=20, help="untimed steps first (20)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[2], help="LIGGGHTS MPI ranks (2)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (3)")
    ap.add_argument("--threads", type=int, default=None, help="taichi_shock CPU threads")
    ap.add_argument("--liggghts", default="liggghts", help="LIGGGHTS binary (liggghts)")
    ap.add_argument("--no-gas", action="store_true",
                    help="taichi_shock's step without the gas forces (the DEM alone, as "
                         "LIGGGHTS steps it); default: the run's step, gas laws in its force "
                         "pass")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    binary = shutil.which(args.liggghts)
    if binary is None:
        print(f"liggghts_run_bench: no LIGGGHTS binary {args.liggghts!r} (apt-get install "
              "liggghts)", file=sys.stderr)
        return 2
    from taichi_shock.benchmarks.shock_bench import bench_scene, with_gas_laws

    scene = load_scene(args.scene)
    if args.no_gas:
        scene = with_gas_laws(scene)
    rounds = []
    sim = None
    with tempfile.TemporaryDirectory(prefix="ts_lig_run_") as tmp:
        for r in range(args.repeat):
            if sim is None:
                res = bench_scene(scene, args.checkpoint, steps=args.steps, warmup=args.warmup,
                                  form_steps=args.form_steps, threads=args.threads)
                sim = res.pop("state")
            else:  # the same simulation goes on: same bed, kernels compiled
                res = _time_more(sim, args.steps)
            snap = sim.snapshot(("position", "velocity"))
            bed = _Bed(snap["position"], snap["velocity"], scene, sim.params)
            row = {"round": r, "taichi_shock_dem": res["dem_particle_steps_per_s"],
                   "taichi_shock_builds": res.get("list_builds"),
                   "taichi_shock_run": res["particle_steps_per_s"],
                   "particles": len(snap["position"]), "phases": res["phases"]}
            for k in args.ranks:
                runs = {f"newton {nw}, tangential {tg}, processors {grid}":
                        liggghts_round(Path(tmp), bed, k, args.steps, args.warmup, binary,
                                       nw, tg, grid) for nw, tg, grid in SETTINGS}
                best = max(runs, key=lambda key: runs[key]["particle_steps_per_s"])
                row[f"liggghts_{k}"] = runs[best]["particle_steps_per_s"]
                row[f"liggghts_{k}_setting"] = best
                row[f"liggghts_{k}_all"] = {key: v["particle_steps_per_s"]
                                            for key, v in runs.items()}
                row[f"liggghts_{k}_builds"] = runs[best]["rebuilds"]
                row[f"ratio_{k}"] = res["dem_particle_steps_per_s"] / row[f"liggghts_{k}"]
            rounds.append(row)
            if not args.json:
                print(f"round {r}: {row['particles']} particles; taichi_shock DEM phase "
                      f"{row['taichi_shock_dem']:.3g}, whole step {row['taichi_shock_run']:.3g}"
                      + f" ({row['taichi_shock_builds']} list builds)"
                      + "".join(f"; LIGGGHTS {k} ranks {row[f'liggghts_{k}']:.3g} "
                                f"({row[f'liggghts_{k}_setting']}, "
                                f"{row[f'liggghts_{k}_builds']} builds; ratio "
                                f"{row[f'ratio_{k}']:.3f})" for k in args.ranks)
                      + " particle-steps/s", flush=True)
    out = {"scene": scene.name, "steps": args.steps, "gas_forces": not args.no_gas,
           "rounds": rounds,
           "median_ratio": {k: statistics.median(r[f"ratio_{k}"] for r in rounds)
                            for k in args.ranks}}
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out["median_ratio"].items():
            print(f"median ratio, taichi_shock DEM phase / LIGGGHTS {k} ranks: {v:.3f}")
    return 0


def _time_more(sim, steps: int) -> dict:
    """``steps`` more timed steps of a running bench simulation, as bench_scene reports."""
    import time

    from taichi_shock.running.simulation import PhaseTimer

    sim.timer = PhaseTimer(sync=sim.timer.sync)  # as bench_scene's: synchronised on a GPU
    ps0, b0 = sim.particle_steps, sim.dem.rebuilds
    t0 = time.perf_counter()
    sim.run(steps)
    wall = time.perf_counter() - t0
    ps = sim.particle_steps - ps0
    dem = sim.timer.seconds.get("dem", 0.0)
    return {"dem_particle_steps_per_s": ps / dem, "particle_steps_per_s": ps / wall,
            "list_builds": sim.dem.rebuilds - b0,
            "phases": {k: {"s": v} for k, v in sim.timer.seconds.items()}}


if __name__ == "__main__":
    sys.exit(main())
