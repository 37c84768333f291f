"""Faults and bad input: a blow-up stops the run (exit 1, no NaN written), folders that are
not run folders are never replaced, a sweep refuses duplicate names, a killed analysis
cannot spoil run.h5, a full disk ends the run with one line and a checkpoint that resumes,
and particle storage grows instead of overflowing."""

import hashlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest
from test_run_cli import TINY, run_cli

import taichi_shock.running.runner  # noqa: F401  (a broken import fails here, not skips)
from taichi_shock import cli
from taichi_shock.io.checkpoint import list_checkpoints, read_checkpoint
from taichi_shock.io.run_reader import read_run
from taichi_shock.running.runner import MARKER, RunFolderError, prepare_out_dir
from taichi_shock.running.sweep import check_sweep

CKPT = TINY.replace("snapshot_interval = 60", "snapshot_interval = 60\ncheckpoint_interval = 20")


def _stderr_lines(r):
    return [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("[Taichi]")]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("faults")
    scene = d / "tiny.toml"
    scene.write_text(CKPT)
    out = d / "out"
    r = run_cli(str(scene), "--out", str(out), "--arch", "cpu", "--no-progress")
    assert r.returncode == 0, r.stderr
    return scene, out


# ----------------------------------------------------------------------- blow-up
def test_time_step_far_too_large_stops_with_exit_1_and_no_nan(tmp_path):
    """dt set for impacts at 1e-5 m/s: about 60x the time step of the impacts met."""
    scene = tmp_path / "tiny.toml"
    scene.write_text(CKPT.replace("steps = 120", "steps = 400"))
    out = tmp_path / "out"
    r = run_cli(str(scene), "--out", str(out), "--arch", "cpu", "--no-progress",
                "--set", "numerics.impact_speed_m_s=1e-5",
                "--set", "numerics.dt_contact_fraction=0.2")
    assert r.returncode == 1, r.stderr
    err = "\n".join(_stderr_lines(r))
    assert "Traceback" not in err
    assert "step " in err and "particle id " in err and "dt = " in err, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "likely cause" in summary["reason"]
    assert summary["failure"]["pid"] >= 0
    assert summary["steps"] <= 32  # within two checks
    run = read_run(out)  # nothing from the bad state in the run file
    assert np.isfinite(run.samples.position).all() and np.isfinite(run.samples.velocity).all()
    for snap in run.snapshots.values():
        assert np.isfinite(snap["position"]).all() and np.isfinite(snap["velocity"]).all()
    assert all(s <= summary["steps"] for s in run.samples.step)
    for _, path in list_checkpoints(out / "checkpoints"):  # only good states checkpointed
        arrays, _ = read_checkpoint(path)
        assert np.isfinite(arrays["position"]).all() and np.isfinite(arrays["velocity"]).all()
    if summary["last_checkpoint"]:
        assert (out / summary["last_checkpoint"]["file"]).exists()
    # resuming it would only fail again: said so, exit 1
    r = run_cli(str(scene), "--out", str(out), "--resume", "--no-progress",
                "--set", "numerics.impact_speed_m_s=1e-5",
                "--set", "numerics.dt_contact_fraction=0.2")
    assert r.returncode == 1 and "stopped at step" in r.stderr


def test_normal_run_passes_the_health_check(finished_run):
    _, out = finished_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["health_checks"] >= 120 // 16
    assert (out / MARKER).is_file()


# ----------------------------------------------------------------------- folders
def test_overwrite_refuses_a_folder_that_is_not_a_run(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    r = run_cli(str(scene), "--out", str(out), "--overwrite", "--no-progress")
    assert r.returncode == 2, r.stderr
    assert "not a taichi_shock run folder" in r.stderr and "thesis.tex" in r.stderr
    assert (out / "thesis.tex").read_text() == "precious"
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]
    r = run_cli(str(scene), "--out", str(out), "--resume", "--no-progress")
    assert r.returncode == 2 and (out / "thesis.tex").exists()


def test_overwrite_replaces_a_run_folder(finished_run, tmp_path):
    _, out = finished_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    assert prepare_out_dir(copy, resume=False, overwrite=True) is False
    assert copy.is_dir() and not any(copy.iterdir())
    # a run folder made before the marker: recognised by its run.h5
    old = tmp_path / "old"
    shutil.copytree(out, old)
    (old / MARKER).unlink()
    assert prepare_out_dir(old, resume=True, overwrite=False) is True
    (old / "run.h5").write_bytes(b"not hdf5")
    with pytest.raises(RunFolderError, match="not a taichi_shock run folder"):
        prepare_out_dir(old, resume=False, overwrite=True)
    assert (old / "scene.toml").exists()


