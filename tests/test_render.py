"""PNG pseudocolor slices: written with no X server, of the size asked for, not blank, with
the green shock line at x = 0; and the ``taichi-shock render`` command on a run file."""

import os
import subprocess
import sys

import numpy as np
import pytest

from taichi_shock.io.hdf5 import HDF5Writer
from taichi_shock.io.images import SHOCK_COLOR, ImageWriter, render_snapshot

DOMAIN = {"x_in": -20.0, "x_out": 40.0, "width": 8.0}


def _bed(seed=0, n=4000):
    """Dilute upstream (phi ~ 0.1), dense downstream of the shock, with a wave in x."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform([-20, -4, -4], [40, 4, 4], (n, 3))
    phi = np.where(pos[:, 0] < 0, 0.1, 0.35 + 0.1 * np.sin(pos[:, 0] / 3))
    return {"position": pos, "phi_v": phi, "velocity": np.zeros((n, 3)),
            "pid": np.arange(n)}


def _png(path):
    import matplotlib.image as mpimg

    return mpimg.imread(path)[..., :3]


def _no_display_env():
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    env["MPLBACKEND"] = "TkAgg"  # even a GUI backend preference must not matter
    return env


def _green_column(img, tol=0.2):
    """Index of the image column most covered by the shock colour, and that coverage."""
    from matplotlib.colors import to_rgb

    g = np.array(to_rgb(SHOCK_COLOR))
    hit = np.all(np.abs(img - g) < tol, axis=-1)
    col = int(hit.sum(axis=0).argmax())
    return col, hit[:, col].mean()


def _check_image(path, size):
    img = _png(path)
    w, h = size
    assert img.shape == (h, w, 3)  # the size asked for
    assert img.std() > 0.05  # not blank
    colours = np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 50
    col, coverage = _green_column(img)
    assert coverage > 0.4  # a vertical green line over most of the plot height
    return img, col


def test_png_without_display_in_subprocess(tmp_path):
    out = tmp_path / "slice.png"
    here = os.path.dirname(__file__)
    code = (
        f"import sys; sys.path.insert(0, {here!r})\n"
        "from test_render import _bed, DOMAIN\n"
        "from taichi_shock.io.images import render_snapshot\n"
        f"render_snapshot(_bed(), DOMAIN, {str(out)!r}, size=(900, 260), title='no X')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=_no_display_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    _check_image(out, (900, 260))


@pytest.mark.parametrize("size", [(1600, 400), (641, 157), (300, 300)])
def test_png_size_content_and_shock_line(tmp_path, size, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    p = render_snapshot(_bed(), DOMAIN, tmp_path / "a.png", size=size)
    img, col = _check_image(p, size)
    # the shock line sits between the dilute (dark) and the dense (bright) side
    left = img[img.shape[0] // 2, max(col - 15, 0)].mean()
    right = img[img.shape[0] // 2, min(col + 15, size[0] - 1)].mean()
    assert right > left
    # x = 0 is a third of the way from x_in = -20 to x_out = 40: the line is left of centre
    assert 0.15 * size[0] < col < 0.5 * size[0]


def test_image_writer_names_and_truncation(tmp_path):
    iw = ImageWriter(tmp_path, DOMAIN, size=(320, 120))
    for step in (10, 20):
        iw.write_snapshot(step, 0.5 * step, _bed(step))
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == \
        ["phi_xz_0000000010.png", "phi_xz_0000000020.png"]
    iw.truncate_after(10)
    assert [p.name for p in (tmp_path / "images").iterdir()] == ["phi_xz_0000000010.png"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from taichi_shock.physics.units import nondimensionalize
    from taichi_shock.running.scene import default_scene

    d = tmp_path_factory.mktemp("run")
    scene = default_scene()
    with HDF5Writer(d, scene, nondimensionalize(scene)) as w:
        for step in (100, 200):
            w.write_snapshot(step, 0.01 * step, _bed(step))
    return d


def test_render_command_no_display(run_dir, tmp_path):
    out = tmp_path / "cli.png"
    r = subprocess.run([sys.executable, "-m", "taichi_shock.cli", "render", str(run_dir),
                        "--step", "100", "--out", str(out), "--size", "700x210"],
                       env=_no_display_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    _check_image(out, (700, 210))


def test_render_command_defaults_and_errors(run_dir, capsys):
    from taichi_shock.cli import main

    assert main(["render", str(run_dir), "--size", "400x150"]) == 0  # last snapshot
    default = run_dir / "images" / "phi_xz_0000000200.png"
    _check_image(default, (400, 150))
    assert main(["render", str(run_dir / "run.h5"), "--all", "--size", "400x150"]) == 0
    assert (run_dir / "images" / "phi_xz_0000000100.png").exists()
    assert main(["render", str(run_dir), "--step", "150"]) == 2
    assert "no snapshot at step 150; available: 100, 200" in capsys.readouterr().err
    assert main(["render", str(run_dir / "nowhere")]) == 2
    assert "no run file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["render", str(run_dir), "--size", "big"])
    assert exc.value.code == 2
