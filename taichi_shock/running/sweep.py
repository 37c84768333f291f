"""Many scenes on a Dask cluster: the ``taichi-shock sweep`` command and its Python API.

    from taichi_shock.running.sweep import sweep
    results = sweep(["scenes/case1_reduced_e0.4.toml", "scenes/case1_reduced_e1.0.toml"],
                    out_dir="runs/sweep")

Each scene runs in its own folder ``OUT/<scene name>`` as a separate ``taichi-shock run``
process (a crash of one run cannot take a worker, or the others, down). Running the same
sweep again skips finished runs (their ``summary.json`` exists), resumes interrupted ones
from their latest checkpoint, and restarts those that never wrote one; a finished run whose
scene file now asks only for a longer run is resumed from its final checkpoint and made that
long (:func:`~taichi_shock.running.runner.length_change`; without checkpoints it is
skipped). A run that failed
(summary.json ``"status": "failed"``) is reported as failed again without rerunning while
its scene is unchanged, and rerun from the start once the scene file changed.

With a time limit (``time_limit_s``, ``--time-limit``) each run gets what is left of it when
it starts (``taichi-shock run --time-limit``: it stops at a step's end with a checkpoint), and
a run whose turn comes with less than :data:`MIN_START_S` left is not started; the next
sweep goes on from there. Results: ``done``, ``skipped``, ``stopped`` (by the time limit or a
stop signal, with its checkpoint: ``reason``), ``not started``, ``failed`` or ``invalid``.

Before anything starts, :func:`check_sweep` refuses (exit 2) a sweep in which two scenes
share a name (they would share a folder), and one whose folder ``OUT/<name>`` exists, is
not empty and is not a run folder of this program (it is never replaced). With no
scheduler address, a ``LocalCluster`` sized to this machine is started (one worker per
``threads_per_run`` cores).

Pauses: a sweep stopped for hours (a laptop asleep, ``kill -STOP``) goes on where it was when
it continues. Its local cluster never retires a worker for missed heartbeats (Dask's
``distributed.scheduler.worker-ttl`` is off for it; by default the scheduler would restart
every worker that was silent for 5 minutes, killing their runs), and each run process is
tied to its worker (Linux: it gets SIGTERM when the worker dies, checkpoints the step under
way and exits), so a worker that does die leaves no orphan run holding the run file; the next
sweep resumes it from that checkpoint.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from taichi_shock.io.checkpoint import list_checkpoints
from taichi_shock.running.runner import (
    EXIT_TIME_LIMIT,
    duration_arg,
    int_arg,
    is_run_folder,
    steps_arg,
)
from taichi_shock.running.scene import SceneError, load_scene
from taichi_shock.running.signals import PARENT_ENV, STOP_SIGNALS

MIN_START_S = 60.0
"""A sweep with a time limit starts no run with less than this left of it."""


class SweepError(ValueError):
    """The sweep cannot start; ``problems`` holds one line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(problems))


def check_sweep(scenes: list[str], out_dir: str | Path) -> list[str]:
    """Problems that stop the whole sweep before it starts: two scenes of one name (one
    folder for both), or a folder ``OUT/<name>`` that holds something other than a run of
    this program. Invalid scene files are not listed here (:func:`run_one` reports them)."""
    out = Path(out_dir)
    by_name: dict[str, list[str]] = {}
    for s in scenes:
        try:
            name = load_scene(s).name
        except SceneError:
            continue
        by_name.setdefault(name, []).append(str(s))
    problems = []
    for name, files in by_name.items():
        if len(files) > 1:
            problems.append(f"scene.name {name!r} is used by {len(files)} scenes "
                            f"({', '.join(files)}); each run needs its own folder "
                            f"{out / name}: give each scene its own name")
    for name, files in by_name.items():
        run_dir = out / name
        if run_dir.exists() and (not run_dir.is_dir() or (any(run_dir.iterdir())
                                                          and not is_run_folder(run_dir))):
            problems.append(f"{run_dir} (for {files[0]}) exists and is not a taichi_shock run "
                            "folder; it is never replaced: move it or choose another --out")
    return problems