def test_sweep_refuses_duplicate_names_before_starting(tmp_path, capsys):
    a = tmp_path / "a.toml"
    b = tmp_path / "b.toml"
    a.write_text(TINY)
    b.write_text(TINY.replace("steps = 120", "steps = 60"))  # another scene, same name
    out = tmp_path / "runs"
    rc = cli.main(["sweep", str(a), str(b), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "'tiny'" in err and str(a) in err and str(b) in err
    assert not out.exists()  # nothing started
    assert check_sweep([str(a)], out) == []


def test_sweep_refuses_a_foreign_folder(tmp_path, capsys):
    a = tmp_path / "a.toml"
    a.write_text(TINY)
    (tmp_path / "runs" / "tiny").mkdir(parents=True)
    (tmp_path / "runs" / "tiny" / "notes.txt").write_text("keep")
    rc = cli.main(["sweep", str(a), "--out", str(tmp_path / "runs")])
    assert rc == 2 and "not a taichi_shock run folder" in capsys.readouterr().err
    assert (tmp_path / "runs" / "tiny" / "notes.txt").read_text() == "keep"


@pytest.mark.parametrize("argv,needle", [
    (["run", "--steps", "0"], "--steps"),
    (["run", "--steps", "-5"], "--steps"),
    (["sweep", "x.toml", "--steps", "0"], "--steps"),
    (["sweep", "x.toml", "--threads-per-run", "0"], "--threads-per-run"),
])
def test_bad_counts_exit_2_naming_the_option(argv, needle, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and needle in err and "[1, " in err
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------- analyze
KILL_ANALYZE = """
import os, signal, sys
import h5py
from taichi_shock.analysis.run_analysis import analyze
real = h5py.Group.create_dataset
calls = [0]
def dying(self, *a, **k):
    calls[0] += 1
    if calls[0] == 4:  # some statistics written, not all
        self.file.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return real(self, *a, **k)
h5py.Group.create_dataset = dying
analyze(sys.argv[1], plots=False)
"""


def test_analyze_killed_mid_write_leaves_run_h5_as_it_was(finished_run, tmp_path):
    _, out = finished_run
    run_dir = tmp_path / "run"
    shutil.copytree(out, run_dir)
    before = read_run(run_dir)
    assert "phi" in before.statistics  # analysed at the end of the run
    digest = hashlib.sha256((run_dir / "run.h5").read_bytes()).hexdigest()
    r = subprocess.run([sys.executable, "-c", KILL_ANALYZE, str(run_dir)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert hashlib.sha256((run_dir / "run.h5").read_bytes()).hexdigest() == digest
    after = read_run(run_dir)
    assert len(after.samples) == len(before.samples)
    np.testing.assert_array_equal(after.statistics["phi"], before.statistics["phi"])
    # the next analysis succeeds and clears the killed one's temporary file
    assert cli.main(["analyze", str(run_dir), "--no-plots"]) == 0
    assert not list(run_dir.glob(".run.h5.statistics-*"))
    assert "phi" in read_run(run_dir).statistics


# ----------------------------------------------------------------------- full disk
def _file_size_limit(nbytes):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return pre


def test_full_disk_one_line_exit_1_and_the_checkpoint_resumes(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(CKPT)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "taichi_shock.cli", "run", str(scene), "--out", str(out),
           "--arch", "cpu", "--no-progress"]
    # run.h5 cannot grow past 700 kB: the first sample (step 40) needs more
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                       preexec_fn=_file_size_limit(700_000))
    assert r.returncode == 1, r.stderr
    lines = _stderr_lines(r)
    assert len(lines) == 1, r.stderr
    assert "File too large" in lines[0] and "--resume" in lines[0]
    found = list_checkpoints(out / "checkpoints")
    assert found and found[-1][0] == 20
    read_checkpoint(found[-1][1])  # whole and intact
    assert not (out / "summary.json").exists()
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 120 and summary["status"] == "finished"
    assert list(read_run(out).samples.step) == [40, 80, 120]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_unwritable_folder_one_line_exit_1(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        r = run_cli(str(scene), "--out", str(ro / "out"), "--no-progress")
    finally:
        ro.chmod(0o700)
    assert r.returncode == 1 and len(_stderr_lines(r)) == 1, r.stderr


# ----------------------------------------------------------------------- capacity
def test_storage_grows_instead_of_overflowing(tmp_path, cpu64):
    import taichi_shock as ts
    from taichi_shock.running.simulation import Simulation

    (tmp_path / "tiny.toml").write_text(TINY)
    scene = ts.load_scene(tmp_path / "tiny.toml")
    sim = Simulation(scene, arch="cpu", precision="f64", capacity=40)
    sim.run(40)
    assert sim.capacity_grown >= 1 and sim.capacity >= sim.state.n > 40
    assert sim.ledger.active == sim.state.n_active
    pid = sim.snapshot(("pid",))["pid"]
    assert len(np.unique(pid)) == len(pid)
    arrays, meta = sim.state_dict()
    assert meta["capacity"] == sim.capacity
    again = Simulation(scene, arch="cpu", precision="f64", capacity=40)
    again.load_state_dict(arrays, meta)  # a resume grows to the saved capacity
    assert again.capacity == sim.capacity
    again.run(5)


def test_run_h5_has_the_format_attribute(finished_run):
    _, out = finished_run
    with h5py.File(out / "run.h5", "r") as f:
        assert f.attrs["format"] == "taichi_shock-run"
