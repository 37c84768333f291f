"""`taichi-shock analyze` and `taichi-shock threegamma` on a synthetic run file.

The run file is written here with h5py following docs/architecture.md ("Run file layout contract"):
a bed whose volume fraction rises from 0.1 upstream to 0.3 downstream, particles drawn with
that density, Voronoi volumes from the engine's Voro++ binding (walls in x, periodic y, z),
velocities Maxwellian (T = 0.01 in every component) about a mean that decelerates behind x = 0.
"""

import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest
from scipy.integrate import trapezoid

from taichi_shock.cli import main
from taichi_shock.domain.voronoi.host import HostVoronoi

X_IN, X_OUT, WIDTH = -20.0, 30.0, 10.0
T_TRUE = 0.01
L_SAMPLES = 6


def phi_profile(x):
    return np.where(x < 0, 0.1, 0.3 - 0.2 * np.exp(-np.clip(x, 0, None) / 8.0))


def vx_profile(x):
    return np.where(x < 0, 1.0, 0.4 + 0.6 * np.exp(-np.clip(x, 0, None) / 8.0))


def draw_sample(rng):
    vol = WIDTH * WIDTH
    grid = np.linspace(X_IN, X_OUT, 2001)
    n = rng.poisson(trapezoid(phi_profile(grid), grid) * vol / (math.pi / 6))
    xs = []
    while sum(len(a) for a in xs) < n:  # rejection sampling of x from phi(x)
        c = rng.uniform(X_IN, X_OUT, 2 * n)
        xs.append(c[rng.uniform(0, 0.3, c.size) < phi_profile(c)])
    x = np.concatenate(xs)[:n]
    pos = np.column_stack([x, rng.uniform(-WIDTH / 2, WIDTH / 2, (n, 2))])
    vel = rng.normal(0.0, math.sqrt(T_TRUE), (n, 3))
    vel[:, 0] += vx_profile(x)
    bounds = ((X_IN, X_OUT), (-WIDTH / 2, WIDTH / 2), (-WIDTH / 2, WIDTH / 2))
    phi_v = (math.pi / 6) / HostVoronoi().volumes(pos, bounds, periodic=(False, True, True))
    return pos, vel, phi_v


def write_run(path, rng):
    pos, vel, phv, off = [], [], [], [0]
    for _ in range(L_SAMPLES):
        p, v, f = draw_sample(rng)
        pos.append(p)
        vel.append(v)
        phv.append(f)
        off.append(off[-1] + len(p))
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "taichi_shock-run"
        f.attrs["version"] = 1
        f.create_group("scene").attrs["name"] = "synthetic"
        d = f.create_group("domain")
        d.attrs.update({"x_in": X_IN, "x_out": X_OUT, "width": WIDTH, "shock_x": 0.0})
        f.create_group("shock").attrs["phi0"] = 0.1
        g = f.create_group("samples")
        g["step"] = np.arange(L_SAMPLES, dtype=np.int64) * 100
        g["time"] = np.arange(L_SAMPLES, dtype=float)
        g["offset"] = np.array(off, dtype=np.int64)
        g["position"] = np.concatenate(pos).astype(np.float32)
        g["velocity"] = np.concatenate(vel).astype(np.float32)
        g["phi_v"] = np.concatenate(phv).astype(np.float32)
    return np.array(off)


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    off = write_run(run / "run.h5", np.random.default_rng(7))
    rc = main(["analyze", str(run)])
    return run, off, rc


def test_analyze_writes_statistics_and_figures(analysed):
    run, off, rc = analysed
    assert rc == 0
    for name in ("phi", "velocity", "temperature_scaled", "temperature_components",
                 "voronoi_variance", "voronoi_histograms"):
        p = run / f"{name}.png"
        assert p.is_file() and p.stat().st_size > 1000, name
    with h5py.File(run / "run.h5", "r") as f:
        assert "samples" in f  # the input is left in place
        s = f["statistics"]
        for key in ("slab_edges", "phi", "phi_plane", "velocity_mean", "vx_plane", "vx_fit",
                    "phi_v_mean", "phi_v_var", "T", "T_components", "T_shares",
                    "phi_v_var_scaled", "phi_v_var_3gamma_scaled", "hist_upstream_density",
                    "hist_downstream_3gamma"):
            assert key in s, key
        assert s["phi_plane"].shape == (L_SAMPLES, 10)
        assert s.attrs["n_samples"] == L_SAMPLES
        assert s["count"][...].sum() == off[-1]


