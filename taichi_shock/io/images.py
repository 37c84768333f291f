"""Off-screen PNG pseudocolor slices of Voronoi volume fraction, like the paper's Figs 4-6.

The field is phi_v averaged over y in x-z bins (:func:`taichi_shock.io.fields.phi_xz_field`),
drawn with x (streamwise) across and z up, a colour bar, and the shock as a green line at
x = 0.

Rendering uses matplotlib's Agg backend, which needs no display, no X server and no GL:
it works the same on a laptop, a headless node and in CI. PyVista/VTK off-screen rendering
would need an OSMesa or EGL build of VTK (the PyPI wheel falls back to X and fails with no
DISPLAY), and a 2-D pseudocolor plot gains nothing from a 3-D renderer.

Command: ``taichi-shock render RUN_DIR [--step K | --all] [--out PNG] [--size WxH]``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from taichi_shock.io.fields import domain_dict, phi_xz_field

DEFAULT_SIZE = (1600, 400)
DEFAULT_DPI = 100
PHI_RANGE = (0.0, 0.6)
SHOCK_COLOR = "#00c000"


def _figure(size: tuple[int, int], dpi: int):
    """A matplotlib Figure on an Agg canvas (no pyplot, no global state, no display)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def render_snapshot(arrays: dict[str, np.ndarray], domain: Any, path: str | os.PathLike,
                    size: tuple[int, int] = DEFAULT_SIZE, bin_d: float = 1.0,
                    phi_range: tuple[float, float] = PHI_RANGE, title: str | None = None,
                    dpi: int = DEFAULT_DPI, cmap: str = "inferno") -> Path:
    """Write a PNG of exactly ``size`` = (width, height) pixels: the x-z field of phi_v of
    the particles in ``arrays`` (``position``, ``phi_v``), shock line at ``shock_x`` (0).
    ``domain``: dict or object with x_in, x_out, width. Written atomically."""
    w, h = int(size[0]), int(size[1])
    if w < 16 or h < 16:
        raise ValueError(f"image size {w}x{h} is too small (at least 16x16)")
    dom = domain_dict(domain)
    field = phi_xz_field(arrays["position"], arrays["phi_v"], dom, bin_d)
    fig = _figure((w, h), dpi)
    ax = fig.add_subplot()
    cmap_obj = _cmap(cmap)
    mesh = ax.pcolormesh(field.x_edges, field.z_edges, np.ma.masked_invalid(field.phi),
                         cmap=cmap_obj, vmin=phi_range[0], vmax=phi_range[1], shading="flat")
    ax.axvline(dom["shock_x"], color=SHOCK_COLOR, linewidth=max(2.0, w / 500))
    ax.set_xlim(dom["x_in"], dom["x_out"])
    ax.set_ylim(-dom["width"] / 2, dom["width"] / 2)
    ax.set_xlabel("x / d")
    ax.set_ylabel("z / d")
    if title:
        ax.set_title(title)
    fig.colorbar(mesh, ax=ax, label=r"$\phi_V$ (mean over y)", fraction=0.04, pad=0.01)
    fig.subplots_adjust(left=0.06, right=0.95, bottom=max(0.12, 40 / h),
                        top=1.0 - max(0.10, (34 if title else 10) / h))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}-tmp{os.getpid()}.png")
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def _cmap(name: str):
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad="white")  # white: empty bins


class ImageWriter:
    """Observer: a PNG per snapshot in ``RUN_DIR/images/phi_xz_<step:010d>.png``."""

    def __init__(self, run_dir: str | os.PathLike, domain: Any,
                 size: tuple[int, int] = DEFAULT_SIZE, bin_d: float = 1.0):
        self.dir = Path(run_dir) / "images"
        self.domain = domain
        self.size = size
        self.bin_d = bin_d

    def path_for(self, step: int) -> Path:
        return self.dir / f"phi_xz_{int(step):010d}.png"

    def write_snapshot(self, step: int, time: float, arrays: dict[str, np.ndarray]) -> Path:
        return render_snapshot(arrays, self.domain, self.path_for(step), self.size,
                               self.bin_d, title=_title(step, time))

    def truncate_after(self, step: int) -> None:
        """Delete PNGs in the images folder whose name ends in a step after ``step``."""
        if self.dir.is_dir():
            for p in self.dir.glob("*.png"):
                m = re.search(r"_(\d+)$", p.stem)
                if m and int(m.group(1)) > int(step):
                    p.unlink(missing_ok=True)


def _title(step: int, time: float) -> str:
    return f"Voronoi volume fraction, step {int(step)}, t = {time:.4g} d/a0"


# ====================================================================== command
def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH in pixels, got {text!r}") from None
    if w < 16 or h < 16 or w > 20000 or h > 20000:
        raise argparse.ArgumentTypeError(f"size {w}x{h} outside 16..20000 pixels")
    return w, h


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="PNG pseudocolor slices of Voronoi phi (x-z, mean over y) from run.h5")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run folder (or its run.h5)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--step", type=int, default=None,
                   help="snapshot step to render (default: the last snapshot)")
    g.add_argument("--all", action="store_true", help="render every snapshot")
    p.add_argument("--out", default=None,
                   help="PNG path (default RUN_DIR/images/phi_xz_<step>.png); with --all, a "
                   "folder")
    p.add_argument("--size", type=parse_size, default=DEFAULT_SIZE, metavar="WxH",
                   help=f"image size in pixels (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})")
    p.add_argument("--bin", type=float, default=1.0, dest="bin_d",
                   help="bin size in particle diameters (default 1)")
    p.set_defaults(func=cmd_render)


def cmd_render(args) -> int:
    from taichi_shock.io.hdf5 import RunFileError, run_file_path
    from taichi_shock.io.run_reader import domain_of, list_snapshots, read_run, read_snapshot

    if not args.bin_d > 0:
        print(f"taichi-shock render: --bin must be > 0, got {args.bin_d}", file=sys.stderr)
        return 2
    try:
        run = read_run(args.run_dir, snapshots="none", samples=False)
        steps = list_snapshots(args.run_dir)
        if not steps:
            raise RunFileError(f"{run_file_path(args.run_dir)}: no snapshots "
                               "(set output.snapshot_interval in the scene)")
        wanted = steps if args.all else [args.step if args.step is not None else steps[-1]]
        dom = domain_of(run)
        run_dir = run_file_path(args.run_dir).parent
        for step in wanted:
            snap = read_snapshot(args.run_dir, step)
            if args.all:
                folder = Path(args.out) if args.out else run_dir / "images"
                out = folder / f"phi_xz_{step:010d}.png"
            else:
                out = Path(args.out) if args.out else \
                    run_dir / "images" / f"phi_xz_{step:010d}.png"
            render_snapshot(snap, dom, out, args.size, args.bin_d,
                            title=_title(step, snap["time"]))
            print(out)
    except RunFileError as exc:
        print(f"taichi-shock render: {exc}", file=sys.stderr)
        return 2
    return 0
