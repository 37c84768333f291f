"""`taichi-shock sweep`: runs scenes on a Dask LocalCluster, reports failures without
stopping the others, and a second sweep skips finished runs and resumes interrupted ones."""

import json
import os
import socket
import subprocess
import sys
import time

import pytest
from test_run_cli import TINY

from taichi_shock.engine.backend import cuda_available
from taichi_shock.io.checkpoint import list_checkpoints
from taichi_shock.running.sweep import plan_run, sweep


def test_sweep_runs_skips_and_reports(tmp_path, monkeypatch):
    monkeypatch.setenv("TAICHI_SHOCK_CPUS", "0")  # not passed on: the runs go side by side
    a = tmp_path / "a.toml"
    a.write_text(TINY.replace('name = "tiny"', 'name = "a"').replace("steps = 120", "steps = 30")
                 .replace("[output]\n", "[output]\ncheckpoint_interval = 1000\n"))
    invalid = tmp_path / "bad.toml"
    invalid.write_text("[gas]\nphi0 = 0.9\n")
    scenes = [str(a), str(invalid)]
    if not cuda_available():  # a run that fails at run time: CUDA asked for, none here
        c = tmp_path / "c.toml"
        c.write_text(TINY.replace('name = "tiny"', 'name = "c"')
                     .replace("steps = 120", 'steps = 30\narch = "cuda"'))
        scenes.append(str(c))
    out = tmp_path / "runs"
    res = {r["scene"]: r for r in sweep(scenes, out, threads_per_run=1)}
    assert res["a"]["status"] == "done"
    summary = json.loads((out / "a" / "summary.json").read_text())
    assert summary["steps"] == 30
    if summary["arch"] == "cpu":  # threads_per_run reaches the run, which records it
        assert summary["cpu_threads"] == 1 and summary["cpus"] is None
    assert res[str(invalid)]["status"] == "invalid" and "gas.phi0" in res[str(invalid)]["error"]
    if "c" in res:
        assert res["c"]["status"] == "failed"
    again = {r["scene"]: r for r in sweep([str(a)], out, threads_per_run=1)}
    assert again["a"]["status"] == "skipped"
    # the scene file made longer: the finished run is resumed and lengthened
    a.write_text(a.read_text().replace("steps = 30", "steps = 40"))
    assert plan_run(str(a), out)[2] == ["--resume"]
    longer = sweep([str(a)], out, threads_per_run=1)[0]
    assert longer["status"] == "done" and longer["resumed"]
    assert json.loads((out / "a" / "summary.json").read_text())["steps"] == 40


def test_sweep_resumes_an_interrupted_run_from_its_checkpoints(tmp_path):
    from test_resume import CHECKPOINT_EVERY, SCENE, _kill_after_checkpoint

    from taichi_shock.running.scene import load_scene

    scene = tmp_path / "k.toml"
    scene.write_text(SCENE)
    out = tmp_path / "runs"
    run_dir = out / load_scene(str(scene)).name
    _kill_after_checkpoint(scene, run_dir, CHECKPOINT_EVERY, 0.0)  # SIGKILLed mid-run
    assert plan_run(str(scene), out)[2] == ["--resume"]
    again = sweep([str(scene)], out, threads_per_run=1)[0]
    assert again["status"] == "done" and again["resumed"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["steps"] == load_scene(str(scene)).numerics.steps


def test_local_cluster_survives_a_pause():
    """The sweep's scheduler never retires a worker for missed heartbeats (a sweep paused for
    hours would otherwise have its workers, and their runs, killed when it continues)."""
    from dask.distributed import Client

    from taichi_shock.running.sweep import local_cluster

    with local_cluster(os.cpu_count() or 1) as cluster, Client(cluster) as client:
        assert client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.worker_ttl) \
            is None
        # and it is quiet while the runs go: the workers got the settings (no profiler)
        assert set(client.run(_worker_profiles).values()) == {False}


