"""Run a scene to completion with outputs: the ``taichi-shock run`` command and its Python API.

    from taichi_shock.running.runner import run_scene
    summary = run_scene(load_scene("scenes/case1_reduced_e0.7.toml"), out_dir="runs/c1")

A run folder holds ``scene.toml`` (the full validated scene), ``run.h5`` (docs/output.md),
``checkpoints/``, optional ``vtk/`` and ``images/``, and ``summary.json`` (written last,
atomically: its presence means the run finished). An existing non-empty folder is refused
unless ``resume`` (continue from its latest good checkpoint) or ``overwrite``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from taichi_shock.engine.backend import compile_settings, cpu_settings
from taichi_shock.running.scene import Scene, SceneError, load_scene

SAMPLE_FIELDS = ("position", "velocity", "phi_v")
"""What a statistics sample stores per particle (run.h5 ``/samples``)."""


class RunFolderError(RuntimeError):
    """The output folder cannot be used as asked (exists, or nothing to resume)."""


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def prepare_out_dir(out: Path, resume: bool, overwrite: bool) -> bool:
    """Create or check the run folder. Returns True when an earlier run is to be resumed."""
    if resume and overwrite:
        raise RunFolderError("choose one of --resume and --overwrite")
    if out.exists() and any(out.iterdir()):
        if overwrite:
            shutil.rmtree(out)
        elif resume:
            return True
        else:
            raise RunFolderError(
                f"{out} exists and is not empty; pass --resume to continue it or --overwrite "
                "to replace it (nothing was written)")
    elif resume:
        raise RunFolderError(f"--resume: {out} holds no run to resume")
    out.mkdir(parents=True, exist_ok=True)
    return False


def _empty_dir(out: Path) -> None:
    """Remove what a fresh run wrote into ``out`` (empty when it began: prepare_out_dir)."""
    for child in out.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


def default_out_dir(scene: Scene) -> Path:
    return Path(scene.output.dir) if scene.output.dir else Path("runs") / scene.name


class _Progress:
    """tqdm progress bar with steps/s, active particles and ETA; silent when disabled."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.bar = None
        self.every = max(1, total // 500)
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True,
                            file=sys.stderr, mininterval=0.5, smoothing=0.1)

    def __call__(self, sim) -> None:
        if self.bar is None or sim.step_count % self.every:
            return
        self.bar.n = sim.step_count
        self.bar.set_postfix(active=sim.state.n, phase=sim.phase, refresh=False)
        self.bar.refresh()

    def close(self, sim) -> None:
        if self.bar is not None:
            self.bar.n = sim.step_count
            self.bar.close()


