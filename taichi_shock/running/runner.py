"""Run a scene to completion with outputs: the ``taichi-shock run`` command and its Python API.

    from taichi_shock.running.runner import run_scene
    summary = run_scene(load_scene("scenes/case1_reduced_e0.7.toml"), out_dir="runs/c1")

A run folder holds ``.taichi_shock_run`` (the marker of a folder this program made,
written first), ``scene.toml`` (the full validated scene), ``run.h5`` (docs/output.md),
``checkpoints/``, optional ``vtk/`` and ``images/``, and ``summary.json`` (written when the
run ends, atomically, and again after its analysis: its presence means the run ended;
``"status"`` says ``"finished"`` or ``"failed"`` with the ``"reason"``, ``"analyzed"`` whether
``/statistics`` was written). An existing non-empty folder is refused unless
``resume`` (continue from its latest good checkpoint; with a longer run length than the
folder's scene, also a finished run: :func:`length_change`) or ``overwrite``; both act only on a
run folder (its marker, or a ``run.h5`` of this program for folders made before the
marker) and refuse any other folder, which is never deleted.

Faults: the simulation's health check (:mod:`taichi_shock.engine.health`) stops a run whose
state blows up before anything is written from it (:class:`RunFailedError`, exit 1,
summary.json ``"status": "failed"``, the last good checkpoint kept). A full or unwritable
disk (ENOSPC, EDQUOT, EACCES, EROFS, EFBIG) ends the run with :class:`RunStorageError`
(one line, exit 1); checkpoints are written atomically, so the last one stays whole and
``--resume`` continues from it. A stop signal (SIGTERM, SIGINT, SIGHUP) ends the run at the
end of its step with a checkpoint of that step (:class:`RunInterrupted`, exit 128 + signal);
so does the end of its ``time_limit_s`` (``--time-limit``, exit :data:`EXIT_TIME_LIMIT`).
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from taichi_shock.engine.backend import compile_settings, cpu_settings
from taichi_shock.running.scene import Scene, SceneError, load_scene
from taichi_shock.running.signals import PARENT_ENV, StopRequests, die_with_parent, signal_name

SAMPLE_FIELDS = ("position", "velocity", "phi_v")
"""What a statistics sample stores per particle (run.h5 ``/samples``)."""


MARKER = ".taichi_shock_run"
"""The file that marks a folder as a run folder of this program (written first)."""
MARKER_FORMAT = "taichi_shock-run-folder"

MAX_STEPS = 10**10
"""Largest ``steps`` override (as ``numerics.steps``)."""

EXIT_TIME_LIMIT = 75
"""Exit status of a run stopped by its time limit: unfinished, resumable (sysexits.h
EX_TEMPFAIL, "try again later")."""

MAX_TIME_LIMIT_S = 1.0e8
"""Largest time limit (about three years)."""

STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS, errno.EFBIG}
"""OSErrors that mean the disk is full or not writable (not a bug: one line, exit 1)."""


class RunFolderError(RuntimeError):
    """The output folder cannot be used as asked (exists, or nothing to resume)."""


class RunFailedError(RuntimeError):
    """The run stopped because its state failed the health check. ``summary`` is what
    summary.json records (``"status": "failed"``, ``"reason"``, ``"last_checkpoint"``)."""

    def __init__(self, message: str, summary: dict[str, Any]):
        super().__init__(message)
        self.summary = summary


class RunStorageError(RuntimeError):
    """Writing the run's outputs failed: the disk is full or not writable."""


class RunInterrupted(RuntimeError):
    """A stop signal (SIGTERM, SIGINT, SIGHUP) or the run's time limit ended the run at a
    step boundary, after a checkpoint of that step (when the scene keeps checkpoints) and
    the run file's flush: ``--resume`` continues from there. ``step``, ``checkpoint`` (the
    file, or None), ``signum`` and ``signal`` (its name; both None at the time limit),
    ``reason`` (the signal's name or ``"time limit"``) and ``exit_status`` (128 + signal, or
    :data:`EXIT_TIME_LIMIT`)."""

    def __init__(self, message: str, step: int, checkpoint: Path | None,
                 signum: int | None = None):
        super().__init__(message)
        self.step, self.checkpoint = step, checkpoint
        self.signum = None if signum is None else int(signum)
        self.signal = None if signum is None else signal_name(signum)
        self.reason = self.signal or "time limit"
        self.exit_status = EXIT_TIME_LIMIT if signum is None else 128 + self.signum