def _worker_profiles():
    import dask

    return dask.config.get("distributed.worker.profile.enabled")


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")
def test_run_process_dies_with_its_worker(tmp_path):
    """A run started by a worker (TAICHI_SHOCK_PARENT_PID set) gets SIGTERM when the worker
    dies: no orphan keeps the run file locked against the next resume."""
    pid_file = tmp_path / "child.pid"
    child = ("import os, time\n"
             "from taichi_shock.running.signals import PARENT_ENV, die_with_parent\n"
             "die_with_parent(int(os.environ[PARENT_ENV]))\n"
             f"open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
             "time.sleep(60)\n")
    code = ("import os, subprocess, sys, time\n"
            "env = dict(os.environ, TAICHI_SHOCK_PARENT_PID=str(os.getpid()))\n"
            f"p = subprocess.Popen([sys.executable, '-c', {child!r}], env=env)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code])
    try:
        for _ in range(600):  # the child has asked for the signal, and says so
            if pid_file.exists() and pid_file.read_text():
                break
            time.sleep(0.05)
        child = int(pid_file.read_text())
        os.kill(child, 0)  # alive while its parent is
        parent.kill()
        parent.wait()
        for _ in range(100):
            try:
                os.kill(child, 0)
                with open(f"/proc/{child}/stat") as fh:
                    if fh.read().split(")")[-1].split()[0] == "Z":
                        break  # killed, waiting to be reaped by init
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            os.kill(child, 9)
            raise AssertionError("the child outlived its parent")
    finally:
        parent.kill()


def test_status_reads_each_run_folder(tmp_path, capsys):
    """`taichi-shock status OUT` says where each run stands from its files alone."""
    from taichi_shock.cli import main
    from taichi_shock.running.sweep import sweep_status

    out = tmp_path / "runs"

    def folder(name, **files):
        d = out / name
        (d / "checkpoints").mkdir(parents=True)
        (d / ".taichi_shock_run").write_text("{}")
        for k, v in files.items():
            (d / k.replace("_", ".")).write_text(json.dumps(v))
        return d

    folder("done", summary_json={"status": "finished", "steps": 120, "wall_s": 7200,
                                 "analyzed": True})
    folder("bad", summary_json={"status": "failed", "steps": 60, "reason": "blow-up"})
    note = {"state": "running", "step": 30, "total": 120, "percent": 25.0,
            "phase": "warm-up", "steps_per_s": 3.0, "eta_s": 30.0, "updated": "now"}
    folder("going", progress_json=note)
    here = {"pid": os.getpid(), "host": socket.gethostname()}
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for name, extra in (("gone", {}), ("slow", here), ("dead", {**here, "pid": dead.pid})):
        old = folder(name, progress_json={**note, **extra})
        os.utime(old / "progress.json", (time.time() - 3600, time.time() - 3600))
    folder("empty")
    (out / "notes").mkdir()  # not a run folder: left out
    rows = {r["run"]: r for r in sweep_status(out)}
    assert set(rows) == {"done", "bad", "going", "gone", "slow", "dead", "empty"}
    assert rows["done"]["state"] == "finished" and rows["bad"]["reason"] == "blow-up"
    assert rows["going"]["state"] == "running" and rows["gone"]["state"] == "stale"
    # an old note: its process asked on this host (alive: still running; gone: stale)
    assert rows["slow"]["state"] == "running" and rows["slow"]["alive"] is True
    assert rows["dead"]["state"] == "stale" and rows["dead"]["alive"] is False
    assert rows["empty"]["state"] == "empty"
    assert main(["status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "done: finished at step 120, 2.0 h" in text
    assert "going: running, 25.0 % (step 30 of 120, warm-up), 3.0 steps/s" in text
    assert "gone: stale" in text and "probably gone" in text
    assert "slow: running" in text and "its process alive" in text
    assert "dead: stale" in text and "its process is gone)" in text
    assert main(["status", str(tmp_path / "none")]) == 2


def test_a_sweeps_time_limit_stops_its_runs_resumably(tmp_path, monkeypatch):
    """With a deadline, a run gets ``--time-limit`` of what is left: a run that outlasts it
    ends "stopped" (exit 75, its checkpoint kept) and the next sweep resumes it; a run whose
    turn comes with less than MIN_START_S left is "not started"."""
    from test_resume import SCENE

    import taichi_shock.running.sweep as sw

    scene = tmp_path / "long.toml"
    scene.write_text(SCENE.replace("steps = 310", "steps = 4000"))
    out = tmp_path / "runs"
    late = sw.run_one(str(scene), str(out), 1, (), time.time() + sw.MIN_START_S - 1.0)
    assert late["status"] == "not started" and "time limit" in late["reason"]
    assert not (out / "resume-tiny").exists()
    monkeypatch.setattr(sw, "MIN_START_S", 0.0)  # run_one runs in this process here
    cut = sw.run_one(str(scene), str(out), 1, (), time.time() + 1.0)
    assert (cut["status"], cut["reason"], cut["returncode"]) == ("stopped", "time limit", 75)
    assert "--time-limit" in (out / "resume-tiny.log").read_text()
    stopped_at = list_checkpoints(out / "resume-tiny" / "checkpoints")[-1][0]
    assert stopped_at < 4000 and not (out / "resume-tiny" / "summary.json").exists()
    assert plan_run(str(scene), out)[2] == ["--resume"]
    done = sw.run_one(str(scene), str(out), 1)
    assert done["status"] == "done" and done["resumed"]
    assert json.loads((out / "resume-tiny" / "summary.json").read_text())["steps"] == 4000


def test_stopped_runs_are_not_failures():
    from taichi_shock.running.sweep import _stop_reason

    assert _stop_reason(75) == "time limit"
    assert _stop_reason(143) == _stop_reason(-15) == "SIGTERM"
    assert _stop_reason(130) == "SIGINT" and _stop_reason(129) == "SIGHUP"
    assert _stop_reason(0) is None and _stop_reason(1) is None and _stop_reason(137) is None
