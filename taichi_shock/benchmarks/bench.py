"""``taichi-shock bench``: the standard DEM throughput workload.

Fully periodic cube, volume fraction phi (0.30), N Table-I aluminium spheres (d = 100 um,
Y = 70 GPa, nu = 0.35, rho = 2700 kg/m^3), e = 0.7, Gaussian velocities of 1 m/s per
component (zero total momentum), dt = 1e-8 s, non-overlapping random start (random
sequential addition). :func:`bench_workload` builds it; ``tools/liggghts_bench.py`` feeds
the very same arrays to LIGGGHTS.

Units inside: length d, mass m_p, velocity 1 m/s (time d / (1 m/s) = 1e-4 s).
"""

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

DIAMETER_M = 100e-6
YOUNGS_PA = 70e9
POISSON = 0.35
DENSITY = 2700.0
MASS_KG = DENSITY * math.pi / 6.0 * DIAMETER_M**3
VELOCITY_UNIT = 1.0  # m/s
TIME_UNIT_S = DIAMETER_M / VELOCITY_UNIT
STRESS_UNIT_PA = MASS_KG * VELOCITY_UNIT**2 / DIAMETER_M**3


@dataclass
class Workload:
    positions_d: np.ndarray  # (N, 3) in d, inside [0, L)
    velocities_m_s: np.ndarray  # (N, 3)
    box_d: float
    phi: float
    restitution: float
    dt_s: float
    skin_d: float