def run_scene(scene: Scene, out_dir: str | Path | None = None, *, resume: bool = False,
              overwrite: bool = False, steps: int | None = None, arch: str | None = None,
              precision: str | None = None, progress: bool | None = None,
              analyze: bool = True, stop_after: int | None = None,
              cpus=None) -> dict[str, Any]:
    """Run ``scene`` with its outputs into ``out_dir``; returns the summary dictionary.

    ``cpus`` pins the run's Taichi threads, one per CPU (:class:`Simulation`); the summary
    records ``cpu_threads`` and ``cpus``.

    ``stop_after`` ends the call after that many steps of this call without finishing the
    run (no summary.json) — used to test resuming.
    """
    from taichi_shock.io import truncate_outputs
    from taichi_shock.io.checkpoint import load_latest_checkpoint, write_checkpoint
    from taichi_shock.io.hdf5 import HDF5Writer
    from taichi_shock.io.images import ImageWriter
    from taichi_shock.io.vtk import VTKWriter
    from taichi_shock.running.simulation import Simulation
    from taichi_shock.running.triggers import Periodic
    from taichi_shock.running.warmup import StationarityMonitor

    out = Path(out_dir) if out_dir is not None else default_out_dir(scene)
    resuming = prepare_out_dir(out, resume, overwrite)
    scene_file = out / "scene.toml"
    if resuming:
        if (out / "summary.json").exists():
            summary = json.loads((out / "summary.json").read_text())
            summary["already_complete"] = True
            return summary
        if scene_file.exists():
            saved = load_scene(scene_file)
            if saved.to_dict() != scene.to_dict():
                raise RunFolderError(f"--resume: {out} was run with another scene ({scene_file})")
    else:
        atomic_write_text(scene_file, scene.to_toml())

    writer = None
    try:
        sim = Simulation(scene, arch=arch, precision=precision, cpus=cpus)
        total, warm = sim.planned_steps()
        if steps is not None:
            total = int(steps)
            warm = min(warm, total // 2)
        sim.phase = "warm-up"
        monitor = StationarityMonitor.for_run(warm, sim.steps_per_flow_through, total)
        writer = HDF5Writer(out / "run.h5", scene, sim.params, resume=resuming)
        if not resuming:
            sim.initialise()
            writer.append_ledger(0, **_counts(sim.ledger))
            writer.flush()
    except BaseException:
        # a fresh run that could not start (a bad backend setting, an interrupt while the
        # first inflow batches are made): leave its folder as it was, empty
        if not resuming:
            if writer is not None:
                writer.close()
            _empty_dir(out)
        raise
    ckpt_dir = out / "checkpoints"
    if resuming:
        loaded = load_latest_checkpoint(ckpt_dir)
        if loaded is None:
            raise RunFolderError(f"--resume: no usable checkpoint in {ckpt_dir}")
        arrays, meta = loaded
        sim.load_state_dict(arrays, meta)
        if "warmup" in meta:
            # saved inside the checkpoint step, before that step's record(): redo it
            monitor = StationarityMonitor.from_state_dict(meta["warmup"])
            monitor.record(sim.step_count, sim.ledger.active)
        writer.truncate_after(sim.step_count, expected=meta.get("run_file"))
        truncate_outputs(out, sim.step_count)

    o = scene.output
    stats_every = o.stats_interval

    def sample(s: Simulation) -> None:
        if not monitor.sampling(s.step_count):
            return
        s.phase = "sampling"
        s.ensure_fresh_voronoi()
        a = s.snapshot(fields=SAMPLE_FIELDS)
        keep = s.in_domain(a)
        writer.append_sample(s.step_count, s.time, a["position"][keep], a["velocity"][keep],
                             a["phi_v"][keep])
        writer.append_ledger(s.step_count, **_counts(s.ledger))
        writer.flush()

    vtk_writer = VTKWriter(out, sim.params, resume=resuming) if o.vtk else None
    image_writer = ImageWriter(out, sim.params) if o.images else None

    def snapshot(s: Simulation) -> None:
        s.ensure_fresh_voronoi()
        a = s.snapshot()
        writer.write_snapshot(s.step_count, s.time, a)
        for w in (vtk_writer, image_writer):
            if w is not None:
                w.write_snapshot(s.step_count, s.time, a)
        writer.flush()

    def checkpoint(s: Simulation) -> None:
        writer.set_timings(s.timings())
        writer.flush()
        arrays, meta = s.state_dict()
        meta["run_file"] = writer.counts()  # checked against run.h5 on resume
        meta["warmup"] = monitor.state_dict()
        write_checkpoint(ckpt_dir, s.step_count, arrays, meta)

    if stats_every:
        sim.add_observer("sample", Periodic(stats_every), sample)
    if o.snapshot_interval:
        sim.add_observer("snapshot", Periodic(o.snapshot_interval), snapshot)
    if o.checkpoint_interval:
        sim.add_observer("checkpoint", Periodic(o.checkpoint_interval), checkpoint)

    show = o.progress if progress is None else progress
    bar = _Progress(total, sim.step_count, bool(show))
    start_step = sim.step_count
    try:
        while sim.step_count < total:
            if stop_after is not None and sim.step_count - start_step >= stop_after:
                break
            sim.step()
            monitor.record(sim.step_count, sim.ledger.active)
            bar(sim)
    finally:
        bar.close(sim)
        writer.set_timings(sim.timings())
        writer.flush()
    finished = sim.step_count >= total
    if not finished:
        writer.close()
        return {"steps": sim.step_count, "finished": False}
    if o.snapshot_interval == 0 or sim.step_count % o.snapshot_interval:
        snapshot(sim)  # the final state is always in the run file
    n_samples = writer.n_samples
    writer.close()
    counts = _counts(sim.ledger)
    timings = sim.timings()
    wall = timings["wall_s"]  # every leg of a resumed run
    summary: dict[str, Any] = {
        "scene": scene.name,
        "steps": sim.step_count,
        **monitor.summary(),
        "dt_s": sim.params.dt_s,
        "time_s": sim.time * sim.params.scales.time_s,
        "inserted": counts["inserted"],
        "deleted": counts["deleted"],
        "active": counts["active"],
        "wall_s": wall,
        "particle_steps_per_s": sim.particle_steps / max(wall, 1e-9),
        "dem_particle_steps_per_s": sim.particle_steps / max(timings["dem_s"], 1e-9),
        "arch": sim.arch,
        "precision": sim.precision,
        **cpu_settings(),
        **compile_settings(),
        "voronoi_s": timings["voronoi_s"],
        "voronoi_backend": timings["voronoi_backend"],
        "voronoi_calls": timings["voronoi_calls"],
        "voronoi_refresh": sim.voronoi.stats(),
        "timings": timings,
        "out_dir": str(out),
    }
    summary["samples"] = n_samples
    summary["analyzed"] = False
    if analyze and n_samples:
        from taichi_shock.analysis.run_analysis import analyze as analyze_run

        try:
            analyze_run(out)
            summary["analyzed"] = True
        except Exception as exc:  # the run itself is complete and kept; say why analysis failed
            summary["analysis_error"] = f"{type(exc).__name__}: {exc}"
            print(f"taichi-shock run: analysis failed ({exc}); rerun 'taichi-shock analyze "
                  f"{out}'", file=sys.stderr)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=_json_default))
    return summary