def parse_duration(text: str) -> float:
    """Seconds in a duration written as a number of seconds (``5400``), with units
    (``90m``, ``2h30m``, ``1d12h``, ``45s``, ``1.5h``) or as SLURM's ``--time``
    (``[D-]HH:MM:SS``, ``MM:SS``). Raises ValueError naming the forms for anything else or
    for a duration outside (0, :data:`MAX_TIME_LIMIT_S`]."""
    t = str(text).strip().lower()
    num = r"(\d+(?:\.\d*)?|\.\d+)"
    units = re.fullmatch(rf"(?:{num}d)?(?:{num}h)?(?:{num}m)?(?:{num}s?)?", t)
    clock = re.fullmatch(r"(?:(\d+)-)?(?:(\d+):)?(\d+):(\d+(?:\.\d*)?)", t)
    found = (units if t else None) or clock
    if found is None:
        raise ValueError(f"expected a duration such as 5400, 90m, 2h30m or 02:30:00, got "
                         f"{text!r}")
    d, h, m, s = (float(g) if g else 0.0 for g in found.groups())
    seconds = ((d * 24 + h) * 60 + m) * 60 + s
    if not 0.0 < seconds <= MAX_TIME_LIMIT_S:
        raise ValueError(f"must be a duration in (0, {MAX_TIME_LIMIT_S:.0e}] s, got {text!r}")
    return seconds


def storage_error(exc: BaseException) -> bool:
    """True for an OSError that says the disk is full or not writable (HDF5 puts the errno
    of the failed write into its message)."""
    if not isinstance(exc, (OSError, RuntimeError)):
        return False
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        return True
    text = str(exc)
    return any(f"errno = {e}," in text for e in STORAGE_ERRNOS)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, fsync, rename over ``path``."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def is_run_folder(out: Path) -> bool:
    """``out`` was made by this program: it holds the marker, or a run.h5 of this program
    (run folders made before the marker existed)."""
    if (out / MARKER).is_file():
        return True
    run_file = out / "run.h5"
    if not run_file.is_file():
        return False
    try:
        import h5py

        with h5py.File(run_file, "r", locking=False) as f:
            from taichi_shock.io.hdf5 import FORMAT

            fmt = f.attrs.get("format")
            return (fmt.decode() if isinstance(fmt, bytes) else fmt) == FORMAT
    except (OSError, ValueError):
        return False