def plan_run(scene_path: str, out_dir: Path) -> tuple[str, Path, list[str]]:
    """(name, run folder, extra CLI flags) for one scene: skip, resume, overwrite or new;
    ``["FAILED", reason]`` for a run that failed with this very scene, ``["REFUSED",
    why]`` for a folder that is not a run folder."""
    scene = load_scene(scene_path)
    run_dir = out_dir / scene.name
    summary_file = run_dir / "summary.json"
    if summary_file.exists():
        summary = json.loads(summary_file.read_text())
        if summary.get("status") != "failed":
            longer = _longer(run_dir, scene) and list_checkpoints(run_dir / "checkpoints")
            return scene.name, run_dir, ["--resume" if longer else "SKIP"]
        if _same_scene(run_dir, scene):
            return scene.name, run_dir, ["FAILED", str(summary.get("reason"))]
        return scene.name, run_dir, ["--overwrite"]  # the scene was changed: run it anew
    if run_dir.exists() and any(run_dir.iterdir()) and not is_run_folder(run_dir):
        return scene.name, run_dir, ["REFUSED", f"{run_dir} is not a taichi_shock run folder"]
    if list_checkpoints(run_dir / "checkpoints"):
        return scene.name, run_dir, ["--resume"]
    if run_dir.exists() and any(run_dir.iterdir()):
        return scene.name, run_dir, ["--overwrite"]
    return scene.name, run_dir, []


def _longer(run_dir: Path, scene) -> bool:
    """The scene is the finished run's but longer (a resume makes it so)."""
    from taichi_shock.running.runner import length_change

    try:
        return length_change(load_scene(run_dir / "scene.toml"), scene) == "longer"
    except SceneError:
        return False


def _same_scene(run_dir: Path, scene) -> bool:
    try:
        return load_scene(run_dir / "scene.toml").to_dict() == scene.to_dict()
    except SceneError:
        return False


def run_one(scene_path: str, out_dir: str, threads: int | None = None,
            extra: tuple[str, ...] = (), deadline: float | None = None) -> dict[str, Any]:
    """Run (or skip/resume) one scene in a subprocess; never raises for a failed run.
    ``deadline`` (``time.time()`` seconds): the run gets ``--time-limit`` of what is left,
    and is not started with less than :data:`MIN_START_S` left."""
    out = Path(out_dir)
    try:
        name, run_dir, flags = plan_run(scene_path, out)
    except SceneError as exc:
        return {"scene": scene_path, "status": "invalid", "error": "; ".join(exc.problems)}
    if flags == ["SKIP"]:
        summary = json.loads((run_dir / "summary.json").read_text())
        return {"scene": name, "status": "skipped", "out_dir": str(run_dir),
                "wall_s": summary.get("wall_s")}
    if flags and flags[0] in ("FAILED", "REFUSED"):
        return {"scene": name, "status": "failed", "out_dir": str(run_dir),
                "error": flags[1], "rerun": False}
    if deadline is not None:
        left = deadline - time.time()
        if left < MIN_START_S:
            return {"scene": name, "status": "not started", "out_dir": str(run_dir),
                    "reason": f"the sweep's time limit ({max(left, 0.0):.0f} s left)",
                    "resumed": "--resume" in flags}
        extra = (*extra, "--time-limit", f"{max(left, 1.0):.0f}")
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "taichi_shock.cli", "run", scene_path, "--out", str(run_dir),
           "--no-progress", *flags, *extra]
    env = dict(os.environ)
    # runs go side by side: one CPU list for all of them would stack them on those CPUs
    # (and pinning concurrent runs each to its own bought nothing, docs/performance.md)
    env.pop("TAICHI_SHOCK_CPUS", None)
    if threads:
        env["TAICHI_SHOCK_THREADS"] = str(threads)
    env[PARENT_ENV] = str(os.getpid())  # the run ends with this worker (die_with_parent)
    t0 = time.perf_counter()
    log = run_dir.parent / f"{name}.log"
    with open(log, "a", encoding="utf-8") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=fh, text=True, env=env)
    stopped = _stop_reason(proc.returncode)
    status = "done" if proc.returncode == 0 else ("stopped" if stopped else "failed")
    res = {"scene": name, "status": status, "returncode": proc.returncode,
           "out_dir": str(run_dir), "wall_s": time.perf_counter() - t0, "log": str(log),
           "resumed": "--resume" in flags}
    if stopped:
        res["reason"] = stopped
    elif proc.returncode != 0:
        try:
            summary = json.loads((run_dir / "summary.json").read_text())
            if summary.get("status") == "failed":
                res["error"] = summary.get("reason")
        except (OSError, ValueError):
            pass
    if proc.returncode == 0 and proc.stdout.strip():
        try:
            res["summary"] = json.loads(proc.stdout.strip().splitlines()[-1])
        except json.JSONDecodeError:
            pass
    return res


