"""`taichi-shock run`: refuses bad scenes and occupied folders before any work; summary keys."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

TINY = """
[scene]
name = "tiny"
[domain]
upstream_d = 8.0
downstream_d = 12.0
width_d = 5.0
[inflow]
batch_width_d = 3.0
mc_sweeps = 10
[numerics]
steps = 120
warmup_flow_throughs = 0.0
[voronoi]
interval = 20
[output]
stats_interval = 40
snapshot_interval = 60
progress = false
force_components = true
"""


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "taichi_shock.cli", "run", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    scene = d / "tiny.toml"
    scene.write_text(TINY)
    out = d / "out"
    r = run_cli(str(scene), "--out", str(out), "--arch", "cpu")
    assert r.returncode == 0, r.stderr
    return scene, out, r


def test_summary_and_json_line(tiny_run):
    scene, out, r = tiny_run
    line = json.loads(r.stdout.strip().splitlines()[-1])
    summary = json.loads((out / "summary.json").read_text())
    for key in ("steps", "inserted", "deleted", "active", "wall_s", "particle_steps_per_s",
                "voronoi_s"):
        assert key in summary and key in line
    assert summary["steps"] == 120
    assert summary["taichi_compile"] == "fast"  # the suite's compile mode (tests/conftest.py)
    assert summary["inserted"] - summary["deleted"] == summary["active"] > 0
    t = summary["timings"]
    assert t["wall_s"] >= t["dem_s"] + t["voronoi_s"] > 0  # the breakdown covers the phases
    # nested phases (a sample's full Voronoi refresh inside "observers") are not counted twice
    phases = sum(t[f"{p}_s"] for p in ("dem", "gas", "boundaries", "voronoi", "observers"))
    assert phases <= t["wall_s"] and t["other_s"] >= 0.0
    # inside the phases: the inflow's Monte Carlo (the initial fill, then part of
    # boundaries), the list builds
    assert t["inflow_s"] > 0.0 and t["inflow_batches"] >= 1
    assert t["inflow_mc_backend"] == "taichi" and t["list_builds"] >= 1
    assert t["voronoi_full_refreshes"] >= 1
    with h5py.File(out / "run.h5", "r") as f:
        assert list(f["samples/step"][: f["samples"].attrs["count"]]) == [40, 80, 120]
        led = f["ledger"]
        n = led.attrs["count"]
        assert np.all(led["inserted"][:n] - led["deleted"][:n] == led["active"][:n])
    assert (out / "scene.toml").exists()
    # each particle's force components in the outputs, for diagnosis
    from taichi_shock.io.run_reader import read_snapshot

    snap = read_snapshot(out / "run.h5")
    for k in ("f_qs", "f_pg", "f_iu", "f_contact"):
        assert snap[k].shape == snap["position"].shape and np.isfinite(snap[k]).all()
    behind = snap["position"][:, 0] > 1.0
    assert behind.any() and (snap["f_qs"][behind, 0] < 0).all()  # drag decelerates


def test_progress_file_and_the_sweep_status_line(tiny_run, tmp_path):
    """A run keeps RUN_DIR/progress.json (rewritten about once a minute, and at its end);
    a sweep prints one status line per run whose note says it is running."""
    from taichi_shock.running.sweep import progress_lines

    _, out, _ = tiny_run
    p = json.loads((out / "progress.json").read_text())
    assert p["state"] == "finished" and p["step"] == p["total"] == 120
    assert p["scene"] == "tiny" and p["percent"] == 100.0 and p["active"] > 0
    assert isinstance(p["pid"], int) and p["host"]  # status asks this process whether it lives
    assert progress_lines(out.parent, ["out"]) == []  # finished: no status line
    run = tmp_path / "r"
    run.mkdir()
    (run / "progress.json").write_text(json.dumps(
        {**p, "state": "running", "step": 30, "percent": 25.0, "steps_per_s": 3.0,
         "eta_s": 30.0, "phase": "warm-up"}))
    [line] = progress_lines(tmp_path, ["r", "missing"])
    assert line.startswith("r: 25.0 % (step 30 of 120, warm-up), 3.0 steps/s, 0.0 h left")


def test_existing_folder_refused(tiny_run, tmp_path):
    scene, out, _ = tiny_run
    before = sorted(p.name for p in out.iterdir())
    r = run_cli(str(scene), "--out", str(out))
    assert r.returncode == 2 and "--resume" in r.stderr and "--overwrite" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == before
    # a finished run resumed is reported as complete, not rerun
    r = run_cli(str(scene), "--out", str(out), "--resume")
    assert r.returncode == 0


def test_invalid_scene_refused_before_work(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("width_d = 5.0", "width_d = 5.0\nwidht = 3"))
    out = tmp_path / "never"
    r = run_cli(str(bad), "--out", str(out))
    assert r.returncode == 2 and "domain.widht" in r.stderr
    assert not out.exists()
    r = run_cli(str(bad.with_name("missing.toml")))
    assert r.returncode == 2 and "no such scene file" in r.stderr


def test_bad_time_limit_refused_before_work(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    out = tmp_path / "never"
    r = run_cli(str(scene), "--out", str(out), "--time-limit", "90x")
    assert r.returncode == 2 and "--time-limit" in r.stderr and "2h30m" in r.stderr
    assert not out.exists()


def test_set_override_validated(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    r = run_cli(str(scene), "--out", str(tmp_path / "o"), "--set", "particles.restitution=1.5")
    assert r.returncode == 2 and "particles.restitution" in r.stderr


def test_fresh_run_that_cannot_start_leaves_its_folder_empty(tmp_path, monkeypatch):
    """A bad backend setting, or an interrupt while the run is set up, leaves the folder as
    it was (empty), so the next `run` into it needs no --overwrite."""
    import taichi_shock as ts
    from taichi_shock.engine.backend import BackendError
    from taichi_shock.running.runner import run_scene
    from taichi_shock.running.simulation import Simulation

    (tmp_path / "tiny.toml").write_text(TINY)
    scene = ts.load_scene(tmp_path / "tiny.toml")
    out = tmp_path / "out"
    with monkeypatch.context() as m:
        m.setenv("TAICHI_SHOCK_THREADS", "0")
        with pytest.raises(BackendError, match="TAICHI_SHOCK_THREADS"):
            run_scene(scene, out, arch="cpu", progress=False, analyze=False)
    assert out.is_dir() and not any(out.iterdir())

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(Simulation, "initialise", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, out, arch="cpu", progress=False, analyze=False)
    assert not any(out.iterdir())


def test_bad_backend_setting_is_one_line(tmp_path, monkeypatch):
    (tmp_path / "tiny.toml").write_text(TINY)
    monkeypatch.setenv("TAICHI_SHOCK_THREADS", "0")
    r = run_cli(str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "out"), "--arch", "cpu")
    assert r.returncode == 2
    assert "taichi-shock run: TAICHI_SHOCK_THREADS must be an integer >= 1, got '0'" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU lists: Linux only")
@pytest.mark.parametrize("how", ["--cpus", "TAICHI_SHOCK_CPUS"])
def test_bad_cpu_list_is_one_line_and_writes_nothing(tmp_path, monkeypatch, how):
    """A CPU list naming a CPU this process may not use: exit 2, one line naming the
    option (or variable) and the CPUs allowed, and no run folder content."""
    (tmp_path / "tiny.toml").write_text(TINY)
    argv = [str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "out"), "--arch", "cpu"]
    if how == "--cpus":
        argv += ["--cpus", "4096"]
    else:
        monkeypatch.setenv("TAICHI_SHOCK_CPUS", "4096")
    r = run_cli(*argv)
    assert r.returncode == 2, r.stderr
    assert f"taichi-shock run: {how} must name CPUs among" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