def write_marker(out: Path, scene: Scene) -> None:
    atomic_write_text(out / MARKER, json.dumps(
        {"format": MARKER_FORMAT, "version": 1, "scene": scene.name,
         "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n")


def _listing(out: Path, limit: int = 5) -> str:
    names = sorted(p.name for p in out.iterdir())
    more = f", ... ({len(names)} in all)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def prepare_out_dir(out: Path, resume: bool, overwrite: bool) -> bool:
    """Create or check the run folder. Returns True when an earlier run is to be resumed.
    ``overwrite`` and ``resume`` act only on a run folder (:func:`is_run_folder`)."""
    if resume and overwrite:
        raise RunFolderError("choose one of --resume and --overwrite")
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out} exists and is not a folder (nothing was written)")
    if out.exists() and any(out.iterdir()):
        if (overwrite or resume) and not is_run_folder(out):
            flag = "--overwrite" if overwrite else "--resume"
            raise RunFolderError(
                f"{flag}: {out} is not a taichi_shock run folder (no {MARKER} marker, no "
                f"run.h5 of this program; it holds {_listing(out)}); refusing to "
                f"{'delete' if overwrite else 'resume'} it: choose another --out "
                "(nothing was written or deleted)")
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
    """Remove what a fresh run wrote into ``out`` (empty when it began: prepare_out_dir).
    Best effort: a failure here must not hide the one that ended the run."""
    try:
        for child in out.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    except OSError:
        pass


def default_out_dir(scene: Scene) -> Path:
    return Path(scene.output.dir) if scene.output.dir else Path("runs") / scene.name


class _Progress:
    """tqdm progress bar with steps/s, active particles and ETA (when enabled), and, either
    way, ``RUN_DIR/progress.json`` rewritten about every ``PROGRESS_EVERY_S`` seconds: what a
    sweep, or a user without the terminal, reads while the run goes on."""

    def __init__(self, total: int, initial: int, enabled: bool, path: Path | None = None,
                 scene: str = ""):
        self.bar = None
        self.total, self.path, self.scene = total, path, scene
        self.every = max(1, total // 500)
        self._mark = (time.monotonic(), initial)  # the last progress.json: (time, step)
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True,
                            file=sys.stderr, mininterval=0.5, smoothing=0.1)

    def __call__(self, sim) -> None:
        if sim.step_count % self.every:
            return
        if self.bar is not None:
            self.bar.n = sim.step_count
            self.bar.set_postfix(active=sim.state.n, phase=sim.phase, refresh=False)
            self.bar.refresh()
        if self.path is not None and time.monotonic() - self._mark[0] >= PROGRESS_EVERY_S:
            self.write(sim)

    def write(self, sim, state: str = "running") -> None:
        """progress.json now: step of total, phase, active particles, steps/s since the last
        write and the time left at that rate."""
        if self.path is None:
            return
        now = time.monotonic()
        t0, s0 = self._mark
        rate = (sim.step_count - s0) / (now - t0) if now > t0 and sim.step_count > s0 else None
        left = (self.total - sim.step_count) / rate if rate else None
        doc = {"scene": self.scene, "state": state, "step": sim.step_count,
               "total": self.total, "percent": 100.0 * sim.step_count / max(self.total, 1),
               "phase": sim.phase, "active": int(sim.state.n), "steps_per_s": rate,
               "eta_s": left, "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "pid": os.getpid(), "host": socket.gethostname()}
        try:
            atomic_write_text(self.path, json.dumps(doc, indent=1))
        except OSError:  # a progress note is never worth stopping a run for
            pass
        self._mark = (now, sim.step_count)

    def close(self, sim) -> None:
        if self.bar is not None:
            self.bar.n = sim.step_count
            self.bar.close()
        self.write(sim, "finished" if sim.step_count >= self.total else "stopped")


PROGRESS_EVERY_S = 60.0
"""How often a run rewrites its ``progress.json``."""


def run_scene(scene: Scene, out_dir: str | Path | None = None, *, resume: bool = False,
              overwrite: bool = False, steps: int | None = None, arch: str | None = None,
              precision: str | None = None, progress: bool | None = None,
              analyze: bool = True, stop_after: int | None = None,
              cpus=None, time_limit_s: float | None = None) -> dict[str, Any]:
    """Run ``scene`` with its outputs into ``out_dir``; returns the summary dictionary.

    ``cpus`` pins the run's Taichi threads, one per CPU (:class:`Simulation`); the summary
    records ``cpu_threads`` and ``cpus``.

    ``stop_after`` ends the call after that many steps of this call without finishing the
    run (no summary.json) — used to test resuming.

    ``time_limit_s`` (seconds of this call's wall time, counted from its start, set-up and
    compilation included): once it has passed, the run stops at the end of the step under
    way as at a stop signal, with a checkpoint of that step, and raises
    :class:`RunInterrupted` (``reason`` ``"time limit"``); ``resume=True`` continues it.

    Raises :class:`RunFolderError` (the folder cannot be used, nothing written),
    :class:`RunFailedError` (the health check stopped the run; summary.json says why) and
    :class:`RunStorageError` (the disk is full or not writable; the last checkpoint is
    whole, ``resume=True`` continues from it).
    """
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, (int, np.integer))
                              or not 1 <= steps <= MAX_STEPS):
        raise ValueError(f"steps must be an integer in [1, {MAX_STEPS:.0e}], got {steps!r}")
    if time_limit_s is not None and (isinstance(time_limit_s, bool) or not isinstance(
            time_limit_s, (int, float, np.integer, np.floating))
            or not 0.0 < time_limit_s <= MAX_TIME_LIMIT_S):
        raise ValueError(f"time_limit_s must be a number of seconds in (0, "
                         f"{MAX_TIME_LIMIT_S:.0e}], got {time_limit_s!r}")
    deadline = None if time_limit_s is None else time.monotonic() + float(time_limit_s)
    out = Path(out_dir) if out_dir is not None else default_out_dir(scene)
    try:
        return _run_scene(scene, out, resume, overwrite, steps, arch, precision, progress,
                          analyze, stop_after, cpus, deadline)
    except (OSError, RuntimeError) as exc:
        if isinstance(exc, (RunFolderError, RunFailedError)) or not storage_error(exc):
            raise
        raise RunStorageError(_storage_message(out, exc)) from exc