def _stop_reason(returncode: int) -> str | None:
    """Why a run process ended unfinished but resumable: ``"time limit"``, or the name of the
    stop signal it exited for (128 + signal) or was killed by (-signal); None otherwise."""
    import signal

    if returncode == EXIT_TIME_LIMIT:
        return "time limit"
    for name in STOP_SIGNALS:
        sig = getattr(signal, name, None)
        if sig is not None and returncode in (128 + sig, -sig):
            return name
    return None


QUIET_CLUSTER = {
    "distributed.scheduler.worker-ttl": None,  # never retire a silent worker (pauses)
    "distributed.worker.profile.enabled": False,  # a stack sample every 10 ms a worker
    "distributed.admin.system-monitor.interval": "10s",  # psutil every 0.5 s a process
    "distributed.worker.memory.monitor-interval": "5s",  # 0.1 s
    "distributed.admin.tick.interval": "1s",  # the event loops' 20 ms tick
    "distributed.scheduler.work-stealing": False,  # one task a run: nothing to steal
}
"""The Dask settings of a sweep's own cluster. Its workers only wait for their run
processes, and with Dask's defaults the scheduler and two idle workers took 10 % of one CPU
(3-4 % each: the profiler, the monitors, the ticks), which long runs on a small machine
lose; with these, 1.3 % (60 s of two waiting tasks, CPU time of the three processes)."""


def local_cluster(threads_per_run: int):
    """A LocalCluster of one worker per ``threads_per_run`` cores, quiet while its runs go
    (:data:`QUIET_CLUSTER`), whose scheduler never retires a silent worker (see the module
    docstring: pauses)."""
    import dask
    from dask.distributed import LocalCluster

    n = max(1, (os.cpu_count() or 1) // max(1, threads_per_run))
    with dask.config.set(QUIET_CLUSTER):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            dashboard_address=None)


def run_status(run_dir: str | Path, stale_s: float = 600.0) -> dict[str, Any]:
    """Where one run folder stands, from its files alone: ``finished`` or ``failed``
    (summary.json), ``running`` or ``stopped`` (progress.json), else ``checkpoint`` (only
    checkpoints) or ``empty``. A ``running`` note older than ``stale_s`` is ``stale`` when
    its process is gone (``alive`` False: asked on the host that wrote it) or, from another
    host, probably gone (``alive`` None); a live process keeps ``running`` (a slow one)."""
    d = Path(run_dir)
    out: dict[str, Any] = {"run": d.name}
    try:
        summ = json.loads((d / "summary.json").read_text())
        out.update(state=summ.get("status", "finished"), step=summ.get("steps"),
                   wall_s=summ.get("wall_s"), analyzed=summ.get("analyzed"),
                   reason=summ.get("reason"))
        return out
    except (OSError, ValueError):
        pass
    ck = list_checkpoints(d / "checkpoints")
    out["checkpoint"] = ck[-1][0] if ck else None
    try:
        p = json.loads((d / "progress.json").read_text())
        age = time.time() - (d / "progress.json").stat().st_mtime
        state = p.get("state")
        alive = None
        if state == "running" and age > stale_s:
            alive = _alive(p.get("pid"), p.get("host"))
            if alive is not True:
                state = "stale"
        out.update(state=state, step=p.get("step"), total=p.get("total"),
                   percent=p.get("percent"), phase=p.get("phase"),
                   steps_per_s=p.get("steps_per_s"), eta_s=p.get("eta_s"),
                   updated=p.get("updated"), age_s=age, alive=alive)
        return out
    except (OSError, ValueError):
        pass
    out["state"] = "checkpoint" if ck else "empty"
    return out


