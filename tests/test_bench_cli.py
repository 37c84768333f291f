"""`taichi-shock bench` / `collide` command contracts and the LIGGGHTS bench tool (tiny)."""

import json
import sys
from pathlib import Path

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


def test_collide_json(arch, capsys):
    assert main(["collide", "--e", "0.7", "--speed", "1", "--arch", arch, "--json"]) == 0
    r = _json_out(capsys)
    assert abs(r["e_eff"] - 0.7) < 0.01
    assert 0.9 < r["contact_time_s"] / r["hertz_contact_time_s"] < 1.1
    assert 0 < r["max_overlap_d"] < 0.01


def test_bad_arguments_exit_2(capsys):
    assert main(["collide", "--e", "1.5", "--speed", "1"]) == 2
    assert main(["bench", "--phi", "0.9"]) == 2


@requires_liggghts
def test_liggghts_bench_tool_runs(cpu64, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import liggghts_bench

    assert liggghts_bench.main(["--particles", "300", "--steps", "20", "--warmup", "2",
                                "--ranks", "1", "--json"]) == 0
    r = _json_out(capsys)
    assert len(r["rows"]) == 2  # taichi_shock (2 threads), LIGGGHTS 1 rank
    assert all(row["particle_steps_per_s"] > 0 for row in r["rows"])
    assert r["rows"][1]["dangerous_builds"] == 0