def _storage_message(out: Path, exc: OSError) -> str:
    from taichi_shock.io.checkpoint import list_checkpoints

    what = getattr(exc, "strerror", None) or str(exc).split("(")[0].strip()
    if not getattr(exc, "strerror", None):  # HDF5: "... errno = 28, error message = '...'"
        text = str(exc)
        i = text.find("error message = '")
        if i >= 0:
            what = text[i + 17:].split("'")[0]
    where = getattr(exc, "filename", None) or out
    found = list_checkpoints(out / "checkpoints") if out.is_dir() else []
    if found:
        step, path = found[-1]
        after = (f"the last checkpoint (step {step}, {path.name}) is intact: free space or "
                 f"fix the permissions, then rerun with --resume")
    else:
        after = "no checkpoint was written: free space or fix the permissions and rerun"
    return f"cannot write {where}: {what}; {after}"


def _run_scene(scene, out, resume, overwrite, steps, arch, precision, progress, analyze,
               stop_after, cpus, deadline) -> dict[str, Any]:
    from taichi_shock.engine.health import SimulationHealthError
    from taichi_shock.io import truncate_outputs
    from taichi_shock.io.checkpoint import load_latest_checkpoint, write_checkpoint
    from taichi_shock.io.hdf5 import HDF5Writer
    from taichi_shock.io.images import ImageWriter
    from taichi_shock.io.vtk import VTKWriter
    from taichi_shock.running.simulation import Simulation
    from taichi_shock.running.triggers import Periodic
    from taichi_shock.running.warmup import StationarityMonitor

    resuming = prepare_out_dir(out, resume, overwrite)
    scene_file = out / "scene.toml"
    extending = False  # resuming with a longer run length than the folder's scene
    if resuming:
        saved, bad = _saved_scene(scene_file)
        change = None if saved is None else length_change(saved, scene)
        if (out / "summary.json").exists():
            summary = json.loads((out / "summary.json").read_text())
            if summary.get("status") == "failed":
                raise RunFailedError(
                    f"--resume: the run in {out} stopped at step {summary.get('steps')} and "
                    f"would stop again: {summary.get('reason')}; fix the scene and run it "
                    "with --overwrite", summary)
            if change != "longer":
                summary["already_complete"] = True
                return summary
        elif bad:
            raise RunFolderError(f"--resume: {scene_file} is not a valid scene any more: {bad}")
        elif saved is not None and change not in ("same", "longer", "shorter"):
            raise RunFolderError(f"--resume: {out} was run with another scene ({scene_file})"
                                 if change is None else f"--resume: {change}")
        extending = change in ("longer", "shorter")  # the folder's scene is rewritten
    else:
        try:
            write_marker(out, scene)
            atomic_write_text(scene_file, scene.to_toml())
        except BaseException:
            _empty_dir(out)
            raise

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
                _close_quietly(writer)
            _empty_dir(out)
        raise
    ckpt_dir = out / "checkpoints"
    if resuming:
        loaded = load_latest_checkpoint(ckpt_dir)
        if loaded is None:
            raise RunFolderError(f"--resume: no usable checkpoint in {ckpt_dir}")
        arrays, meta = loaded
        try:
            sim.load_state_dict(arrays, meta)
        except SimulationHealthError as exc:  # a bad restart: nothing is written from it
            _close_quietly(writer)
            raise RunFailedError(f"--resume: the checkpoint {loaded.path.name} holds a bad "
                                 f"state: {exc}", {"status": "failed", "reason": str(exc)}) \
                from exc
        if "warmup" in meta:
            # saved inside the checkpoint step, before that step's record(): redo it
            monitor = StationarityMonitor.from_state_dict(meta["warmup"])
            monitor.record(sim.step_count, sim.ledger.active)
        if sim.step_count > total:
            _close_quietly(writer)
            raise RunFolderError(f"--resume: the run in {out} is at step {sim.step_count} "
                                 f"already, past the {total} steps asked for")
        writer.truncate_after(sim.step_count, expected=meta.get("run_file"))
        truncate_outputs(out, sim.step_count)
        if extending:  # the folder now holds the new length's run: its scene, no summary yet
            writer.set_scene(scene)
            atomic_write_text(scene_file, scene.to_toml())
            (out / "summary.json").unlink(missing_ok=True)
            print(f"taichi-shock run: {'extending' if change == 'longer' else 'ending'} "
                  f"the run in {out} from step {sim.step_count} to {total}", file=sys.stderr)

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

    if sim.coupling is not None:
        sim.coupling.listeners.append(
            lambda c, step: write_gas_profile(writer, c, step))

    if stats_every:
        sim.add_observer("sample", Periodic(stats_every), sample)
    if o.snapshot_interval:
        sim.add_observer("snapshot", Periodic(o.snapshot_interval), snapshot)
    if o.checkpoint_interval:
        sim.add_observer("checkpoint", Periodic(o.checkpoint_interval), checkpoint)

    show = o.progress if progress is None else progress
    bar = _Progress(total, sim.step_count, bool(show), out / "progress.json", scene.name)
    start_step = sim.step_count
    failure = None
    stop = StopRequests()
    timed_out = False
    try:
        try:
            with stop:
                while sim.step_count < total:
                    if stop_after is not None and sim.step_count - start_step >= stop_after:
                        break
                    if stop.signum is not None:
                        break
                    if deadline is not None and time.monotonic() >= deadline:
                        timed_out = True
                        break
                    # a step may leave its last half-kick to the next one's first pass; the
                    # observers' steps (samples, snapshots, checkpoints) never do
                    sim.step(settle=False)
                    monitor.record(sim.step_count, sim.ledger.active)
                    bar(sim)
                sim.settle()
                if (stop.signum is not None or timed_out) and sim.step_count < total:
                    _stopped(sim, o, writer, checkpoint, ckpt_dir, stop.signum)
            if sim.step_count >= total:
                sim.check_health()  # before the final snapshot
        except SimulationHealthError as exc:
            failure = exc
        finally:
            bar.close(sim)
        writer.set_timings(sim.timings())
        writer.flush()
    except BaseException:
        _close_quietly(writer)
        raise
    if failure is not None:
        writer.close()
        _fail(out, scene, sim, failure)
    finished = sim.step_count >= total
    if not finished:
        writer.close()
        return {"steps": sim.step_count, "finished": False}
    try:
        if o.snapshot_interval == 0 or sim.step_count % o.snapshot_interval:
            snapshot(sim)  # the final state is always in the run file
        if o.checkpoint_interval:
            checkpoint(sim)  # ... and in a checkpoint, from which a longer run continues
        n_samples = writer.n_samples
    except BaseException:
        _close_quietly(writer)
        raise
    writer.close()
    counts = _counts(sim.ledger)
    timings = sim.timings()
    wall = timings["wall_s"]  # every leg of a resumed run
    summary: dict[str, Any] = {
        "scene": scene.name,
        "status": "finished",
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
        "voronoi_fallback": timings["voronoi_fallback"],
        "voronoi_calls": timings["voronoi_calls"],
        "voronoi_refresh": sim.voronoi.stats(),
        "capacity": sim.capacity,
        "capacity_grown": sim.capacity_grown,
        "health_checks": sim.health.checks if sim.health is not None else 0,
        "timings": timings,
        "out_dir": str(out),
        "gas_model": scene.gas.model,
    }
    if sim.coupling is not None:
        summary.update(sim.coupling.summary())
    summary["samples"] = n_samples
    summary["analyzed"] = False
    # the run is complete and said so before its analysis (which a long run may spend
    # minutes in): an analysis killed or failing leaves "analyzed": false, never no summary
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=_json_default))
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


