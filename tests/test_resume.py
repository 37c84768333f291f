"""Kill and resume: ``taichi-shock run`` killed with SIGKILL at two different moments and
resumed with ``--resume`` ends in the same particle state as an uninterrupted run (bitwise,
CPU, f64, same thread count), and its run file has no duplicated and no missing records.
A finished run resumed with a longer run length continues from its final checkpoint and
equals the longer run made in one go."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

# the package's own modules, imported plainly: a broken import fails, never skips
import taichi_shock.domain.inflow  # noqa: F401
import taichi_shock.engine.dem  # noqa: F401
import taichi_shock.physics.forces  # noqa: F401
import taichi_shock.running.runner  # noqa: F401
import taichi_shock.running.simulation  # noqa: F401
from taichi_shock.io.checkpoint import list_checkpoints
from taichi_shock.io.run_reader import read_run
from taichi_shock.running.runner import length_change
from taichi_shock.running.scene import load_scene

STEPS = 310  # not a multiple of the checkpoint interval: the run's last checkpoint is
# written at its end all the same
CHECKPOINT_EVERY = 60

SCENE = f"""
[scene]
name = "resume-tiny"
[domain]
upstream_d = 4.0
downstream_d = 8.0
width_d = 4.0
[numerics]
steps = {STEPS}
arch = "cpu"
precision = "f64"
seed = 7
warmup_flow_throughs = 0.0
[voronoi]
interval = 20
backend = "voro++"
[inflow]
batch_width_d = 2.0
mc_sweeps = 2
[output]
stats_interval = 20
snapshot_interval = 100
checkpoint_interval = {CHECKPOINT_EVERY}
progress = false
"""


def _env():
    env = dict(os.environ)
    env["TAICHI_SHOCK_THREADS"] = "2"  # the same thread count for every run
    env.pop("DISPLAY", None)
    return env


def _cmd(scene, out, *extra):
    return [sys.executable, "-m", "taichi_shock.cli", "run", str(scene), "--out", str(out),
            "--no-analyze", "--no-progress", *extra]


def _run_to_end(scene, out, *extra):
    r = subprocess.run(_cmd(scene, out, *extra), env=_env(), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]


def _kill_after_checkpoint(scene, out, min_step, delay_s, *extra):
    """Start a run, SIGKILL it ``delay_s`` after a checkpoint at >= ``min_step`` appears."""
    proc = subprocess.Popen(_cmd(scene, out, *extra), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    try:
        while True:
            steps = [s for s, _ in list_checkpoints(out / "checkpoints")]
            if steps and steps[-1] >= min_step:
                break
            if proc.poll() is not None:
                pytest.fail(f"run ended (rc {proc.returncode}) before its checkpoint at step "
                            f">= {min_step}: {proc.stderr.read()[-3000:]}")
            if time.monotonic() - t0 > 600:
                pytest.fail("no checkpoint after 600 s")
            time.sleep(0.005)
        time.sleep(delay_s)
        still_running = proc.poll() is None
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stderr.close()
    assert still_running, "the run had finished before it could be killed; lengthen STEPS"
    assert not (out / "summary.json").exists()
    return steps[-1]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: (its scene file, its folder)."""
    d = tmp_path_factory.mktemp("reference")
    scene = d / "tiny.toml"
    scene.write_text(SCENE)
    _run_to_end(scene, d / "run")
    return scene, d / "run"


def _assert_same_run(ref_dir, cut_dir, extra_snapshots=()):
    """``cut_dir`` holds the run of ``ref_dir`` bit for bit: snapshots (``cut_dir`` may hold
    ``extra_snapshots`` too), samples, ledger."""
    ref, cut = read_run(ref_dir), read_run(cut_dir)
    # the final particle state, bit for bit
    last = ref.snapshot_steps[-1]
    assert last == STEPS and list_checkpoints(ref_dir / "checkpoints")[-1][0] == STEPS
    assert cut.snapshot_steps == sorted(ref.snapshot_steps + list(extra_snapshots))
    for step in ref.snapshot_steps:
        for k in ("position", "velocity", "phi_v", "pid"):
            a, b = ref.snapshots[step][k], cut.snapshots[step][k]
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), (step, k)
        assert ref.snapshots[step]["time"] == cut.snapshots[step]["time"]
    # every sample once, in order, equal to the uninterrupted run's
    steps = list(cut.samples.step)
    assert steps == list(ref.samples.step) and len(set(steps)) == len(steps)
    assert steps == sorted(steps) and len(steps) >= STEPS // 20 - 1
    assert all(s % 20 == 0 for s in steps)
    np.testing.assert_array_equal(cut.samples.offset, ref.samples.offset)
    for k in ("position", "velocity", "phi_v"):
        assert getattr(cut.samples, k).tobytes() == getattr(ref.samples, k).tobytes(), k
    for k in ("step", "inserted", "deleted", "active"):
        np.testing.assert_array_equal(cut.ledger[k], ref.ledger[k])
    # the summary's run totals count every leg
    ss = [json.loads((d / "summary.json").read_text()) for d in (ref_dir, cut_dir)]
    assert ss[0]["steps"] == ss[1]["steps"] == STEPS and ss[0]["samples"] == ss[1]["samples"]
    ts = [s["timings"] for s in ss]
    for k in ("voronoi_calls", "voronoi_full_refreshes", "inflow_batches", "list_builds"):
        assert ts[0][k] == ts[1][k] > 0, (k, ts[0][k], ts[1][k])
    return steps


