#!/usr/bin/env python3
"""How often to refresh the Voronoi volume fractions: runs at several intervals N, compared.

    python tools/refresh_study.py run  --base scenes/case1_reduced_e0.7.toml \
        --intervals 10 30 100 300 1000 --out runs/nstudy      # the runs (a Dask sweep)
    python tools/refresh_study.py run  --intervals 10 30 --adaptive 0.002 \
        --out runs/nstudy                                       # adaptive refresh variants
    python tools/refresh_study.py plot --out runs/nstudy --fig docs/refresh_interval.png

``run`` writes one scene per interval N (the base scene with ``voronoi.interval = N`` and a
name ending in ``_N<N>``, every cell rebuilt: ``voronoi.refresh = "full"``); with ``--adaptive
TOL`` it writes the adaptive-refresh variants instead (``voronoi.refresh = "adaptive"``,
``tolerance_d = TOL``, names ending in ``_A<N>_tol<TOL>``), and runs them with ``taichi-shock
sweep`` (reruns skip finished runs). ``--seed S`` (names end in ``_s<S>``) repeats a variant
with another inflow, for the runs' own noise; ``--set KEY=VALUE`` overrides any other scene key
(a longer ``numerics.flow_throughs``, say). ``plot`` reads each run's /statistics and draws
<phi>(x), <v_x>(x), T(x) and var(phi_v)(x) for every N, and prints the largest deviation of
each profile from the run with the smallest N (in units of that profile's maximum; full
refreshes first), with each run's wall and Voronoi seconds and the share of cells it built.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from taichi_shock.running.scene import load_scene

PROFILES = (("phi", "<phi>"), ("vx", "<v_x> / a0"), ("T", "T / a0^2"),
            ("phi_v_var", "var(phi_v)"))


def write_scenes(base: str, intervals: list[int], out: Path,
                 adaptive: float | None = None, seed: int | None = None,
                 overrides: dict | None = None) -> list[Path]:
    scene = load_scene(base).with_overrides(dict(overrides or {}))
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for n in intervals:
        if adaptive is None:
            over = {"voronoi.refresh": "full", "scene.name": f"{scene.name}_N{n}"}
        else:
            over = {"voronoi.refresh": "adaptive", "voronoi.tolerance_d": adaptive,
                    "scene.name": f"{scene.name}_A{n}_tol{adaptive:g}"}
        if seed is not None:
            over["numerics.seed"] = seed
            over["scene.name"] += f"_s{seed}"
        s = scene.with_overrides({"voronoi.interval": n, **over})
        p = out / f"{s.name}.toml"
        p.write_text(s.to_toml())
        paths.append(p)
    return paths


def read_profiles(run_dir: Path) -> dict:
    with h5py.File(run_dir / "run.h5", "r") as f:
        st = f["statistics"]
        return {"x": st["slab_centre"][...], "phi": st["phi"][...],
                "vx": st["velocity_mean"][...][:, 0], "T": st["T"][...],
                "phi_v_var": st["phi_v_var"][...],
                "interval": int(f["scene"].attrs["voronoi.interval"]),
                "label": _label(f["scene"].attrs), "cost": _cost(run_dir)}


def _cost(run_dir: Path) -> dict:
    """The run's wall and Voronoi seconds and the share of cells its refreshes built."""
    s = json.loads((run_dir / "summary.json").read_text())
    refresh = s.get("voronoi_refresh") or {}
    return {"wall_s": s["wall_s"], "voronoi_s": s["voronoi_s"],
            "built_fraction": refresh.get("built_fraction", 1.0)}


def _label(attrs) -> str:
    n = int(attrs["voronoi.interval"])
    label = f"N = {n}"
    if str(attrs.get("voronoi.refresh", "full")) == "adaptive":
        label = f"adaptive N = {n}, tol {float(attrs['voronoi.tolerance_d']):g} d"
    return label + f", seed {int(attrs['numerics.seed'])}"


def plot(out: Path, fig_path: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = sorted((read_profiles(d) for d in out.iterdir()
                   if (d / "summary.json").exists()),
                  key=lambda r: (r["interval"], r["label"].startswith("adaptive"),
                                 r["label"]))
    ref = runs[0]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    deviations = {}
    for r in runs:
        for ax, (key, label) in zip(axes.flat, PROFILES, strict=False):
            ax.plot(r["x"], r[key], label=r["label"],
                    ls="--" if r["label"].startswith("adaptive") else "-")
            ax.set_xlabel("x / d")
            ax.set_ylabel(label)
        dev = {}
        for key, _ in PROFILES:
            scale = np.nanmax(np.abs(ref[key]))
            dev[key] = float(np.nanmax(np.abs(r[key] - ref[key])) / scale)
        dev.update(r["cost"])
        deviations[r["label"]] = dev
    for ax in axes.flat:
        ax.axvline(0.0, color="g", lw=0.8)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(fig_path, dpi=110)
    return deviations


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("run", "plot"))
    ap.add_argument("--base", default="scenes/case1_reduced_e0.7.toml")
    ap.add_argument("--intervals", type=int, nargs="+", default=[10, 30, 100, 300, 1000])
    ap.add_argument("--adaptive", type=float, default=None, metavar="TOL",
                    help="write adaptive-refresh variants with this tolerance (d)")
    ap.add_argument("--seed", type=int, default=None, help="numerics.seed of the variants")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scene key of the base (TOML value), may repeat")
    ap.add_argument("--threads-per-run", type=int, default=None,
                    help="CPU threads per run (taichi-shock sweep's; default 2)")
    ap.add_argument("--out", default="runs/nstudy")
    ap.add_argument("--fig", default="docs/refresh_interval.png")
    args = ap.parse_args()
    out = Path(args.out)
    if args.what == "run":
        from taichi_shock.running.runner import parse_overrides

        scenes = write_scenes(args.base, args.intervals, out / "scenes", args.adaptive,
                              args.seed, parse_overrides(args.set))
        cmd = [sys.executable, "-m", "taichi_shock.cli", "sweep", *map(str, scenes),
               "--out", str(out / "runs")]
        if args.threads_per_run:
            cmd += ["--threads-per-run", str(args.threads_per_run)]
        sys.exit(subprocess.call(cmd))
    dev = plot(out / "runs", Path(args.fig))
    print("largest deviation from the smallest N, relative to each profile's maximum:")
    print(json.dumps(dev, indent=1))


if __name__ == "__main__":
    main()
