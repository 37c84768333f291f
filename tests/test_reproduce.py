"""The reproduction pipeline: a tiny run exported to compact statistics, every figure, the
numbers and the report regenerated from the compact files alone; the paper's T_1."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_shock.analysis import reproduction as rp
from taichi_shock.analysis.averages import Slabs
from taichi_shock.analysis.run_analysis import RunFileError
from taichi_shock.analysis.temperature import granular_temperature, paper_temperature

ROOT = Path(__file__).resolve().parents[1]

TINY = """
[scene]
name = "tiny_e0.7"
[domain]
upstream_d = 8.0
downstream_d = 12.0
width_d = 5.0
[inflow]
batch_width_d = 3.0
mc_sweeps = 10
[particles]
restitution = 0.7
[numerics]
steps = 200
warmup_flow_throughs = 0.0
[voronoi]
interval = 20
[output]
stats_interval = 40
snapshot_interval = 0
checkpoint_interval = 0
progress = false
"""

NUMBER_KEYS = ("case", "e", "size", "samples", "relaxation_length_d", "phi_downstream",
               "peak_T", "peak_T_x_d", "tx_share_at_peak", "var_phi_v_downstream",
               "plane_deviation_rms")


@pytest.fixture(scope="module")
def compact(tmp_path_factory):
    """A tiny run, exported; the run folder is removed so that nothing can read it later."""
    import taichi_shock as ts

    d = tmp_path_factory.mktemp("repro")
    scene = ts.loads_scene(TINY)
    run = d / "run"
    ts.run_scene(scene, run, arch="cpu", progress=False, analyze=False)
    data = d / "data"
    npz, js = rp.export_run(run, data, machine="2 CPUs, 1 thread, alone")
    rp.export_run(run, d / "late", from_step=120)  # the last three samples only
    with pytest.MonkeyPatch.context() as mp:  # the plane arrays of two samples only
        mp.setattr(rp, "PER_SAMPLE_MAX", 2)
        rp.export_run(run, d / "thin")
    with pytest.raises(RunFileError, match="no samples at or after step 201"):
        rp.export_run(run, d / "none", from_step=201)
    shutil.rmtree(run)
    return data, npz, js


def test_export_from_a_step_takes_the_later_samples(compact):
    data, _, js = compact
    full, late = rp.load_compact(js), rp.load_compact(data.parent / "late" / js.name)
    assert full.meta["samples"] == 5 and full.meta["samples_from_step"] == 40
    assert late.meta["samples"] == 3 and late.meta["samples_from_step"] == 120
    assert late["phi_plane"].shape[0] == 3
    np.testing.assert_array_equal(late["phi_plane"], full["phi_plane"][2:])


def test_export_is_compact_and_complete(compact):
    data, npz, js = compact
    assert npz.stat().st_size + js.stat().st_size < 1_000_000
    c = rp.load_compact(js)
    assert c.meta["case"] == 1 and c.meta["size"] == "reduced" and c.meta["e"] == 0.7
    assert c.meta["samples"] == 5
    assert c.meta["machine"] == "2 CPUs, 1 thread, alone"  # export's machine= kept
    for k in ("phi", "phi_plane", "velocity_mean", "vx_plane", "T", "T_components",
              "T_paper", "T_paper_components", "T_paper_shares", "phi_v_var",
              "phi_v_var_3gamma_scaled", "hist_upstream_density", "hist_downstream_3gamma",
              "phi_xz", "phi_xz_x_edges", "count"):
        assert k in c.arrays, k
    n = len(c["slab_centre"])
    assert c["phi_plane"].shape == (5, n) and c["T_paper_components"].shape == (n, 3)
    assert c["phi_xz"].shape == (len(c["phi_xz_z_edges"]) - 1, len(c["phi_xz_x_edges"]) - 1)
    # no particle samples in the compact files
    assert not any(k in c.arrays for k in ("position", "velocity", "phi_v"))


def test_plane_arrays_kept_for_at_most_a_fixed_number_of_samples(compact):
    """A full case 2 run has 623 samples: its plane arrays are thinned to PER_SAMPLE_MAX
    evenly spaced ones with the last (the plotted plane sample) among them, while the
    ensemble profiles keep every sample."""
    assert rp.kept_samples(5).tolist() == [0, 1, 2, 3, 4]
    k = rp.kept_samples(623)
    assert len(k) == rp.PER_SAMPLE_MAX and k[0] == 0 and k[-1] == 622
    assert np.all(np.diff(k) >= 4) and np.all(np.diff(k) <= 6)
    data, _, js = compact
    full = rp.load_compact(js)
    assert full["plane_sample_index"].tolist() == [0, 1, 2, 3, 4]
    thin = rp.load_compact(data.parent / "thin" / js.name)
    assert thin["plane_sample_index"].tolist() == [0, 4]
    np.testing.assert_array_equal(thin["phi_plane"], full["phi_plane"][[0, 4]])
    np.testing.assert_array_equal(thin["count"], full["count"][[0, 4]])
    np.testing.assert_array_equal(thin["phi"], full["phi"])
    assert thin.meta["samples"] == 5


def test_figures_numbers_and_report_from_compact_data_alone(compact, tmp_path):
    data, npz, js = compact
    # a second run at another e, so the multi-e figures have two lines
    meta = json.loads(js.read_text())
    meta["e"], meta["name"] = 1.0, "tiny_e1.0"
    (data / "tiny_e1.0.json").write_text(json.dumps(meta))
    shutil.copyfile(npz, data / "tiny_e1.0.npz")
    out = tmp_path / "figs"
    md = tmp_path / "report.md"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "reproduce.py"), "report",
                        "--data", str(data), "--out", str(out), "--markdown", str(md),
                        "--no-particle"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = json.loads((out / "numbers.json").read_text())
    assert len(rows) == 2 and {row["e"] for row in rows} == {0.7, 1.0}
    for row in rows:
        for k in NUMBER_KEYS:
            assert k in row, k
        assert row["size"] == "reduced" and row["case"] == 1 and row["samples"] == 5
    for kind in ("phi_xz", "averages", "voronoi_histograms", "temperature_scaled",
                 "peak_temperature", "voronoi_variance", "velocity", "temperature_components",
                 "temperature_definitions"):
        assert (out / f"case1_reduced_{kind}.png").stat().st_size > 1000, kind
    assert (out / "wave_model.png").is_file() and (out / "three_gamma_variance.png").is_file()
    text = md.read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(links) >= 11
    for link in links:
        assert (md.parent / link).is_file(), link
    assert "case2_full_e0.4" in text  # the pending runs are listed
    assert "21 of the 21" in text
    assert "From the reduced-size runs (e = 0.7, 1; 20 d x 5 d x 5 d)" in text
    # a full-size run of the case: the report uses it, and the reduced figures of the case
    # are removed rather than left unlinked
    (data / "tiny_full.json").write_text(json.dumps({**meta, "size": "full", "e": 0.7,
                                                     "name": "tiny_full"}))
    shutil.copyfile(npz, data / "tiny_full.npz")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "reproduce.py"), "report",
                        "--data", str(data), "--out", str(out), "--markdown", str(md),
                        "--no-particle"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "case1_full_velocity.png").is_file()
    assert not list(out.glob("case1_reduced_*.png"))
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md.read_text()):
        assert (md.parent / link).is_file(), link


def test_missing_runs_and_case_from_physics():
    assert rp.case_of(0.05, 1.0) == 2 and rp.case_of(0.1, 0.0) == 3 and rp.case_of(0.2, 1) is None
    assert rp.size_of(30.0) == "full" and rp.size_of(10.0) == "reduced"
    assert len(rp.missing_runs([], "full")) == 21


def _synthetic(profile, n=600_000, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-20.0, 80.0, n)
    T = np.array([4e-4, 1e-4, 2e-4])
    v = np.stack([profile(x), np.zeros(n), np.zeros(n)], axis=1)
    v += rng.normal(size=(n, 3)) * np.sqrt(T)
    return x, v, T, Slabs.uniform(-20.0, 80.0, 100.0)


def test_paper_temperature_recovers_a_known_temperature():
    """T_1 about the slab-by-slab interpolating polynomial of <v_x>: a mean profile that varies
    across a slab as much as behind the shock leaves the Maxwellian's T; the slab-constant mean
    would add (slope w)^2/12."""
    def profile(x):
        return 0.5 - 0.3 * np.tanh(x / 12.0)
    x, v, T, slabs = _synthetic(profile)
    tp = paper_temperature(x, v, slabs)
    cnt = tp.counts
    for j in range(3):
        err = T[j] * np.sqrt(2.0 / cnt)  # sd of a variance estimate
        assert np.all(np.abs(tp.components[:, j] - T[j]) < 4 * err + 0.01 * T[j]), j
    naive = granular_temperature(x, v, slabs, smooth=False)
    slope = 0.3 / 12.0  # at x = 0
    i0 = int(np.argmin(np.abs(slabs.centres - 2.5)))
    excess = naive.components[i0, 0] - T[0]
    assert excess == pytest.approx((slope * 5.0) ** 2 / 12.0, rel=0.3)
    assert abs(tp.components[i0, 0] - T[0]) < 0.1 * excess
    # the shares sum to 1
    assert np.allclose(np.nansum(tp.shares, axis=1), 1.0)


def test_paper_and_spline_temperature_differ_at_a_sharp_drop():
    """A drop of <v_x> within 1 d inside a slab: the spline with 1 d knots follows it, the
    quadratic through the slab means does not and counts part of it as temperature."""
    def profile(x):
        return 0.2 + 0.8 * np.exp(-np.clip(x, 0.0, None) / 15.0) - 0.05 * np.tanh(
            (x - 2.0) / 0.4)
    x, v, T, slabs = _synthetic(profile)
    tp = paper_temperature(x, v, slabs)
    ts = granular_temperature(x, v, slabs)
    i = int(np.argmin(np.abs(slabs.centres - 2.5)))
    assert tp.components[i, 0] > 1.5 * T[0]
    assert tp.components[i, 0] - T[0] > 3 * abs(ts.components[i, 0] - T[0])
    far = slabs.centres > 20
    assert np.allclose(tp.components[far, 0], ts.components[far, 0], rtol=0.05)


def test_coupled_comparison_takes_the_scene_own_frozen_peer(compact, tmp_path):
    """A coupled record is set beside its own frozen peer (``<name>_frozen``, the same
    cross-section) when one is exported, and beside the paper's run of its case and e
    otherwise."""
    sys.path.insert(0, str(ROOT / "tools"))
    import reproduce

    data, npz, js = compact
    meta = json.loads(js.read_text())
    records = tmp_path / "coupled"
    stats = records / "stats"
    stats.mkdir(parents=True)
    for name in ("cpl", "cpl_frozen"):
        (stats / f"{name}.json").write_text(json.dumps({**meta, "name": name}))
        shutil.copyfile(npz, stats / f"{name}.npz")
    x = [float(v) for v in np.linspace(-5.0, 10.0, 4)]
    rec = {"scene": "cpl", "statistics": "stats/cpl.json", "gas_residuals": [0.1],
           "gas_outflow": {}, "table_iii": {}, "wall_s": 1.0,
           "gas_profiles": {"x": x, "step": [0], "u": [[1.0] * 4], "rho": [[1.0] * 4],
                            "p": [[1.0] * 4]}}
    (records / "cpl.json").write_text(json.dumps(rec))
    paper = rp.load_compact(js)  # same case and e, another name

    def rel(p):
        return str(p)

    text = "\n".join(reproduce.coupled_section(records, rel, [paper]))
    assert "frozen: cpl_frozen," in text
    assert "narrower cross-section" not in text  # the peer has the same one
    assert "Not converged: cpl (" in text  # the record has no gas_converged
    assert "not recorded" in text and "Within the noise" not in text  # nor noise floors
    rec.update(gas_noise_floors=[0.08], gas_within_noise=True)
    (records / "cpl.json").write_text(json.dumps(rec))
    text = "\n".join(reproduce.coupled_section(records, rel, [paper]))
    assert "Within the noise: cpl (by the floor test)" in text and "Not converged" not in text
    assert "| 0.1 | 0.08 (within, floor test) |" in text
    rec.update(gas_noise_test="step")  # the step test named where it decided
    (records / "cpl.json").write_text(json.dumps(rec))
    text = "\n".join(reproduce.coupled_section(records, rel, [paper]))
    assert "cpl (by the step test)" in text and "0.08 (within, step test)" in text
    # residuals that no longer fall, above their floors: stalled, not converging
    rec.update(gas_residuals=[1.0, 0.02, 0.021, 0.019, 0.022, 0.02, 0.021, 0.02],
               gas_noise_floors=[0.005] * 8, gas_within_noise=False)
    (records / "cpl.json").write_text(json.dumps(rec))
    text = "\n".join(reproduce.coupled_section(records, rel, [paper]))
    assert "Stalled: cpl (" in text and "Not converged" not in text
    (stats / "cpl_frozen.json").unlink()
    text = "\n".join(reproduce.coupled_section(records, rel, [paper]))
    assert f"frozen: {meta['name']}," in text
    # the peer exported with the paper's runs (docs/reproduction/data/) is found there too
    peer = tmp_path / "cpl_frozen.json"
    peer.write_text(json.dumps({**meta, "name": "cpl_frozen"}))
    shutil.copyfile(npz, tmp_path / "cpl_frozen.npz")
    text = "\n".join(reproduce.coupled_section(records, rel, [paper, rp.load_compact(peer)]))
    assert "frozen: cpl_frozen," in text
    assert (records / "cpl_vs_frozen.png").stat().st_size > 1000


def test_smoothed_residuals_drop_slab_noise_and_keep_a_moving_wave():
    sys.path.insert(0, str(ROOT / "tools"))
    import reproduce

    rng = np.random.default_rng(3)
    x = np.arange(60.0)
    wave = 1.0 - 0.5 / (1.0 + np.exp(-(x - 30.0) / 3.0))
    noisy = [wave + 0.02 * rng.standard_normal(60) for _ in range(3)]
    raw = [np.max(np.abs(noisy[k] - noisy[k - 1]) / np.abs(noisy[k - 1])) for k in (1, 2)]
    got = reproduce.smoothed_residuals({"gas_profiles": {"u": [list(u) for u in noisy]}})
    assert len(got) == 2 and max(got) < 0.5 * min(raw)  # the noise averages out
    moved = [wave, 1.0 - 0.5 / (1.0 + np.exp(-(x - 36.0) / 3.0))]
    got = reproduce.smoothed_residuals({"gas_profiles": {"u": [list(u) for u in moved]}})
    assert got[0] > 0.2  # a wave that moved 6 slabs stays in the residual
    assert reproduce.smoothed_residuals({"gas_profiles": {"u": [list(wave)]}}) == []


def test_contraction_rate_and_updates_left():
    sys.path.insert(0, str(ROOT / "tools"))
    import reproduce

    r = [5.0] + [0.1 * 0.8**k for k in range(8)]  # the first update (from the frozen gas) aside
    rate, left = reproduce.contraction(r, tol=1e-3)
    assert rate == pytest.approx(0.8)
    # 0.1 * 0.8^7 = 0.021 now; 0.021 * 0.8^n < 1e-3 from n = 14
    assert left == 14 and 0.1 * 0.8 ** (7 + left) < 1e-3 < 0.1 * 0.8 ** (6 + left)
    assert reproduce.contraction(r, tol=0.05) == (pytest.approx(0.8), 0)
    assert reproduce.contraction([1.0, 0.1, 0.2, 0.4, 0.8], tol=1e-3)[1] is None  # rising
    assert reproduce.contraction([1.0, 0.1], tol=1e-3) == (None, None)  # too few


def test_half_jump_positions_follow_a_moving_wave():
    sys.path.insert(0, str(ROOT / "tools"))
    import reproduce

    x = np.arange(-17.5, 300.0, 5.0)
    # a linear ramp from 1 to 0.6 over 40 d centred on x0: half the jump at x0
    u = [np.clip(0.8 - 0.01 * (x - x0), 0.6, 1.0) for x0 in (20.0, 24.0, 27.0)]
    got = reproduce.half_jump_positions({"gas_profiles": {"x": x.tolist(),
                                                          "u": [v.tolist() for v in u]}})
    assert got == pytest.approx([20.0, 24.0, 27.0], abs=1e-9)
    flat = {"gas_profiles": {"x": x.tolist(), "u": [np.ones_like(x).tolist()]}}
    assert reproduce.half_jump_positions(flat) == [None]


def _case3_rows(peaks):
    """The committed case 3 full rows, as many as ``peaks``, with those (e, peak T)."""
    rows = json.loads((ROOT / "docs" / "reproduction" / "numbers.json").read_text())
    c3 = [r for r in rows if r["case"] == 3 and r["size"] == "full"][:len(peaks)]
    return [{**r, "e": e, "peak_T": t} for r, (e, t) in zip(c3, peaks, strict=True)]


@pytest.mark.parametrize("peaks, verdict", [
    ([(0.4, 2.10), (0.6, 1.97), (0.8, 2.04), (1.0, 2.27)], "agrees (lowest at e = 0.6)"),
    ([(0.4, 1.9701), (0.6, 1.97), (0.8, 2.04), (1.0, 2.27)], "not resolved: peak T falls"),
    ([(0.4, 1.90), (0.6, 1.97), (0.8, 2.04), (1.0, 2.27)], "disagrees: lowest at e = 0.4"),
    ([(0.4, 2.10), (0.5, 1.96), (0.6, 2.0), (1.0, 2.27)], "agrees (lowest at e = 0.5)"),
    ([(0.4, 2.3), (0.6, 2.2), (0.8, 2.0), (1.0, 2.1)], "disagrees: lowest at e = 0.8"),
])
def test_minimum_of_peak_temperature_needs_both_ends_above_it(peaks, verdict):
    """The report calls a minimum of case 3's peak T over e only where both ends of the e range
    rise above it by more than MIN_CONTRAST; a plateau at the low end is not resolved."""
    sys.path.insert(0, str(ROOT / "tools"))
    import reproduce

    rs = _case3_rows(peaks)
    rows = [r for r in reproduce.statement_rows(3, rs, rs) if "minimum" in r[0]]
    assert len(rows) == 1 and rows[0][2].startswith(verdict), rows