def test_killed_twice_and_resumed_equals_uninterrupted(tmp_path, reference):
    scene, ref_dir = reference
    cut_dir = tmp_path / "killed"
    first = _kill_after_checkpoint(scene, cut_dir, CHECKPOINT_EVERY, 0.0)
    second = _kill_after_checkpoint(scene, cut_dir, first + CHECKPOINT_EVERY, 0.05,
                                    "--resume")
    assert second > first
    _run_to_end(scene, cut_dir, "--resume")
    steps = _assert_same_run(ref_dir, cut_dir)
    assert steps[0] < first < second < steps[-1]


SHORT = 240
"""The first leg's length: a checkpoint and sample step of the reference (a checkpoint
compacts the slots and rebuilds the lists, and a sample refreshes the Voronoi cells: each is
part of the trajectory), not a snapshot step (the first leg's final snapshot is extra)."""


def test_finished_run_lengthened_equals_the_longer_run(tmp_path, reference):
    _, ref_dir = reference
    short = tmp_path / "short.toml"
    short.write_text(SCENE.replace(f"steps = {STEPS}", f"steps = {SHORT}"))
    run = tmp_path / "run"
    _run_to_end(short, run)
    assert json.loads((run / "summary.json").read_text())["steps"] == SHORT
    assert list_checkpoints(run / "checkpoints")[-1][0] == SHORT

    # the run's own scene, only the length changed: resumed, it continues from step SHORT
    r = subprocess.run(_cmd(run / "scene.toml", run, "--resume", "--set",
                            f"numerics.steps={STEPS}"), env=_env(), capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"from step {SHORT} to {STEPS}" in r.stderr
    _assert_same_run(ref_dir, run, extra_snapshots=[SHORT])
    assert load_scene(run / "scene.toml").numerics.steps == STEPS
    assert read_run(run).scene["numerics.steps"] == STEPS  # the run file's header too

    # done: the same command again does nothing, nor does the shorter scene
    for scene in (run / "scene.toml", short):
        r = subprocess.run(_cmd(scene, run, "--resume"), env=_env(), capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0 and "extending" not in r.stderr, r.stderr[-3000:]
        assert json.loads(r.stdout.splitlines()[-1])["steps"] == STEPS


def test_length_change_only_lets_the_run_length_grow(tmp_path):
    def scene(text):
        f = tmp_path / "s.toml"
        f.write_text(text)
        return load_scene(f)

    base = scene(SCENE)
    steps = f"steps = {STEPS}"
    assert length_change(base, scene(SCENE)) == "same"
    assert length_change(base, scene(SCENE.replace(steps, f"steps = {STEPS + 1}"))) == "longer"
    assert length_change(base, scene(SCENE.replace(steps, f"steps = {STEPS - 1}"))) == \
        "shorter"
    assert f"numerics.steps = {STEPS}" in length_change(
        base, scene(SCENE.replace(steps, "flow_throughs = 9.0")))
    # any other key: another scene, whatever the length
    assert length_change(base, scene(SCENE.replace("seed = 7", "seed = 8"))) is None
    assert length_change(base, scene(SCENE.replace("seed = 7", "seed = 8").replace(
        steps, f"steps = {STEPS + 1}"))) is None


def test_a_folder_whose_scene_is_no_longer_valid(tmp_path):
    """An older folder's scene.toml that no longer validates: finished, it is reported
    complete; unfinished, it is not resumed, and the error names the file."""
    from taichi_shock.running.runner import RunFolderError, run_scene, write_marker
    from taichi_shock.running.scene import loads_scene

    scene = loads_scene(SCENE)
    run = tmp_path / "old"
    run.mkdir()
    write_marker(run, scene)
    (run / "scene.toml").write_text("[numerics]\nno_such_key = 1\n")
    with pytest.raises(RunFolderError, match="scene.toml is not a valid scene any more"):
        run_scene(scene, run, resume=True)
    (run / "summary.json").write_text(json.dumps({"status": "finished", "steps": 5}))
    assert run_scene(scene, run, resume=True)["already_complete"] is True


def test_an_unfinished_run_ends_at_a_shorter_length(tmp_path):
    """Resumed with a shorter length than its scene's, a stopped run ends there, unless it
    has passed it."""
    from taichi_shock.running.runner import RunFolderError, run_scene
    from taichi_shock.running.scene import loads_scene

    scene = loads_scene(SCENE)
    run = tmp_path / "run"
    first = run_scene(scene, run, analyze=False, progress=False, stop_after=130)
    assert first["finished"] is False  # its last checkpoint: step 120
    with pytest.raises(RunFolderError, match="at step 120 already, past the 100 steps"):
        run_scene(loads_scene(SCENE.replace(f"steps = {STEPS}", "steps = 100")), run,
                  resume=True, analyze=False, progress=False)
    shorter = loads_scene(SCENE.replace(f"steps = {STEPS}", "steps = 200"))
    done = run_scene(shorter, run, resume=True, analyze=False, progress=False)
    assert done["status"] == "finished" and done["steps"] == 200
    assert load_scene(run / "scene.toml").numerics.steps == 200


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_stop_requests_catch_the_stop_signals_once(capsys):
    """Inside the runner's loop a stop signal only sets a flag; Ctrl-C twice interrupts at
    once, a repeated SIGTERM or SIGHUP does not; outside, the handlers are as before."""
    from taichi_shock.running.signals import StopRequests

    # Python's own Ctrl-C handler, whatever the test process inherited (a worker may ignore it)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _stop_requests_catch_the_stop_signals_once(capsys, StopRequests)
    finally:
        signal.signal(signal.SIGINT, inherited)


def _stop_requests_catch_the_stop_signals_once(capsys, StopRequests):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with StopRequests() as stop:
        signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGHUP)
        assert stop.signum == signal.SIGTERM
    assert "SIGTERM received: stopping at the end of this step" in capsys.readouterr().err
    with StopRequests() as stop:
        signal.raise_signal(signal.SIGINT)
        assert stop.signum == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert {s: signal.getsignal(s) for s in before} == before


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_the_run_command_exits_with_128_plus_the_signal_outside_the_loop():
    """Around the runner's loop (``taichi-shock run``), SIGTERM and SIGHUP raise SystemExit(128 +
    signal), so a SIGTERM repeated after the loop stopped, or one during the analysis, ends the
    command with the status a stop in the loop gives, its files closed."""
    from taichi_shock.running.signals import StopRequests, exit_on_stop_signals

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP)}
    with exit_on_stop_signals():
        with StopRequests() as stop:
            signal.raise_signal(signal.SIGTERM)
        assert stop.signum == signal.SIGTERM
        with pytest.raises(SystemExit) as exc:
            signal.raise_signal(signal.SIGTERM)  # the repeat, after the loop
        assert exc.value.code == 128 + signal.SIGTERM
        with pytest.raises(SystemExit) as exc:
            signal.raise_signal(signal.SIGHUP)
        assert exc.value.code == 128 + signal.SIGHUP
    assert {s: signal.getsignal(s) for s in before} == before


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("sig", [signal.SIGTERM])
def test_stop_signal_checkpoints_the_step_and_resume_finishes(tmp_path, reference, sig):
    """SIGTERM (a batch system's warning before its kill; twice here; SIGINT and SIGHUP take
    the same path) ends the run at the next step boundary with a checkpoint of that step: exit 128 +
    signal, no summary, and --resume finishes it with every sample once. (The extra
    checkpoint compacts the slots, so the continued run equals the uninterrupted one to
    rounding, not bitwise.)"""
    scene, ref_dir = reference
    cut = tmp_path / "stopped"
    proc = subprocess.Popen(_cmd(scene, cut), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not [s for s, _ in list_checkpoints(cut / "checkpoints")]:
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            assert time.monotonic() - t0 < 600
            time.sleep(0.005)
        os.kill(proc.pid, sig)
        if sig == signal.SIGTERM:  # a repeated SIGTERM changes nothing
            time.sleep(0.05)
            os.kill(proc.pid, sig)
        err = proc.communicate(timeout=300)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal reached it")
    assert proc.returncode == 128 + sig, err[-3000:]
    assert f"stopped by {signal.Signals(sig).name} at step" in err and "--resume" in err
    stopped_at = int(err.split(" at step ")[1].split(";")[0])
    assert CHECKPOINT_EVERY <= stopped_at < STEPS
    assert list_checkpoints(cut / "checkpoints")[-1][0] == stopped_at
    assert not (cut / "summary.json").exists()
    part = read_run(cut)  # the run file was flushed and closed: it reads to the stop
    assert list(part.samples.step) == [s for s in read_run(ref_dir).samples.step
                                       if s <= stopped_at]
    _run_to_end(scene, cut, "--resume")
    ref, done = read_run(ref_dir), read_run(cut)
    assert list(done.samples.step) == list(ref.samples.step)
    np.testing.assert_array_equal(done.ledger["step"], ref.ledger["step"])
    assert json.loads((cut / "summary.json").read_text())["steps"] == STEPS


def test_time_limit_checkpoints_the_step_and_resume_finishes(tmp_path, reference, monkeypatch):
    """Once ``time_limit_s`` has passed (``--time-limit``), the run stops before its next step
    as at a stop signal: a checkpoint of the step it is at, no summary, ``RunInterrupted``
    with the time limit as its reason and exit status 75; ``resume`` finishes it with every
    sample once. The runner's clock is replaced by one that advances a second a step, so the
    stop falls on a known step."""
    import types

    import taichi_shock.running.runner as runner
    from taichi_shock.running.simulation import Simulation

    clock = [0.0]
    monkeypatch.setattr(runner, "time", types.SimpleNamespace(
        monotonic=lambda: clock[0], time=time.time, strftime=time.strftime, gmtime=time.gmtime,
        perf_counter=time.perf_counter))
    step = Simulation.step

    def one_second_a_step(self, *args, **kwargs):
        clock[0] += 1.0
        return step(self, *args, **kwargs)

    monkeypatch.setattr(Simulation, "step", one_second_a_step)
    scene_file, ref_dir = reference
    scene = load_scene(str(scene_file))
    cut = tmp_path / "limited"
    with pytest.raises(runner.RunInterrupted) as exc:
        runner.run_scene(scene, cut, progress=False, analyze=False, time_limit_s=100.5)
    stop = exc.value
    assert (stop.reason, stop.signum, stop.exit_status) == ("time limit", None, 75)
    assert stop.step == 101 and "at its time limit at step 101" in str(stop)
    assert list_checkpoints(cut / "checkpoints")[-1][0] == 101 == stop.step
    assert stop.checkpoint == list_checkpoints(cut / "checkpoints")[-1][1]
    assert not (cut / "summary.json").exists()
    assert json.loads((cut / "progress.json").read_text())["state"] == "stopped"
    monkeypatch.undo()
    summary = runner.run_scene(scene, cut, resume=True, progress=False, analyze=False)
    assert summary["steps"] == STEPS
    assert list(read_run(cut).samples.step) == list(read_run(ref_dir).samples.step)


@pytest.mark.parametrize("bad", [0, -5.0, float("nan"), float("inf"), True, "90m"])
def test_time_limit_must_be_positive_seconds(tmp_path, bad):
    from taichi_shock.running.runner import run_scene

    with pytest.raises(ValueError, match="time_limit_s must be a number of seconds"):
        run_scene(load_scene(None), tmp_path / "run", time_limit_s=bad)
    assert not (tmp_path / "run").exists()


def test_durations_parse_as_a_batch_system_writes_them():
    from taichi_shock.running.runner import parse_duration

    good = {"5400": 5400, "90m": 5400, "2h30m": 9000, "1d12h": 129600, "45s": 45,
            "1.5h": 5400, "02:30:00": 9000, "1-00:00:01": 86401, "05:30": 330, " 2H ": 7200}
    assert {t: parse_duration(t) for t in good} == good
    for bad in ("", "abc", "2x", "-5", "1e9", "h", "m30", "1:2:3:4"):
        with pytest.raises(ValueError, match="expected a duration such as"):
            parse_duration(bad)
    for bad in ("0", "0s", "00:00:00", "5000d"):
        with pytest.raises(ValueError, match=r"must be a duration in \(0, 1e\+08\] s"):
            parse_duration(bad)
