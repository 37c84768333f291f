"""``taichi-shock analyze RUN_DIR``: the paper's statistics from a run's ``/samples``.

Reads ``RUN_DIR/run.h5`` (layout: docs/architecture.md, "Run file layout contract"), computes

* <phi> by counting (eq 27) and one plane average, <phi> from Voronoi volumes (eq 28),
* <v> and one plane average of v_x, the smooth <v_x>(x) fit,
* <phi_v> and its variance (eqs 29-30), scaled by the upstream variance, beside the 3Gamma
  variance at the local <phi> scaled by its value at the upstream <phi>,
* granular temperature T, its components and shares, the peak (T_peak, x_peak),
* Voronoi volume histograms upstream and downstream with the 3Gamma at each window's <phi>
  and the KS distance between them,

writes them to the ``/statistics`` group of run.h5 (replacing an older one) and draws PNGs
(matplotlib, Agg) into RUN_DIR (or --out). docs/analysis.md lists every dataset.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from taichi_shock.analysis.averages import (
    PARTICLE_VOLUME,
    SLAB_WIDTH,
    Slabs,
    plane_average,
    ratio,
    slab_counts,
    slab_sums,
    volume_fractions_of_counts,
)
from taichi_shock.analysis.temperature import temperature_of_blocks, temperature_peak
from taichi_shock.analysis.three_gamma import (
    FCC_VOLUME,
    PhiOutOfRange,
    ThreeGammaTable,
    ks_distance,
    load_table,
)
from taichi_shock.io.run_reader import read_samples_group


class RunFileError(ValueError):
    """The run file is missing or does not follow the layout."""


BLOCK_ROWS = 2_000_000
"""Particle rows read at a time (whole samples; one sample larger than this is one block)."""


@dataclass
class SampleBlock:
    """Whole samples ``first .. first + len(offset) - 2`` of a run file's ``/samples``."""

    first: int
    offset: np.ndarray
    """(k+1,) row offsets within the block."""
    position: np.ndarray
    velocity: np.ndarray
    phi_v: np.ndarray


@dataclass
class SampleFile:
    """The committed ``/samples`` of a run file and its domain, read block by block.

    Only the index (step, time, row offsets) is held; :meth:`blocks` reads the particle rows
    of whole samples, about ``max_rows`` at a time, in float64, so a run of 10^8 sampled rows
    is analysed in the memory of one block."""

    path: Path
    step: np.ndarray
    time: np.ndarray
    offset: np.ndarray
    """(L+1,) row offsets in the file of the samples held (the first need not be 0)."""
    x_in: float
    x_out: float
    width: float
    phi0: float | None = None
    attrs: dict = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return len(self.offset) - 1

    @property
    def n_rows(self) -> int:
        return int(self.offset[-1] - self.offset[0])

    def since(self, step: int) -> SampleFile:
        """The samples at ``step`` and after (a run whose state still changed early in its
        sampling, e.g. a coupled gas converging)."""
        k = int(np.searchsorted(self.step, step, side="left"))
        if k >= self.n_samples:
            raise RunFileError(f"no samples at or after step {step} (the last is at step "
                               f"{int(self.step[-1]) if self.n_samples else None})")
        return SampleFile(path=self.path, step=self.step[k:], time=self.time[k:],
                          offset=self.offset[k:], x_in=self.x_in, x_out=self.x_out,
                          width=self.width, phi0=self.phi0, attrs=dict(self.attrs))

    def blocks(self, max_rows: int = BLOCK_ROWS, first: int = 0,
               last: int | None = None) -> Iterator[SampleBlock]:
        """Samples ``first .. last - 1`` (default all), whole samples of about ``max_rows``
        rows a block, in order."""
        import h5py

        last = self.n_samples if last is None else last
        with h5py.File(self.path, "r") as f:
            g = f["samples"]
            l0 = first
            while l0 < last:
                base = self.offset[l0]
                l1 = int(np.searchsorted(self.offset, base + max_rows, side="right")) - 1
                l1 = min(max(l1, l0 + 1), last)
                lo, hi = int(base), int(self.offset[l1])
                yield SampleBlock(
                    first=l0, offset=np.asarray(self.offset[l0:l1 + 1] - base),
                    position=np.asarray(g["position"][lo:hi], dtype=np.float64),
                    velocity=np.asarray(g["velocity"][lo:hi], dtype=np.float64),
                    phi_v=np.asarray(g["phi_v"][lo:hi], dtype=np.float64))
                l0 = l1

    def sample(self, l: int) -> SampleBlock:
        """Sample ``l`` (negative: from the end) alone."""
        l = l % self.n_samples
        return next(self.blocks(first=l, last=l + 1))