def random_packing(n: int, box: float, seed: int = 0) -> np.ndarray:
    """n non-overlapping unit spheres in a periodic cube (random sequential addition)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    acc = np.zeros((0, 3))
    while len(acc) < n:
        need = n - len(acc)
        cand = rng.uniform(0.0, box, (max(4 * need, 1024), 3))
        if len(acc):
            dist, _ = cKDTree(acc, boxsize=box).query(cand, k=1, distance_upper_bound=1.0)
            cand = cand[~np.isfinite(dist)]
        pairs = cKDTree(cand, boxsize=box).query_pairs(1.0, output_type="ndarray")
        bad = np.zeros(len(cand), bool)
        # greedy: drop the later of each overlapping pair
        if len(pairs):
            bad[pairs.max(axis=1)] = True
        cand = cand[~bad][:need]
        acc = np.concatenate([acc, cand])
    return np.mod(acc, box)


RSA_MAX = 65_536
"""Above this many particles the start is k^3 periodic copies of one random block."""


def bench_workload(n: int = 50_000, phi: float = 0.30, restitution: float = 0.7,
                   dt_s: float = 1e-8, skin_d: float = 0.1, seed: int = 0) -> Workload:
    """The bench start: random sequential addition in a periodic cube; for n > RSA_MAX the
    cube is tiled from k^3 copies of a periodic random block (the count becomes k^3 * block,
    within a few per cent of n), since addition of 1e6 spheres takes minutes."""
    k = 1 if n <= RSA_MAX else math.ceil((n / RSA_MAX) ** (1.0 / 3.0))
    m = max(1, round(n / k**3))
    block = (m * math.pi / 6.0 / phi) ** (1.0 / 3.0)
    base = random_packing(m, block, seed)
    shifts = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = (base[None, :, :] + block * shifts[:, None, :]).reshape(-1, 3)
    box = k * block
    n = len(x)
    rng = np.random.default_rng(seed + 1)
    v = rng.normal(0.0, 1.0, (n, 3))
    v -= v.mean(axis=0)
    return Workload(x, v, box, phi, restitution, dt_s, skin_d)


def table1_contact(restitution: float):
    from taichi_shock.physics.contact import HertzContact

    return HertzContact.for_spheres(0.5, 1.0, YOUNGS_PA / STRESS_UNIT_PA, POISSON, restitution)


def state_bytes_per_slot(state) -> int:
    import taichi as ti

    per = 0
    for f in state.per_particle_fields().values():
        k = f.n if isinstance(f, ti.MatrixField) else 1
        per += k * (8 if f.dtype in (ti.f64, ti.i64) else 4)
    return per


def bench_engine(workload: Workload, precision: str = "f64"):
    """A DEMEngine over a fresh ParticleState holding ``workload`` (Taichi initialised):
    the engine every benchmark of the bench workload times. The state is ``engine.state``;
    the forces are not computed yet."""
    import taichi as ti

    from taichi_shock.engine.dem import DEMEngine
    from taichi_shock.engine.geometry import Box
    from taichi_shock.engine.state import ParticleState

    w = workload
    state = ParticleState(len(w.positions_d), dtype=ti.f64 if precision == "f64" else ti.f32)
    state.add(w.positions_d, w.velocities_m_s / VELOCITY_UNIT)
    return DEMEngine(state, table1_contact(w.restitution), Box.periodic_cube(w.box_d),
                     dt=w.dt_s / TIME_UNIT_S, skin=w.skin_d)


WARMUP_STEPS = 20
"""Untimed steps before a bench timing (compiles the kernels; every bench tool's start)."""


def run_bench(n: int = 50_000, phi: float = 0.30, steps: int = 1000, arch: str = "auto",
              precision: str = "f64", warmup: int = WARMUP_STEPS, seed: int = 0,
              skin_d: float = 0.1, workload: Workload | None = None,
              threads: int | None = None, cpus=None) -> dict:
    """Build the workload, run ``warmup`` untimed then ``steps`` timed steps; a result dict.
    ``threads`` / ``cpus``: as :func:`~taichi_shock.engine.backend.init_taichi`'s."""
    from taichi_shock.engine.backend import compile_settings, cpu_settings, init_taichi

    concrete = init_taichi(arch, precision, threads=threads, cpus=cpus)
    import taichi as ti

    w = workload or bench_workload(n, phi, skin_d=skin_d, seed=seed)
    n = len(w.positions_d)
    engine = bench_engine(w, precision)
    state = engine.state
    engine.compute_forces()
    engine.run(warmup)
    ti.sync()
    r0 = engine.rebuilds
    t0, c0 = time.perf_counter(), time.process_time()
    engine.run(steps)
    ti.sync()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0  # all threads of this process: insensitive to waiting
    contacts = engine.contact_count()
    return {
        "arch": concrete,
        "precision": precision,
        "threads": threads,
        **cpu_settings(),
        **compile_settings(),
        "particles": n,
        "phi": w.phi,
        "steps": steps,
        "warmup_steps": warmup,
        "dt_s": w.dt_s,
        "skin_d": w.skin_d,
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_ns_per_particle_step": cpu / (n * steps) * 1e9,
        "particle_steps_per_s": n * steps / wall,
        "ns_per_particle_step": wall / (n * steps) * 1e9,
        "rebuilds": engine.rebuilds - r0,
        "contacts_per_particle": 2.0 * contacts / n,
        "max_overlap_d": engine.max_overlap(),
        "bytes_per_particle": engine.bytes_per_particle(),
        "state_bytes_per_particle": state_bytes_per_slot(state),
    }


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="DEM throughput on the standard granular-gas workload")
    p.add_argument("--particles", type=int, default=50_000, help="particle count (50000)")
    p.add_argument("--phi", type=float, default=0.30, help="volume fraction (0.30)")
    p.add_argument("--steps", type=int, default=1000, help="timed steps (1000)")
    p.add_argument("--warmup", type=int, default=WARMUP_STEPS,
                   help=f"untimed steps first ({WARMUP_STEPS})")
    p.add_argument("--arch", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--precision", default="f64", choices=("f64", "f32"))
    p.add_argument("--skin", type=float, default=0.1, help="Verlet skin in d (0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="CPU threads (all cores)")
    p.add_argument("--cpus", metavar="LIST", help="pin to these CPUs, one thread each (e.g. "
                   "0 or 0-1; Linux)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    g = p.add_argument_group("the shock run's step (instead of the DEM workload)")
    g.add_argument("--scene", metavar="SCENE", help="time Simulation.step() of this scene "
                   "file by phase (--steps timed steps after --warmup)")
    g.add_argument("--checkpoint", metavar="FILE", help="with --scene: start from this "
                   "checkpoint of a run of the scene (a formed bed)")
    g.add_argument("--form-steps", type=int, default=0, metavar="K", help="with --scene and "
                   "no --checkpoint: steps run before the warm-up (0)")
    g.add_argument("--variants", nargs="+", metavar="V", help="with --scene: time these "
                   "forms of the step side by side, rounds interleaved (fused, reference, "
                   "no-gas; the gas laws' cost in the fused pass is fused - no-gas)")
    g.add_argument("--rounds", type=int, default=5, help="with --variants: interleaved "
                   "rounds of --steps steps each (5)")
    p.set_defaults(func=cmd_bench)


def min_bench_particles(phi: float, skin_d: float) -> int:
    """Fewest particles whose periodic bench cube at ``phi`` holds 3 list cells (side
    1 + skin, in d) per axis, the neighbour list's least."""
    return math.ceil(phi * (3.0 * (1.0 + skin_d)) ** 3 / (math.pi / 6.0) * (1.0 + 1e-12))


def _bench_arg_errors(args: argparse.Namespace) -> list[str]:
    """One message per bad option, naming it and its allowed range."""
    bad = []
    if not 0.0 < args.phi < 0.5:
        bad.append(f"--phi must be in (0, 0.5) (a random gas), got {args.phi:g}")
    if not args.skin > 0.0:
        bad.append(f"--skin must be > 0 (in particle diameters), got {args.skin:g}")
    if args.steps < 1:
        bad.append(f"--steps must be >= 1, got {args.steps}")
    if args.warmup < 0:
        bad.append(f"--warmup must be >= 0, got {args.warmup}")
    if args.threads is not None and args.threads < 1:
        bad.append(f"--threads must be >= 1, got {args.threads}")
    if args.cpus is not None:
        from taichi_shock.engine.backend import BackendError, parse_cpus

        try:
            parse_cpus(args.cpus, "--cpus")
        except BackendError as exc:
            bad.append(str(exc))
    if not bad:
        least = min_bench_particles(args.phi, args.skin)
        if args.particles < least:
            bad.append(f"--particles must be >= {least} at --phi {args.phi:g} and --skin "
                       f"{args.skin:g} (the periodic cube must hold 3 list cells of 1 + skin "
                       f"per side), got {args.particles}")
    return bad


def cmd_bench(args: argparse.Namespace) -> int:
    from taichi_shock.engine.backend import parse_cpus

    if args.scene is not None or args.checkpoint is not None:
        return cmd_bench_scene(args)
    bad = _bench_arg_errors(args)
    if bad:
        for message in bad:
            print(f"taichi-shock bench: {message}", file=sys.stderr)
        return 2
    try:
        r = run_bench(args.particles, args.phi, args.steps, args.arch, args.precision,
                      args.warmup, args.seed, args.skin, threads=args.threads,
                      cpus=parse_cpus(args.cpus, "--cpus") if args.cpus else None)
    except (RuntimeError, ValueError) as exc:
        print(f"taichi-shock bench: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"bench: {r['particles']} particles, phi = {r['phi']:g}, {r['steps']} steps, "
          f"arch {r['arch']} {r['precision']}")
    print(f"  particle_steps_per_s   {r['particle_steps_per_s']:.4g}")
    print(f"  ns_per_particle_step   {r['ns_per_particle_step']:.3f}")
    print(f"  contacts_per_particle  {r['contacts_per_particle']:.4f}")
    print(f"  rebuilds               {r['rebuilds']}")
    print(f"  bytes_per_particle     {r['bytes_per_particle']:.0f}")
    print(f"  wall_s                 {r['wall_s']:.3f}")
    return 0


def cmd_bench_scene(args: argparse.Namespace) -> int:
    """``bench --scene``: the shock step by phase (:mod:`taichi_shock.benchmarks.shock_bench`)."""
    from pathlib import Path

    from taichi_shock.benchmarks.shock_bench import bench_scene, format_result
    from taichi_shock.running.scene import SceneError, load_scene

    bad = []
    if args.scene is None:
        bad.append("--checkpoint needs --scene (the scene the checkpoint's run was made of)")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        bad.append(f"--checkpoint: no such file: {args.checkpoint}")
    if args.steps < 1:
        bad.append(f"--steps must be >= 1, got {args.steps}")
    if args.rounds < 1:
        bad.append(f"--rounds must be >= 1, got {args.rounds}")
    if args.variants:
        from taichi_shock.benchmarks.shock_bench import VARIANTS

        unknown = [v for v in args.variants if v not in VARIANTS]
        if unknown:
            bad.append(f"--variants: unknown {' '.join(unknown)}; allowed: "
                       f"{', '.join(VARIANTS)}")
    if args.warmup < 0 or args.form_steps < 0:
        bad.append("--warmup and --form-steps must be >= 0")
    if args.threads is not None and args.threads < 1:
        bad.append(f"--threads must be >= 1, got {args.threads}")
    scene = None
    if not bad:
        try:
            scene = load_scene(args.scene)
        except SceneError as exc:
            bad.append(str(exc))
    if bad:
        for message in bad:
            print(f"taichi-shock bench: {message}", file=sys.stderr)
        return 2
    from taichi_shock.benchmarks.shock_bench import bench_variants, format_variants

    common = dict(steps=args.steps, warmup=args.warmup, form_steps=args.form_steps,
                  arch=None if args.arch == "auto" else args.arch, threads=args.threads,
                  precision=args.precision)
    try:
        if args.variants:
            r = bench_variants(scene, args.checkpoint, tuple(args.variants),
                               rounds=args.rounds, **common)
        else:
            r = bench_scene(scene, args.checkpoint, **common)
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"taichi-shock bench: {exc}", file=sys.stderr)
        return 1
    if args.variants:
        print(json.dumps(r) if args.json else format_variants(r))
        return 0
    r.pop("state")
    print(json.dumps(r) if args.json else format_result(r))
    return 0