def test_statistics_recover_the_synthetic_truth(analysed):
    run, off, _ = analysed
    with h5py.File(run / "run.h5", "r") as f:
        s = {k: f["statistics"][k][...] for k in f["statistics"]}
        attrs = dict(f["statistics"].attrs)
    xc = s["slab_centre"]
    # counting (eq 27) against the density the particles were drawn from: the slab mean of
    # phi(x), with the Poisson error of the slab's total count (4 sigma)
    fine = np.linspace(-20, 30, 5001)
    truth = np.array([phi_profile(fine[(fine >= a) & (fine < b)]).mean()
                      for a, b in zip(s["slab_edges"][:-1], s["slab_edges"][1:], strict=True)])
    n_tot = s["count"].sum(axis=0)
    assert np.all(np.abs(s["phi"] - truth) < 4 * truth / np.sqrt(n_tot))
    # the temperature about the smooth mean is the Maxwellian's, component by component
    # (3.5 sigma of a variance estimate from n_tot samples: sqrt(2/n))
    sig = 3.5 * T_TRUE * np.sqrt(2.0 / n_tot)
    for j in range(3):
        assert np.all(np.abs(s["T_components"][:, j] - T_TRUE) < sig), j
    assert np.allclose(s["T_shares"].sum(axis=1), 1.0)
    assert np.all(np.abs(s["vx_fit"] - vx_profile(xc)) < 0.02)
    # the Voronoi variance upstream sits at its own scale, 1 by construction
    up = (xc > -15) & (xc < -5)
    assert np.all(np.abs(s["phi_v_var_scaled"][up] - 1.0) < 0.35)
    # the synthetic particles are Poisson points (they may overlap), not hard spheres, so their
    # cells are not the hard-sphere 3Gamma: only the KS distance's range is asserted here
    assert 0.0 < attrs["ks_upstream"] < 1.0


def test_statistics_block_by_block_equal_one_block(analysed):
    """A run of 10^8 sampled rows is analysed a block of whole samples at a time: blocks of
    one sample (and of one row, which still hold a whole sample each) give the statistics of
    the whole file read at once, to rounding; so does a later part of the samples read from
    the middle of the file."""
    from taichi_shock.analysis.run_analysis import compute_statistics, read_samples

    run, off, _ = analysed
    s = read_samples(run / "run.h5")
    assert s.n_rows == off[-1] and s.n_samples == L_SAMPLES
    whole = compute_statistics(s, max_rows=10**9)
    for rows in (1, int(off[2] - off[1]) + 1):
        blocks = list(s.blocks(rows))
        assert [b.first for b in blocks][:2] == [0, 1 if rows == 1 else blocks[1].first]
        assert sum(len(b.phi_v) for b in blocks) == off[-1]
        part = compute_statistics(s, max_rows=rows)
        for key, v in whole.items():
            if key == "attrs":
                assert part[key].keys() == v.keys()
                for a, w in v.items():
                    if isinstance(w, float):
                        assert part[key][a] == pytest.approx(w, rel=1e-12, nan_ok=True), a
                    else:
                        assert part[key][a] == w, a
                continue
            np.testing.assert_allclose(part[key], v, rtol=1e-9, atol=1e-14, err_msg=key)
    later = s.since(300)
    assert later.n_samples == 3 and later.n_rows == off[-1] - off[3]
    last = later.sample(-1)
    assert len(last.phi_v) == off[-1] - off[-2]
    st = compute_statistics(later, max_rows=int(off[4] - off[3]))
    assert st["count"].sum() == off[-1] - off[3]
    assert st["attrs"]["plane_sample_step"] == 500


def test_analyze_bad_input_exits_2(tmp_path, capsys):
    assert main(["analyze", str(tmp_path)]) == 2
    assert "no such run file" in capsys.readouterr().err
    with h5py.File(tmp_path / "run.h5", "w") as f:
        f.create_group("domain")
    assert main(["analyze", str(tmp_path)]) == 2
    assert "/samples" in capsys.readouterr().err


def test_threegamma_cli_json_and_text(capsys):
    assert main(["threegamma", "--phi", "0.3", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for k in ("delta", "m", "alpha", "mean_vf", "var_phi_v"):
        assert k in d and np.isfinite(d[k])
    assert d["mean_vf"] == pytest.approx(1 / 0.3 - 3 * math.sqrt(2) / math.pi, rel=1e-12)
    assert main(["threegamma", "--phi", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "delta" in out and "var_phi_v" in out


@pytest.mark.parametrize("phi", ["0", "-0.1", "0.7", "nan"])
def test_threegamma_cli_bad_phi_exits_2(phi, capsys):
    assert main(["threegamma", "--phi", phi]) == 2
    assert "outside the fitted range" in capsys.readouterr().err


def test_analysis_does_not_import_taichi():
    code = ("import sys, taichi_shock.analysis.run_analysis, taichi_shock.analysis.three_gamma,"
            " taichi_shock.analysis.hard_spheres, taichi_shock.analysis.plots;"
            " sys.exit(1 if 'taichi' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_threegamma_cli_wave_model(tmp_path, capsys):
    png = tmp_path / "fig13.png"
    assert main(["threegamma", "--phi", "0.25", "--wave", "0.05", "0.1", "--plot", str(png),
                 "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert png.is_file()
    # particle weighting keeps the mean free volume; the amplitude broadens the density
    assert [w["mean_vf"] for w in d["wave"]] == pytest.approx([d["mean_vf"]] * 2, rel=1e-3)
    assert d["var_vf"] < d["wave"][0]["var_vf"] < d["wave"][1]["var_vf"]
    assert main(["threegamma", "--phi", "0.25", "--wave", "0.3"]) == 2