def read_samples(path: Path) -> SampleFile:
    """The ``/samples`` index and the domain of a run file (the rows stay on disk)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise RunFileError(f"{path}: no such run file")
    try:
        with h5py.File(path, "r") as f:
            if "samples" not in f:
                raise RunFileError(f"{path}: no /samples group (was statistics sampling on?)")
            g = f["samples"]
            missing = [k for k in ("offset", "position", "velocity", "phi_v") if k not in g]
            if missing:
                raise RunFileError(f"{path}: /samples lacks {', '.join(missing)}")
            if "domain" not in f:
                raise RunFileError(f"{path}: no /domain group")
            dom = f["domain"].attrs
            try:
                x_in, x_out, width = (float(dom[k]) for k in ("x_in", "x_out", "width"))
            except KeyError as exc:
                raise RunFileError(f"{path}: /domain lacks attribute {exc}") from None
            # only committed records, through the one /samples reader (docs/output.md)
            base = read_samples_group(g, rows=False)
            shapes = {k: g[k].shape for k in ("position", "velocity", "phi_v")}
            s = SampleFile(path=path, step=np.asarray(base.step), time=np.asarray(base.time),
                           offset=base.offset, x_in=x_in, x_out=x_out, width=width)
            if "shock" in f and "phi0" in f["shock"].attrs:
                s.phi0 = float(f["shock"].attrs["phi0"])
    except OSError as exc:
        raise RunFileError(f"{path}: not a readable HDF5 file ({exc})") from None
    offset = s.offset
    m = int(offset[-1]) if len(offset) else 0
    if len(offset) < 2 or offset[0] != 0 or np.any(np.diff(offset) < 0):
        raise RunFileError(f"{path}: /samples/offset is not 0 .. {m} non-decreasing")
    for k, tail in (("position", (3,)), ("velocity", (3,)), ("phi_v", ())):
        if shapes[k][0] < m or tuple(shapes[k][1:]) != tail:
            raise RunFileError(f"{path}: /samples {k} is {shapes[k]}, not ({m}"
                               f"{', 3' if tail else ''}) rows")
    return s


def default_windows(x_in: float, x_out: float, slab: float) -> tuple[tuple, tuple]:
    """Upstream [x_in + 2 slabs, -slab] (clear of the inflow wall and of the shock) and
    downstream: the last 40 d (or last quarter) before x_out, less one slab at the wall."""
    up = (x_in + 2 * slab, -slab)
    if up[1] <= up[0]:
        up = (x_in, min(0.0, x_out))
    length = min(40.0, 0.25 * (x_out - max(0.0, x_in)))
    down = (x_out - slab - length, x_out - slab)
    if down[0] < 0:
        down = (max(0.0, x_in), x_out)
    return up, down


def compute_statistics(s: SampleFile, slab_width: float = SLAB_WIDTH, plane_sample: int = -1,
                       upstream=None, downstream=None, table: ThreeGammaTable | None = None,
                       bins: int = 60, max_rows: int = BLOCK_ROWS) -> dict:
    """Every statistic ``analyze`` writes, as a dict of NumPy arrays and scalars, from the
    samples read ``max_rows`` rows at a time (several passes; the memory of one block and of
    the rows in the two histogram windows)."""
    area = s.width * s.width
    slabs = Slabs.uniform(s.x_in, s.x_out, area, slab_width)
    L = s.n_samples
    ip = plane_sample if plane_sample >= 0 else L + plane_sample
    if not 0 <= ip < L:
        raise ValueError(f"plane sample {plane_sample} not in 0..{L - 1}")
    up_default, down_default = default_windows(s.x_in, s.x_out, slab_width)
    windows = {"upstream": tuple(upstream) if upstream else up_default,
               "downstream": tuple(downstream) if downstream else down_default}

    def blocks():
        return s.blocks(max_rows)

    # pass 1: per-sample counts and plane averages, the slab sums, the windows' rows
    counts, vx_plane = [], []
    vel_sum = np.zeros((slabs.n, 3))
    phi_v_sum, inv_sum, cnt = np.zeros(slabs.n), np.zeros(slabs.n), np.zeros(slabs.n, int)
    window_phi_v: dict[str, list] = {k: [] for k in windows}
    for b in blocks():
        x = b.position[:, 0]
        counts.append(slab_counts(x, b.offset, slabs))
        vx_plane.append(plane_average(b.velocity[:, 0], x, b.offset, slabs))
        # one slab index for the five sums: v_x, v_y, v_z, phi_v, 1/phi_v
        sums, c = slab_sums(np.column_stack([b.velocity, b.phi_v, 1.0 / b.phi_v]), x, slabs)
        vel_sum += sums[:, :3]
        phi_v_sum += sums[:, 3]
        inv_sum += sums[:, 4]
        cnt += c
        for k, (w0, w1) in windows.items():
            window_phi_v[k].append(b.phi_v[(x >= w0) & (x < w1)])
    count = np.concatenate(counts)
    phi_v_mean = ratio(phi_v_sum, cnt)
    # pass 2: the Voronoi variance about the slab means
    dev2 = np.zeros(slabs.n)
    for b in blocks():
        x = b.position[:, 0]
        dev2 += slab_sums((b.phi_v - phi_v_mean[np.clip(slabs.index(x), 0, None)]) ** 2,
                          x, slabs)[0]
    # passes 3-5: the granular temperature about the smooth mean
    temp = temperature_of_blocks(lambda: ((b.position[:, 0], b.velocity) for b in blocks()),
                                 slabs)

    out: dict = {}
    out["slab_edges"] = slabs.edges
    out["slab_centre"] = slabs.centres
    out["slab_volume"] = slabs.volumes
    out["count"] = count
    out["phi_plane"], out["phi"] = volume_fractions_of_counts(count, slabs)
    out["phi_harmonic"] = ratio(cnt.astype(float), inv_sum)
    out["velocity_mean"] = ratio(vel_sum, cnt)
    out["vx_plane"] = np.concatenate(vx_plane)
    var_v = ratio(dev2, cnt)
    out["phi_v_mean"] = phi_v_mean
    out["phi_v_var"] = var_v
    out["vx_fit"] = temp.mean_fits[0](slabs.centres)
    out["T"] = temp.total
    out["T_components"] = temp.components
    out["T_shares"] = temp.shares
    t_peak, x_peak = temperature_peak(temp.total, slabs.centres)

    # Voronoi variance, scaled by the upstream value, and the 3Gamma at the local <phi>
    phi_v_w = {k: np.concatenate(v) for k, v in window_phi_v.items()}
    up, down = windows["upstream"], windows["downstream"]
    var_up = float(np.var(phi_v_w["upstream"])) if phi_v_w["upstream"].size > 1 \
        else float("nan")
    phi_w = {k: float(v.size * PARTICLE_VOLUME / (L * area * (windows[k][1] - windows[k][0])))
             for k, v in phi_v_w.items()}
    phi_up, phi_down = phi_w["upstream"], phi_w["downstream"]
    phi_ref = s.phi0 if s.phi0 is not None else phi_up
    out["phi_v_var_scaled"] = var_v / var_up
    table = table if table is not None else load_table()
    tg_var = np.full(slabs.n, np.nan)
    for i, p in enumerate(out["phi"]):
        if np.isfinite(p) and 0 < p <= table.phi_max:
            tg_var[i] = table.distribution(float(p)).phi_v_var
    out["phi_v_var_3gamma"] = tg_var
    try:
        tg_ref = table.distribution(phi_ref).phi_v_var
    except PhiOutOfRange:
        tg_ref = float("nan")
    out["phi_v_var_3gamma_scaled"] = tg_var / tg_ref

    attrs = {"format": "taichi_shock-statistics", "version": 1, "slab_width": slab_width,
             "n_samples": L, "n_rows": s.n_rows, "plane_sample": ip,
             "plane_sample_step": int(s.step[ip]), "plane_sample_time": float(s.time[ip]),
             "T_peak": t_peak, "x_peak": x_peak, "upstream_window": up,
             "downstream_window": down, "phi_upstream": phi_up, "phi_downstream": phi_down,
             "phi_reference": phi_ref, "phi_v_var_upstream": var_up,
             "phi_v_var_3gamma_reference": tg_ref,
             "three_gamma_table_created": table.data.get("generator", {}).get("created", "")}

    # Voronoi volume histograms (V / V_p) against the 3Gamma at each window's <phi>
    for name in windows:
        v = 1.0 / phi_v_w[name]
        v = v[np.isfinite(v)]
        if v.size < 2:
            continue
        hi = float(np.quantile(v, 0.999)) * 1.1
        edges = np.linspace(FCC_VOLUME * 0.95, max(hi, FCC_VOLUME * 1.5), bins + 1)
        dens, _ = np.histogram(v, bins=edges, density=True)
        out[f"hist_{name}_edges"] = edges
        out[f"hist_{name}_density"] = dens
        centres = 0.5 * (edges[1:] + edges[:-1])
        try:
            dist = table.distribution(phi_w[name])
            out[f"hist_{name}_3gamma"] = dist.volume_pdf(centres)
            attrs[f"ks_{name}"] = ks_distance(v - FCC_VOLUME, dist)
        except PhiOutOfRange:
            out[f"hist_{name}_3gamma"] = np.full(centres.shape, np.nan)
            attrs[f"ks_{name}"] = float("nan")
        attrs[f"n_{name}"] = int(v.size)
    out["attrs"] = attrs
    return out


def write_statistics(path: Path, stats: dict) -> None:
    """Replace ``/statistics`` in the run file with ``stats``, atomically.

    The run file itself is never written in place: it is copied to a temporary file beside
    it (``.run.h5.statistics-<pid>``), the statistics are written into the copy, which is
    closed and fsynced, and renamed over the run file (then the folder is fsynced). A kill
    or a full disk at any moment leaves the run file as it was (with its older
    statistics, if any) or as it is after the analysis, never in between. While the copy
    is made the original is held open read-only, so a run still writing it (HDF5's file
    lock) is refused rather than raced.
    """
    import os
    import shutil

    import h5py

    path = Path(path)
    for old in path.parent.glob(f".{path.name}.statistics-*"):  # left by a killed analysis
        try:
            os.kill(int(old.name.rsplit("-", 1)[1]), 0)
        except (ValueError, ProcessLookupError):
            old.unlink(missing_ok=True)
        except PermissionError:  # a live process of another user
            pass
    tmp = path.with_name(f".{path.name}.statistics-{os.getpid()}")
    try:
        try:
            src = h5py.File(path, "r")  # a shared lock: no writer may hold the file
        except BlockingIOError:
            raise RunFileError(f"{path}: a run is writing it; analyze it when the run "
                               "has ended") from None
        with src:
            shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            if "statistics" in f:
                del f["statistics"]
            g = f.create_group("statistics")
            for k, v in stats.items():
                if k == "attrs":
                    continue
                g.create_dataset(k, data=np.asarray(v))
            for k, v in stats["attrs"].items():
                g.attrs[k] = np.asarray(v) if isinstance(v, tuple) else v
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems without directory fsync
        pass
    finally:
        os.close(fd)


def analyze(run_dir: Path, out_dir: Path | None = None, plots: bool = True, **kw) -> dict:
    """Read, compute, write /statistics and the figures. Returns the statistics."""
    run_dir = Path(run_dir)
    path = run_dir / "run.h5"
    s = read_samples(path)
    stats = compute_statistics(s, **kw)
    write_statistics(path, stats)
    if plots:
        from taichi_shock.analysis.plots import write_figures

        stats["figures"] = write_figures(stats, Path(out_dir) if out_dir else run_dir)
        import h5py

        from taichi_shock.io.run_reader import read_gas_group

        with h5py.File(path, "r") as f:
            gas = read_gas_group(f["gas"]) if "gas" in f else None
        if gas and len(gas["step"]):  # a coupled-gas run: the gas profiles
            from taichi_shock.analysis.plots import gas_profiles_figure

            stats["figures"].append(gas_profiles_figure(
                gas, stats, (Path(out_dir) if out_dir else run_dir) / "gas_profiles.png"))
    return stats


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "analyze", help="statistics of a run's samples: /statistics in run.h5 and PNG figures")
    p.add_argument("run_dir", help="run directory holding run.h5")
    p.add_argument("--out", default=None, help="directory for the PNGs (default RUN_DIR)")
    p.add_argument("--slab-width", type=float, default=SLAB_WIDTH, help="slab width in d (5)")
    p.add_argument("--plane-sample", type=int, default=-1,
                   help="sample index for the plane averages (default -1: the last)")
    p.add_argument("--upstream", type=float, nargs=2, metavar=("X0", "X1"), default=None,
                   help="upstream histogram window in d (default [x_in + 10, -5])")
    p.add_argument("--downstream", type=float, nargs=2, metavar=("X0", "X1"), default=None,
                   help="downstream histogram window in d (default: the last 40 d, or a "
                        "quarter of the downstream length, ending 5 d before x_out)")
    p.add_argument("--no-plots", action="store_true", help="write /statistics only")
    p.set_defaults(func=cmd_analyze)


def cmd_analyze(args) -> int:
    if args.slab_width <= 0:
        print("taichi-shock analyze: --slab-width must be positive", file=sys.stderr)
        return 2
    try:
        stats = analyze(Path(args.run_dir), args.out, plots=not args.no_plots,
                        slab_width=args.slab_width, plane_sample=args.plane_sample,
                        upstream=args.upstream, downstream=args.downstream)
    except (RunFileError, ValueError) as exc:
        print(f"taichi-shock analyze: {exc}", file=sys.stderr)
        return 2
    a = stats["attrs"]
    print(f"{args.run_dir}: {a['n_samples']} samples, {a['n_rows']} particle rows, "
          f"{len(stats['slab_centre'])} slabs of {a['slab_width']:g} d")
    print(f"  <phi> upstream {a['phi_upstream']:.4f}, downstream {a['phi_downstream']:.4f}; "
          f"T_peak {a['T_peak']:.4g} at x = {a['x_peak']:.4g} d")
    print(f"  KS(Voronoi volumes vs 3Gamma): upstream {a.get('ks_upstream', float('nan')):.4f}"
          f", downstream {a.get('ks_downstream', float('nan')):.4f}")
    for fig in stats.get("figures", []):
        print(f"  wrote {fig}")
    print(f"  wrote /statistics in {Path(args.run_dir) / 'run.h5'}")
    return 0