def _saved_scene(path: Path) -> tuple[Scene | None, str | None]:
    """(a run folder's ``scene.toml``, None), (None, None) when it is missing, (None, why)
    when it is no longer valid (a folder of an older version: a finished one is still
    reported complete, an unfinished one is not resumed)."""
    try:
        return (load_scene(path) if path.exists() else None), None
    except SceneError as exc:
        return None, "; ".join(exc.problems) or str(exc)


LENGTH_KEYS = ("steps", "flow_throughs")
"""The ``numerics`` keys of a run's length: the only ones a resume may change (longer)."""


def length_change(saved: Scene, scene: Scene) -> str | None:
    """How ``scene`` differs from the run folder's ``saved`` scene: ``"same"``, ``"longer"``
    or ``"shorter"`` (only the run length, ``numerics.steps`` or ``numerics.flow_throughs``,
    differs: a resume extends a finished run, and ends an unfinished one at the new length if
    it has not passed it), a sentence saying why the length cannot change that way, or None
    (other keys differ)."""
    a, b = saved.to_dict(), scene.to_dict()
    na, nb = a["numerics"], b["numerics"]
    if a == b:
        return "same"
    if {k: v for k, v in a.items() if k != "numerics"} != \
            {k: v for k, v in b.items() if k != "numerics"} or \
            {k: v for k, v in na.items() if k not in LENGTH_KEYS} != \
            {k: v for k, v in nb.items() if k not in LENGTH_KEYS}:
        return None
    key = "steps" if na["steps"] is not None or nb["steps"] is not None else "flow_throughs"
    old, new = na[key], nb[key]
    if old is None or new is None:
        own = "steps" if na["steps"] is not None else "flow_throughs"
        return (f"the run's length is numerics.{own} = {na[own]}; lengthen it with that "
                "key, not the other")
    return "longer" if new > old else "shorter"


