"""`taichi-shock bench` / `collide` command contracts, the LIGGGHTS bench tool and the
scaling tool (tiny)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import requires_liggghts

from taichi_shock.cli import main


def _json_out(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_bench_json(arch, capsys):
    assert main(["bench", "--particles", "300", "--steps", "30", "--warmup", "2",
                 "--arch", arch, "--json"]) == 0
    r = _json_out(capsys)
    assert r["particles"] == 300 and r["steps"] == 30 and r["arch"] == arch
    assert r["particle_steps_per_s"] > 0
    assert r["contacts_per_particle"] >= 0
    assert 0 < r["bytes_per_particle"] < 1024
    assert abs(r["phi"] - 0.30) < 1e-12
    assert r["taichi_compile"] == "fast"  # the suite's compile mode (tests/conftest.py)


def test_collide_json(arch, capsys):
    assert main(["collide", "--e", "0.7", "--speed", "1", "--arch", arch, "--json"]) == 0
    r = _json_out(capsys)
    assert abs(r["e_eff"] - 0.7) < 0.01
    assert 0.9 < r["contact_time_s"] / r["hertz_contact_time_s"] < 1.1
    assert 0 < r["max_overlap_d"] < 0.01


def test_bad_arguments_exit_2(capsys):
    assert main(["collide", "--e", "1.5", "--speed", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--e must be in (0, 1] (the target restitution), got 1.5" in err
    assert "--speed must be > 0 (m/s), got -1" in err
    assert main(["bench", "--phi", "0.9"]) == 2


@requires_liggghts
def test_liggghts_bench_tool_runs(cpu64, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import liggghts_bench

    assert liggghts_bench.main(["--particles", "300", "--steps", "20", "--warmup", "2",
                                "--ranks", "1", "--repeat", "2", "--json"]) == 0
    r = _json_out(capsys)
    assert len(r["rows"]) == 2  # taichi_shock (2 threads), LIGGGHTS 1 rank
    ours, peer = r["rows"]
    for row in r["rows"]:  # the median and the best of the two rounds
        rates = row["per_round_particle_steps_per_s"]
        assert row["rounds"] == 2 and len(rates) == 2 and min(rates) > 0
        assert row["particle_steps_per_s"] == pytest.approx(sum(rates) / 2)
        assert row["best_particle_steps_per_s"] == max(rates)
    assert peer["dangerous_builds"] == 0
    # the ratio: the median of the rounds' ratios, each round's runs paired
    paired = [a / b for a, b in zip(ours["per_round_particle_steps_per_s"],
                                    peer["per_round_particle_steps_per_s"], strict=True)]
    assert r["ratio_taichi_over"][peer["code"]] == pytest.approx(sum(paired) / 2)
    # one LIGGGHTS setting on 1 rank: the fastest of its rank count
    assert r["ratio_over_fastest_setting"] == {
        "1": {"code": peer["code"], "ratio": pytest.approx(sum(paired) / 2)}}


def test_liggghts_bench_tool_rejects_no_rounds(capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import liggghts_bench

    assert liggghts_bench.main(["--repeat", "0"]) == 2
    assert "--repeat must be >= 1, got 0" in capsys.readouterr().err


def test_scaling_tool_interleaved_rounds(cpu64, capsys):
    """``tools/dem_scaling.py --interleave``: whole pieces, every round restarted from the
    same state: the pooled kernel is deterministic, so every round ends where the first
    did, bit for bit (the inelastic gas, run on, would go on cooling)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import dem_scaling

    assert dem_scaling.main(["--sizes", "300", "600", "--repeat", "2", "--work", "1000",
                             "--interleave", "64", "--json"]) == 0
    r = _json_out(capsys)
    assert [row["particles"] for row in r["rows"]] == [300, 600]
    for row in r["rows"]:
        assert row["steps"] == 512 and row["rounds"] == 2 and row["piece_steps"] == 64
        first, second = row["rebuilds_per_round"]
        assert first > 0 and second == first
        first, second = row["end_kinetic_per_round"]
        assert first > 0 and second == first
        assert row["ns_per_particle_step"] > 0
        # the hypervisor's share of the pieces' CPU time (/proc/stat's jiffies, 1/100 s:
        # pieces this short may see no tick at all)
        assert 0 <= row["steal_jiffies"] <= row["jiffies"]
        if row["jiffies"] > 0:
            assert row["steal_share"] == row["steal_jiffies"] / row["jiffies"]
        else:
            assert row["steal_share"] is None
    assert r["spread"] >= 0
    # every piece listed in order: 8 a size and round, the sizes alternating, each round
    # starting afresh; its builds add up to the rounds'
    log = r["pieces"]
    assert len(log) == 2 * 2 * 8
    for row in r["rows"]:
        mine = [q for q in log if q["particles"] == row["particles"]]
        assert len(mine) == 16 and all(q["ns_per_particle_step"] > 0 for q in mine)
        assert [sum(q["rebuilds"] for q in mine if q["round"] == k)
                for k in (0, 1)] == row["rebuilds_per_round"]
    for k in (0, 1):
        rnd = [q for q in log if q["round"] == k]
        assert rnd[0]["after"] is None
        assert [q["after"] for q in rnd[1:]] == [q["particles"] for q in rnd[:-1]]
        assert {q["particles"] for q in rnd} == {300, 600}