def _counts(ledger) -> dict[str, int]:
    d = ledger.as_dict()
    return {k: int(d[k]) for k in ("inserted", "deleted", "active")}


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(type(o))


def register(sub) -> None:
    p = sub.add_parser("run", help="run a scene (default: the small scene in the package)")
    p.add_argument("scene", nargs="?", help="scene TOML file (default: the packaged scene)")
    p.add_argument("--out", help="output folder (default: output.dir or runs/<name>)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --out")
    g.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument("--steps", type=int, help="override the run length in steps")
    p.add_argument("--arch", choices=("auto", "cpu", "cuda"), help="override numerics.arch")
    p.add_argument("--precision", choices=("f64", "f32"), help="override numerics.precision")
    p.add_argument("--cpus", metavar="LIST", help="pin the run to these CPUs, one thread "
                   "each (e.g. 0 or 0-1; Linux; fastest for small scenes: one CPU)")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override one scene key (TOML value), may repeat")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-analyze", action="store_true", help="skip the analysis at the end")
    p.set_defaults(func=cmd_run)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    import tomllib

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SceneError([f"--set {item}: expected TABLE.KEY=VALUE"])
        try:
            out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value.strip()
    return out


def cmd_run(args) -> int:
    from taichi_shock.engine.backend import parse_cpus
    from taichi_shock.io.checkpoint import CheckpointError
    from taichi_shock.io.hdf5 import RunFileError

    cpus = parse_cpus(args.cpus, "--cpus") if args.cpus else None  # before any output

    try:
        scene = load_scene(args.scene)
        if args.set:
            scene = scene.with_overrides(parse_overrides(args.set))
    except SceneError as exc:
        for line in exc.problems:
            print(f"{exc.source}: {line}", file=sys.stderr)
        return 2
    try:
        summary = run_scene(scene, args.out, resume=args.resume, overwrite=args.overwrite,
                            steps=args.steps, arch=args.arch, precision=args.precision,
                            progress=not args.no_progress, analyze=not args.no_analyze,
                            cpus=cpus)
    except RunFolderError as exc:
        print(f"taichi-shock run: {exc}", file=sys.stderr)
        return 2
    except (RunFileError, CheckpointError) as exc:
        print(f"taichi-shock run: cannot resume: {exc}", file=sys.stderr)
        return 1
    keys = ("scene", "steps", "inserted", "deleted", "active", "wall_s",
            "particle_steps_per_s", "voronoi_s", "arch", "out_dir")
    print(json.dumps({k: summary.get(k) for k in keys}, default=_json_default))
    return 0