def write_gas_profile(writer, coupling, step: int) -> None:
    """One coupled-gas update into the run file's ``/gas/profiles`` (a coupling listener)."""
    prof, upd = coupling.profile, coupling.updates[-1]
    writer.append_gas_profile(upd.iteration, step, upd.residual, upd.shift, prof.x,
                              {k: getattr(prof, k) for k in ("u", "rho", "p", "T", "phi")})


def _close_quietly(writer) -> None:
    """Close the run file after a failure; a second failure (the disk still full) must not
    hide the first."""
    try:
        writer.close()
    except Exception:
        pass


def _fail(out: Path, scene: Scene, sim, exc) -> None:
    """Record why the run stopped in summary.json and raise :class:`RunFailedError`."""
    from taichi_shock.io.checkpoint import list_checkpoints

    found = list_checkpoints(out / "checkpoints")
    last = ({"step": found[-1][0], "file": str(found[-1][1].relative_to(out))}
            if found else None)
    summary: dict[str, Any] = {
        "scene": scene.name,
        "status": "failed",
        "reason": str(exc),
        "failure": exc.as_dict(),
        "steps": sim.step_count,
        "last_checkpoint": last,
        "dt_s": sim.params.dt_s,
        "active": int(sim.ledger.active),
        "arch": sim.arch,
        "precision": sim.precision,
        "wall_s": sim.timings()["wall_s"],
        "out_dir": str(out),
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2,
                                                         default=_json_default))
    kept = (f"the last good checkpoint is step {last['step']} ({last['file']})" if last
            else "no checkpoint was written")
    raise RunFailedError(f"the run stopped at {exc}; {kept}; nothing after step "
                         f"{exc.step} was written; summary.json records why", summary)


def _stopped(sim, o, writer, checkpoint, ckpt_dir: Path, signum: int | None) -> None:
    """A stop signal came (``signum``), or the time limit passed (None): checkpoint this
    (settled) step unless the scene keeps none, flush and close the run file, and raise
    :class:`RunInterrupted`. The extra checkpoint is part
    of the trajectory (it compacts the slots, as every checkpoint does), so the resumed run
    equals an uninterrupted one to rounding, not bit for bit."""
    from taichi_shock.io.checkpoint import checkpoint_path

    path = checkpoint_path(ckpt_dir, sim.step_count) if o.checkpoint_interval else None
    if path is not None and not path.exists():
        checkpoint(sim)
    writer.set_timings(sim.timings())
    writer.close()
    kept = (f"checkpoint {path} written; continue with --resume" if path else
            "the scene keeps no checkpoints (output.checkpoint_interval = 0), so a resume "
            "starts again")
    why = "at its time limit" if signum is None else f"by {signal_name(signum)}"
    raise RunInterrupted(f"stopped {why} at step {sim.step_count}; {kept}", sim.step_count,
                         path, signum)