@pytest.mark.parametrize("command", [["collide", "--e", "0.7", "--speed", "1"],
                                     ["bench", "--particles", "2000", "--steps", "20"]],
                         ids=["collide", "bench"])
def test_json_stdout_is_one_object(command):
    """With --json the whole stdout is one JSON object (Taichi's own start-up lines go to
    stderr), so it pipes into jq or json.load as it is."""
    r = subprocess.run([sys.executable, "-m", "taichi_shock.cli", *command, "--arch", "cpu",
                        "--json"], capture_output=True, text=True, timeout=600,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert isinstance(json.loads(r.stdout), dict), r.stdout


@pytest.mark.parametrize("argv, message", [
    (["--particles", "10"], "--particles must be >= 21 at --phi 0.3 and --skin 0.1"),
    (["--phi", "0.9"], "--phi must be in (0, 0.5)"),
    (["--skin", "0"], "--skin must be > 0"),
    (["--steps", "0"], "--steps must be >= 1, got 0"),
    (["--threads", "0"], "--threads must be >= 1, got 0"),
    (["--cpus", "zero"], "--cpus must be a CPU list such as '0' or '0-1'"),
])
def test_bench_rejects_bad_options(argv, message, capsys):
    """Exit 2 before Taichi starts, one line naming the option and its range (a thread
    count of 0 used to abort inside Taichi's C++)."""
    assert main(["bench", *argv]) == 2
    assert message in capsys.readouterr().err


def test_init_taichi_rejects_zero_threads(monkeypatch):
    from taichi_shock.engine.backend import init_taichi

    with pytest.raises(ValueError, match="threads must be >= 1"):
        init_taichi("cpu", "f64", threads=0)
    monkeypatch.setenv("TAICHI_SHOCK_THREADS", "two")
    with pytest.raises(ValueError, match="TAICHI_SHOCK_THREADS must be an integer"):
        init_taichi("cpu", "f64")


def _thread_cpus() -> dict[int, set[int]]:
    """Each thread of this process and the CPUs it may run on (Linux)."""
    from taichi_shock.engine.backend import cpu_list

    out = {}
    for task in Path("/proc/self/task").iterdir():
        for line in (task / "status").read_text().splitlines():
            if line.startswith("Cpus_allowed_list:"):
                out[int(task.name)] = cpu_list(line.split(":")[1])
    return out


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
def test_init_taichi_pins_its_thread_pool_and_restores(monkeypatch):
    """``cpus`` / TAICHI_SHOCK_CPUS: the calling thread and the thread pool ti.init starts
    run on those CPUs only, the thread count defaults to their number, and a later init
    without them gives the calling thread its CPUs back. Bad lists are refused with the
    variable's name and the CPUs allowed."""
    import taichi as ti

    from taichi_shock.engine.backend import BackendError, cpu_settings, init_taichi

    before = os.sched_getaffinity(0)
    last = max(before)
    threads_before = set(_thread_cpus())
    try:
        init_taichi("cpu", "f64", cpus=[last])
        assert os.sched_getaffinity(0) == {last}
        assert cpu_settings() == {"cpu_threads": 1, "cpus": [last]}
        x = ti.field(ti.f64, 4096)

        @ti.kernel
        def fill():
            for i in x:
                x[i] = i

        fill()  # the pool's threads exist and ran
        assert x.to_numpy().sum() == 4095 * 4096 / 2
        new = {t: c for t, c in _thread_cpus().items() if t not in threads_before}
        assert new and all(c == {last} for c in new.values()), new
        init_taichi("cpu", "f64")
        assert os.sched_getaffinity(0) == before
        assert cpu_settings()["cpus"] is None
        monkeypatch.setenv("TAICHI_SHOCK_CPUS", f"{last}")
        init_taichi("cpu", "f64")
        assert os.sched_getaffinity(0) == {last}
        for raw, message in (("x", "TAICHI_SHOCK_CPUS must be a CPU list"),
                             ("1-0", "TAICHI_SHOCK_CPUS must be a CPU list"),
                             (str(last + 4096), "must name CPUs among")):
            monkeypatch.setenv("TAICHI_SHOCK_CPUS", raw)
            with pytest.raises(BackendError, match=message):
                init_taichi("cpu", "f64")
    finally:
        monkeypatch.delenv("TAICHI_SHOCK_CPUS", raising=False)
        init_taichi("cpu", "f64")
    assert os.sched_getaffinity(0) == before


def test_gpu_chunk_sweep_tool(arch, capsys):
    """``tools/gpu_chunk_sweep.py``: one row per chunk length, the same end state for all
    (the chunks only group the displacement bounds). On a GPU the lengths are really used."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import gpu_chunk_sweep

    assert gpu_chunk_sweep.main(["--particles", "2000", "--steps", "30", "--chunks", "4",
                                 "32", "--arch", arch, "--json"]) == 0
    r = _json_out(capsys)
    assert [row["chunk"] for row in r["rows"]] == [4, 32]
    assert all(row["end_state_equals_first"] and row["particle_steps_per_s"] > 0
               for row in r["rows"])
    if arch == "cuda":
        assert [row["slots_per_chunk"] for row in r["rows"]] == [4, 32]


DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "taichi_shock" / "scenes" / "default.toml"


def test_bench_scene_times_the_shock_step_by_phase(capsys):
    assert main(["bench", "--scene", str(DEFAULT_SCENE), "--steps", "20", "--warmup", "2",
                 "--arch", "cpu", "--json"]) == 0
    r = _json_out(capsys)
    assert r["steps"] == 20 and r["particles_mean"] > 100 and r["arch"] == "cpu"
    assert set(r["phases"]) == {"dem", "gas", "boundaries", "voronoi", "observers", "other"}
    assert sum(v["s"] for v in r["phases"].values()) == pytest.approx(r["wall_s"])
    # the gas laws run in the DEM phase's force pass
    assert r["gas_in_dem_phase"] and r["phases"]["gas"]["s"] == 0.0
    assert r["phases"]["dem"]["s"] > 0
    # the DEM phase is a part of the step: its own rate is the higher one
    assert r["dem_particle_steps_per_s"] > r["particle_steps_per_s"] > 0
    assert r["voronoi_fallback"] is None and "not formed" in r["bed"]


def test_bench_scene_variants_side_by_side(capsys):
    """``--variants``: each form of the step on the same bed, interleaved rounds; ratios to
    the first, and the gas laws' cost in the fused pass (fused - no-gas)."""
    assert main(["bench", "--scene", str(DEFAULT_SCENE), "--variants", "fused", "reference",
                 "no-gas", "--steps", "5", "--rounds", "2", "--warmup", "2", "--arch", "cpu",
                 "--json"]) == 0
    r = _json_out(capsys)
    assert list(r["variants"]) == ["fused", "reference", "no-gas"] and r["rounds"] == 2
    assert r["variants"]["fused"]["ratio_to_fused"] == 1.0
    for v in r["variants"].values():
        assert len(v["rounds_ms"]) == 2 and v["ms_per_step"] > 0 and v["particles_mean"] > 100
    assert "gas_ms_per_step_in_fused_pass" in r
    assert main(["bench", "--scene", str(DEFAULT_SCENE), "--variants", "fast"]) == 2
    assert "--variants: unknown fast" in capsys.readouterr().err


def test_bench_scene_rejects_bad_options(capsys):
    assert main(["bench", "--checkpoint", "nowhere.tsck"]) == 2
    err = capsys.readouterr().err
    assert "--checkpoint needs --scene" in err and "no such file: nowhere.tsck" in err


def test_liggghts_bed_data_file(tmp_path):
    """The shock bed in a LIGGGHTS data file: SI positions and velocities, y/z periodic."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import liggghts_run_bench

    from taichi_shock.physics.units import nondimensionalize
    from taichi_shock.running.scene import load_scene

    scene = load_scene(DEFAULT_SCENE)
    params = nondimensionalize(scene)
    rng = np.random.default_rng(0)
    x = rng.uniform(-5, 5, (7, 3))
    v = rng.normal(size=(7, 3))
    bed = liggghts_run_bench._Bed(x, v, scene, params)
    liggghts_run_bench.write_bed_data(tmp_path / "bed.data", bed)
    text = (tmp_path / "bed.data").read_text()
    assert "7 atoms" in text
    atoms = np.loadtxt(text.split("Atoms\n\n")[1].split("\n\nVelocities")[0].splitlines())
    vel = np.loadtxt(text.split("Velocities\n\n")[1].splitlines())
    np.testing.assert_allclose(atoms[:, 4:7], x * params.scales.length_m, rtol=1e-15)
    np.testing.assert_allclose(vel[:, 1:4], v * params.scales.velocity_m_s, rtol=1e-15)
    w = params.width * params.scales.length_m
    assert f"{-w / 2!r} {w / 2!r} ylo yhi" in text


@requires_liggghts
def test_liggghts_run_bench_tool(capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import liggghts_run_bench

    assert liggghts_run_bench.main(["--scene", str(DEFAULT_SCENE), "--steps", "20",
                                    "--warmup", "2", "--ranks", "1", "--repeat", "2",
                                    "--json"]) == 0
    r = _json_out(capsys)
    assert len(r["rounds"]) == 2
    for row in r["rounds"]:
        assert row["liggghts_1"] > 0 and row["taichi_shock_dem"] > 0
        assert row["ratio_1"] == pytest.approx(row["taichi_shock_dem"] / row["liggghts_1"])
        # the fastest of LIGGGHTS' settings is the reference
        assert len(row["liggghts_1_all"]) == len(liggghts_run_bench.SETTINGS)
        assert row["liggghts_1"] == max(row["liggghts_1_all"].values())
    assert r["median_ratio"]["1"] > 0


def test_dem_parts_tool(tmp_path, capsys):
    """tools/dem_parts.py on the default scene's fill: every part timed, the counts that set
    the costs consistent with the list, the gas laws' share the difference of the passes."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import dem_parts

    out = tmp_path / "parts.json"
    assert dem_parts.main(["--scene", str(DEFAULT_SCENE), "--form-steps", "20", "--repeat", "2",
                           "--dense-from", "20", "--dilute-below", "0", "--laws",
                           "--law-launches", "--json", str(out)]) == 0
    assert "force pass, contacts + gas laws" in capsys.readouterr().out
    r = json.loads(out.read_text())
    ms = r["ms"]
    for k in ("sort (plain kernels)", "rows (plain kernels)", "finish (plain kernels)",
              "list build (as runs take it)", "force pass, contacts + gas laws",
              "kick-drift (zero dt)", "force pass, contacts alone"):
        assert ms[k] > 0, k
    assert ms["gas laws in the pass (difference)"] == pytest.approx(
        ms["force pass, contacts + gas laws"] - ms["force pass, contacts alone"])
    for law in dem_parts.LAWS:  # the default scene has all three
        assert f"{law} alone in the pass (difference)" in ms, law
    launches = r["law_launches_ms"]  # each law as a launch of its own, interleaved
    assert sorted(launches) == sorted(
        [f"gas launch, {k}" for k in ("all laws", "no law")]
        + [f"gas launch, {law} alone" for law in dem_parts.LAWS])
    assert all(v > 0 for v in launches.values())
    # every list entry is a candidate within the cutoff: at most the 27 cells' slots
    assert 0 < r["list_entries_per_row"] <= r["candidates_per_particle"]
    v = r["voronoi"]
    assert 0 < v["all cells"]["cells"] <= r["particles"]  # those between the walls
    assert 0 < v["dense, x > 20 d"]["cells"] < v["all cells"]["cells"]
    assert 0 < v["dilute, x < 0 d"]["cells"] < v["all cells"]["cells"]
    assert r["rebuild_every_steps"] > 1


def test_dem_parts_tool_rejects_bad_arguments(capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import dem_parts

    for argv, message in ((["--scene", "nowhere.toml"], "--scene: no such file: nowhere.toml"),
                          (["--scene", str(DEFAULT_SCENE), "--checkpoint", "no.tsck"],
                           "--checkpoint: no such file: no.tsck"),
                          (["--scene", str(DEFAULT_SCENE), "--repeat", "0"],
                           "--repeat must be >= 1, got 0")):
        with pytest.raises(SystemExit) as exc:
            dem_parts.main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_refresh_study_scenes_carry_the_variant_seed_and_overrides(tmp_path):
    """``tools/refresh_study.py run``'s scenes: full or adaptive per interval, the seed and
    any ``--set`` override in the scene and its name, the rest of the base unchanged."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from refresh_study import write_scenes

    from taichi_shock.running.scene import load_scene

    base = Path(__file__).resolve().parents[1] / "scenes" / "case2_reduced_e0.7.toml"
    full = write_scenes(str(base), [30], tmp_path, overrides={"numerics.flow_throughs": 4.0})
    seeded = write_scenes(str(base), [10, 30], tmp_path, adaptive=0.02, seed=777)
    assert [p.stem for p in full + seeded] == [
        "case2_reduced_e0.7_N30", "case2_reduced_e0.7_A10_tol0.02_s777",
        "case2_reduced_e0.7_A30_tol0.02_s777"]
    f, a = load_scene(full[0]), load_scene(seeded[1])
    assert (f.voronoi.refresh, f.voronoi.interval, f.numerics.flow_throughs) == ("full", 30, 4.0)
    assert (a.voronoi.refresh, a.voronoi.tolerance_d, a.numerics.seed) == ("adaptive", 0.02, 777)
    ref = load_scene(base)
    assert a.numerics.flow_throughs == ref.numerics.flow_throughs == 3.0
    assert f.gas == a.gas == ref.gas and f.numerics.seed == ref.numerics.seed