def _alive(pid, host) -> bool | None:
    """Whether process ``pid`` still exists, when ``host`` is this machine; else None."""
    import socket

    if not isinstance(pid, int) or host != socket.gethostname():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists, owned by someone else
        return True
    return True


def sweep_status(out_dir: str | Path) -> list[dict[str, Any]]:
    """:func:`run_status` of every run folder in ``out_dir``, by name."""
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such folder")
    return [run_status(d) for d in sorted(out.iterdir()) if d.is_dir() and is_run_folder(d)]


def _status_text(r: dict[str, Any], with_state: bool = True) -> str:
    """One line for a :func:`run_status` row (a running one without its state with
    ``with_state=False``: the sweep's own progress lines)."""
    state = r["state"]
    if state in ("finished", "failed"):
        wall = f", {r['wall_s'] / 3600:.1f} h" if r.get("wall_s") else ""
        extra = f" ({r['reason']})" if r.get("reason") else \
            ("" if r.get("analyzed", True) else ", not analysed")
        return f"{r['run']}: {state} at step {r['step']}{wall}{extra}"
    if state in ("running", "stale", "stopped"):
        rate = (f", {r['steps_per_s']:.1f} steps/s, {r['eta_s'] / 3600:.1f} h left"
                if r.get("steps_per_s") and r.get("eta_s") is not None and state == "running"
                else "")
        ck = f"; last checkpoint at step {r['checkpoint']}" if r.get("checkpoint") else ""
        when = f" (as of {r['updated']})"
        if state == "stale":
            when = (f" (no note for {r['age_s'] / 60:.0f} min: its process "
                    + ("is gone)" if r.get("alive") is False else "is probably gone)"))
        elif r.get("alive"):
            when = (f" (as of {r['updated']}, {r['age_s'] / 60:.0f} min ago: slow, its process "
                    "alive)")
        head = f"{state}, " if with_state else ""
        return (f"{r['run']}: {head}{r['percent']:.1f} % (step {r['step']} of "
                f"{r['total']}, {r['phase']}){rate}{ck}{when}")
    if state == "checkpoint":
        return (f"{r['run']}: last checkpoint at step {r['checkpoint']} (no progress note: "
                "stopped, or made by a version without one)")
    return f"{r['run']}: nothing written yet"


def progress_lines(out_dir: str | Path, names: list[str]) -> list[str]:
    """One line per run of ``names`` under ``out_dir`` whose ``progress.json`` says it is
    running (:func:`run_status`): percent, step of total, phase, steps/s and the time left
    at that rate."""
    rows = (run_status(Path(out_dir) / name) for name in names)
    return [_status_text(r, with_state=False) for r in rows if r["state"] == "running"]


def _report_progress(out_dir: Path, names: list[str], every_s: float, done) -> None:
    """Print :func:`progress_lines` to stderr every ``every_s`` seconds until ``done``."""
    while not done.wait(every_s):
        stamp = time.strftime("%H:%M", time.localtime())
        for line in progress_lines(out_dir, names):
            print(f"[sweep {stamp}] {line}", file=sys.stderr, flush=True)