def _counts(ledger) -> dict[str, int]:
    d = ledger.as_dict()
    return {k: int(d[k]) for k in ("inserted", "deleted", "active")}


def quiet_unraisable() -> None:
    """After a write failure, HDF5 fails again while the interpreter frees the run file's
    handles at exit ("Exception ignored in ..."); the error was reported once already."""
    sys.unraisablehook = lambda unraisable: None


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
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out (a finished one: make it longer, with its "
                        "scene.toml and a larger numerics.flow_throughs or numerics.steps)")
    g.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument("--steps", type=steps_arg("--steps"), metavar="N",
                   help=f"override the run length in steps (1 to {MAX_STEPS:.0e})")
    p.add_argument("--arch", choices=("auto", "cpu", "cuda"), help="override numerics.arch")
    p.add_argument("--precision", choices=("f64", "f32"), help="override numerics.precision")
    p.add_argument("--cpus", metavar="LIST", help="pin the run to these CPUs, one thread "
                   "each (e.g. 0 or 0-1; Linux; fastest for small scenes: one CPU)")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override one scene key (TOML value), may repeat")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-analyze", action="store_true", help="skip the analysis at the end")
    p.add_argument("--time-limit", type=duration_arg("--time-limit"), metavar="DURATION",
                   help="stop at the first step after DURATION of wall time (5400, 90m, "
                        "2h30m, 02:30:00), with a checkpoint of that step, exit "
                        f"{EXIT_TIME_LIMIT}; continue with --resume")
    p.set_defaults(func=cmd_run)


def duration_arg(option: str):
    """argparse type: :func:`parse_duration` (else exit 2 naming ``option``)."""
    import argparse

    def parse(text: str) -> float:
        try:
            return parse_duration(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = option  # argparse names the option in its message
    return parse


def int_arg(option: str, lo: int, hi: int):
    """argparse type: an integer in [lo, hi] (else exit 2 naming ``option`` and the range)."""
    import argparse

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be an integer in [{lo}, {hi:.0e}], got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi:.0e}], got {v}")
        return v

    parse.__name__ = option  # argparse names the option in its message
    return parse


def steps_arg(option: str = "--steps"):
    return int_arg(option, 1, MAX_STEPS)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    from taichi_shock.running.scene import tomllib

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
    from taichi_shock.engine.health import SimulationHealthError
    from taichi_shock.io.checkpoint import CheckpointError
    from taichi_shock.io.hdf5 import RunFileError

    cpus = parse_cpus(args.cpus, "--cpus") if args.cpus else None  # before any output
    if os.environ.get(PARENT_ENV, "").isdigit():  # started by a sweep's worker
        die_with_parent(int(os.environ[PARENT_ENV]))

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
                            cpus=cpus, time_limit_s=args.time_limit)
    except RunFolderError as exc:
        print(f"taichi-shock run: {exc}", file=sys.stderr)
        return 2
    except (RunFileError, CheckpointError) as exc:
        print(f"taichi-shock run: cannot resume: {exc}", file=sys.stderr)
        return 1
    except (RunFailedError, SimulationHealthError) as exc:
        print(f"taichi-shock run: {exc}", file=sys.stderr)
        return 1
    except RunStorageError as exc:
        quiet_unraisable()
        print(f"taichi-shock run: {exc}", file=sys.stderr)
        return 1
    except RunInterrupted as exc:
        print(f"taichi-shock run: {exc}", file=sys.stderr)
        return exc.exit_status
    keys = ("scene", "steps", "inserted", "deleted", "active", "wall_s",
            "particle_steps_per_s", "voronoi_s", "arch", "out_dir")
    print(json.dumps({k: summary.get(k) for k in keys}, default=_json_default))
    return 0
