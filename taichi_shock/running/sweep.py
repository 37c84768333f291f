"""Many scenes on a Dask cluster: the ``taichi-shock sweep`` command and its Python API.

    from taichi_shock.running.sweep import sweep
    results = sweep(["scenes/case1_reduced_e0.4.toml", "scenes/case1_reduced_e1.0.toml"],
                    out_dir="runs/sweep")

Each scene runs in its own folder ``OUT/<scene name>`` as a separate ``taichi-shock run``
process (a crash of one run cannot take a worker, or the others, down). Running the same
sweep again skips finished runs (their ``summary.json`` exists), resumes interrupted ones
from their latest checkpoint, and restarts those that never wrote one. With no scheduler
address, a ``LocalCluster`` sized to this machine is started (one worker per
``threads_per_run`` cores).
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
from taichi_shock.running.scene import SceneError, load_scene


def plan_run(scene_path: str, out_dir: Path) -> tuple[str, Path, list[str]]:
    """(name, run folder, extra CLI flags) for one scene: skip, resume, overwrite or new."""
    scene = load_scene(scene_path)
    run_dir = out_dir / scene.name
    if (run_dir / "summary.json").exists():
        return scene.name, run_dir, ["SKIP"]
    if list_checkpoints(run_dir / "checkpoints"):
        return scene.name, run_dir, ["--resume"]
    if run_dir.exists() and any(run_dir.iterdir()):
        return scene.name, run_dir, ["--overwrite"]
    return scene.name, run_dir, []


def run_one(scene_path: str, out_dir: str, threads: int | None = None,
            extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run (or skip/resume) one scene in a subprocess; never raises for a failed run."""
    out = Path(out_dir)
    try:
        name, run_dir, flags = plan_run(scene_path, out)
    except SceneError as exc:
        return {"scene": scene_path, "status": "invalid", "error": "; ".join(exc.problems)}
    if flags == ["SKIP"]:
        summary = json.loads((run_dir / "summary.json").read_text())
        return {"scene": name, "status": "skipped", "out_dir": str(run_dir),
                "wall_s": summary.get("wall_s")}
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "taichi_shock.cli", "run", scene_path, "--out", str(run_dir),
           "--no-progress", *flags, *extra]
    env = dict(os.environ)
    # runs go side by side: one CPU list for all of them would stack them on those CPUs
    # (and pinning concurrent runs each to its own bought nothing, docs/performance.md)
    env.pop("TAICHI_SHOCK_CPUS", None)
    if threads:
        env["TAICHI_SHOCK_THREADS"] = str(threads)
    t0 = time.perf_counter()
    log = run_dir.parent / f"{name}.log"
    with open(log, "a", encoding="utf-8") as fh:
        fh.write(f"$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=fh, text=True, env=env)
    status = "done" if proc.returncode == 0 else "failed"
    res = {"scene": name, "status": status, "returncode": proc.returncode,
           "out_dir": str(run_dir), "wall_s": time.perf_counter() - t0, "log": str(log),
           "resumed": "--resume" in flags}
    if proc.returncode == 0 and proc.stdout.strip():
        try:
            res["summary"] = json.loads(proc.stdout.strip().splitlines()[-1])
        except json.JSONDecodeError:
            pass
    return res


def local_cluster(threads_per_run: int):
    from dask.distributed import LocalCluster

    n = max(1, (os.cpu_count() or 1) // max(1, threads_per_run))
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                        dashboard_address=None)


def sweep(scenes: list[str], out_dir: str | Path = "runs/sweep", scheduler: str | None = None,
          threads_per_run: int | None = None, extra: tuple[str, ...] = ()) -> list[dict]:
    """Run every scene; returns one result per scene (status done/skipped/failed/invalid)."""
    from dask.distributed import Client, as_completed

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = threads_per_run or min(2, os.cpu_count() or 1)
    cluster = None if scheduler else local_cluster(threads)
    client = Client(scheduler) if scheduler else Client(cluster)
    results = []
    try:
        futures = [client.submit(run_one, str(s), str(out), threads, tuple(extra),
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
    p.add_argument("--threads-per-run", type=int, help="CPU threads per run (default 2)")
    p.add_argument("--steps", type=int, help="override every run's length in steps")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    bad = []
    for s in args.scenes:
        try:
            load_scene(s)
        except SceneError as exc:
            bad += [f"{exc.source}: {line}" for line in exc.problems]
    if bad:
        print("\n".join(bad), file=sys.stderr)
        return 2
    extra = ("--steps", str(args.steps)) if args.steps else ()
    results = sweep(args.scenes, args.out, args.scheduler, args.threads_per_run, extra)
    failed = [r for r in results if r["status"] == "failed"]
    print(json.dumps({"runs": len(results), "failed": len(failed),
                      "skipped": sum(r["status"] == "skipped" for r in results)}))
    return 1 if failed else 0