def sweep(scenes: list[str], out_dir: str | Path = "runs/sweep", scheduler: str | None = None,
          threads_per_run: int | None = None, extra: tuple[str, ...] = (),
          progress_every_s: float = 600.0, time_limit_s: float | None = None) -> list[dict]:
    """Run every scene; returns one result per scene (status done/skipped/stopped/not
    started/failed/invalid). Every ``progress_every_s`` seconds (0: never) one line per
    running run goes to stderr (:func:`progress_lines`). ``time_limit_s``: the sweep's wall
    time from this call (see the module docstring). Raises :class:`SweepError` before
    starting anything when :func:`check_sweep` finds a problem."""
    import threading

    from dask.distributed import Client, as_completed

    problems = check_sweep([str(s) for s in scenes], out_dir)
    if problems:
        raise SweepError(problems)
    deadline = None if time_limit_s is None else time.time() + float(time_limit_s)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = threads_per_run or min(2, os.cpu_count() or 1)
    cluster = None if scheduler else local_cluster(threads)
    client = Client(scheduler) if scheduler else Client(cluster)
    results = []
    names = []
    for sc in scenes:
        try:
            names.append(load_scene(str(sc)).name)
        except SceneError:
            pass
    done = threading.Event()
    if progress_every_s and progress_every_s > 0:
        threading.Thread(target=_report_progress, args=(out, names, progress_every_s, done),
                         daemon=True).start()
    try:
        futures = [client.submit(run_one, str(s), str(out), threads, tuple(extra), deadline,
                                 key=f"run-{Path(s).stem}-{i}", pure=False)
                   for i, s in enumerate(scenes)]
        for fut in as_completed(futures):
            try:
                r = fut.result()
            except Exception as exc:  # a worker died: report, keep going
                r = {"scene": fut.key, "status": "failed", "error": repr(exc)}
            results.append(r)
            print(json.dumps(r, default=str), flush=True)
    finally:
        done.set()
        client.close()
        if cluster is not None:
            cluster.close()
    (out / "sweep.json").write_text(json.dumps(results, indent=2, default=str))
    return results


def register(sub) -> None:
    p = sub.add_parser("sweep", help="run many scenes on a Dask cluster (skips finished runs)")
    p.add_argument("scenes", nargs="+", help="scene TOML files")
    p.add_argument("--scheduler", help="address of an existing dask scheduler (default: a "
                   "LocalCluster sized to this machine)")
    p.add_argument("--out", default="runs/sweep", help="folder for the runs (runs/sweep)")
    p.add_argument("--threads-per-run", type=int_arg("--threads-per-run", 1, 4096),
                   metavar="N", help="CPU threads per run (default 2)")
    p.add_argument("--steps", type=steps_arg("--steps"), metavar="N",
                   help="override every run's length in steps (>= 1)")
    p.add_argument("--status-every", type=float, default=600.0, metavar="S",
                   help="print each running run's progress every S seconds (600; 0: never)")
    p.add_argument("--time-limit", type=duration_arg("--time-limit"), metavar="DURATION",
                   help="the sweep's wall time (5400, 90m, 2h30m, 02:30:00): each run stops "
                        "at it with a checkpoint, none starts with less than "
                        f"{MIN_START_S:.0f} s left; exit {EXIT_TIME_LIMIT} when any run is "
                        "left unfinished; the next sweep goes on")
    p.set_defaults(func=cmd_sweep)
    q = sub.add_parser("status", help="where each run of a sweep folder stands (from its "
                       "files: summary, progress note, checkpoints)")
    q.add_argument("out", nargs="?", default="runs/sweep", help="the sweep's --out folder")
    q.add_argument("--json", action="store_true", help="one JSON list instead of lines")
    q.set_defaults(func=cmd_status)


def cmd_status(args) -> int:
    try:
        rows = sweep_status(args.out)
    except FileNotFoundError as exc:
        print(f"taichi-shock status: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows, default=str))
    else:
        for r in rows:
            print(_status_text(r))
        if not rows:
            print(f"{args.out}: no run folders")
    return 0


def cmd_sweep(args) -> int:
    bad = []
    for s in args.scenes:
        try:
            load_scene(s)
        except SceneError as exc:
            bad += [f"{exc.source}: {line}" for line in exc.problems]
    bad += [f"taichi-shock sweep: {line}" for line in check_sweep(args.scenes, args.out)]
    if bad:
        print("\n".join(bad), file=sys.stderr)
        return 2
    extra = ("--steps", str(args.steps)) if args.steps else ()
    try:
        results = sweep(args.scenes, args.out, args.scheduler, args.threads_per_run, extra,
                        progress_every_s=args.status_every, time_limit_s=args.time_limit)
    except SweepError as exc:  # the folders changed since the check above
        print("\n".join(f"taichi-shock sweep: {p}" for p in exc.problems), file=sys.stderr)
        return 2
    count = {k: sum(r["status"] == k for r in results)
             for k in ("failed", "stopped", "not started", "skipped")}
    print(json.dumps({"runs": len(results), **count}))
    if count["failed"]:
        return 1
    return EXIT_TIME_LIMIT if count["stopped"] or count["not started"] else 0
