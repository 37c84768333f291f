"""The paper's reproduction from compact per-run statistics (docs/reproduction.md).

A run folder (``run.h5``, gigabytes for a full-size run) is reduced to two small files that
outlive it (:func:`export_run`):

    <name>.npz    the profiles: slabs, <phi> and its plane averages (eq 27), <v> and the
                  plane averages of v_x, <phi_v> and its variance (eqs 29-30) with the 3Gamma
                  curve, the granular temperature by the paper's definition (T_1 about a
                  slab-by-slab interpolating polynomial of <v_x>) and by the project's spline,
                  components and shares, the Voronoi volume histograms upstream and
                  downstream with the 3Gamma, the x-z field of phi_v of the last sample
                  (Figs 4-6), the particle count per slab and sample (the plane arrays of at
                  most ``PER_SAMPLE_MAX`` samples)
    <name>.json   the scalars: case, e, size, samples, the shock states, the windows, the
                  KS distances, the wall time and machine of the run, the array list

Everything the report shows is computed from these files alone (:func:`load_compact`,
:func:`run_numbers`, and :func:`~taichi_shock.analysis.reproduction_figures.write_figures`):
``python tools/reproduce.py export RUN...``,
``python tools/reproduce.py figures``, ``python tools/reproduce.py report``.
"""

from __future__ import annotations

import json
import math
import os
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "taichi_shock-compact-statistics"
VERSION = 1
E_VALUES = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
SLICE_E = (1.0, 0.7, 0.4)
"""The restitution coefficients of the paper's slices (Figs 4-6) and histograms (Figs 10-12)."""
CASES = {1: (0.1, 1.0), 2: (0.05, 1.0), 3: (0.1, 0.0)}
"""case -> (phi0, delta) of Table III."""
FULL_WIDTH_D = 30.0
RELAX_FRACTION = 0.05
PLANE_DEVIATION_FROM_D = 10.0
XZ_BIN_D = 1.0

PROFILE_KEYS = ("slab_edges", "slab_centre", "slab_volume", "phi", "phi_harmonic",
                "velocity_mean", "vx_fit", "phi_v_mean", "phi_v_var", "phi_v_var_scaled",
                "phi_v_var_3gamma", "phi_v_var_3gamma_scaled", "T", "T_components",
                "T_shares")
PER_SAMPLE_KEYS = ("phi_plane", "vx_plane")
"""(samples, slabs) arrays, stored as float32 (their own noise is far above 1e-7)."""
PER_SAMPLE_MAX = 128
"""At most this many samples' plane arrays (``PER_SAMPLE_KEYS`` and ``count``) are kept,
evenly spaced and the last always among them (``plane_sample_index``: which): a full case 2
run has 623 samples, whose plane arrays alone would be 0.5 MB; the ensemble profiles use
every sample."""


def kept_samples(n: int, most: int | None = None) -> np.ndarray:
    """Indices of the samples whose plane arrays are kept: all of ``n`` up to ``most``
    (default ``PER_SAMPLE_MAX``), else ``most`` evenly spaced ending with the last."""
    most = PER_SAMPLE_MAX if most is None else most
    if n <= most:
        return np.arange(n)
    return np.unique(np.round(np.linspace(n - 1, 0, most)[::-1]).astype(np.int64))


# ---------------------------------------------------------------------------------------------
# the case of a run, from its physics (not its name)


def case_of(phi0: float, delta: float) -> int | None:
    for c, (p, d) in CASES.items():
        if abs(phi0 - p) < 1e-9 and abs(delta - d) < 1e-9:
            return c
    return None


def size_of(width_d: float) -> str:
    return "full" if width_d >= FULL_WIDTH_D - 1e-9 else "reduced"


# ---------------------------------------------------------------------------------------------
# export


def compact_statistics(run_dir: Path, from_step: int | None = None) -> tuple[dict, dict]:
    """(arrays, scalars) of one run folder, from its ``/samples`` (the analysis of
    ``taichi-shock analyze``, plus the paper's temperature and the x-z slice); ``from_step``:
    only the samples at that step and after (``samples_from_step`` in the scalars)."""
    import h5py

    from taichi_shock.analysis.averages import Slabs
    from taichi_shock.analysis.run_analysis import compute_statistics, read_samples
    from taichi_shock.analysis.temperature import paper_temperature_of_blocks, temperature_peak
    from taichi_shock.analysis.three_gamma import load_table
    from taichi_shock.io.fields import phi_xz_field

    run_dir = Path(run_dir)
    path = run_dir / "run.h5"
    s = read_samples(path)
    if from_step is not None:
        s = s.since(from_step)
    st = compute_statistics(s)
    a = dict(st.pop("attrs"))
    arrays = {k: np.asarray(st[k], dtype=np.float64) for k in PROFILE_KEYS}
    keep = kept_samples(s.n_samples)
    for k in PER_SAMPLE_KEYS:
        arrays[k] = np.asarray(st[k], dtype=np.float32)[keep]
    arrays["count"] = np.asarray(st["count"], dtype=np.int32)[keep]
    arrays["plane_sample_index"] = keep
    for k in list(st):
        if k.startswith("hist_"):
            arrays[k] = np.asarray(st[k], dtype=np.float64)
    slabs = Slabs(np.asarray(st["slab_edges"]), s.width * s.width)
    tp = paper_temperature_of_blocks(  # the slab means of v are the statistics' <v>
        lambda: ((b.position[:, 0], b.velocity) for b in s.blocks()), slabs,
        means=st["velocity_mean"])
    arrays["T_paper"] = tp.total
    arrays["T_paper_components"] = tp.components
    arrays["T_paper_shares"] = tp.shares
    tpk, xpk = temperature_peak(tp.total, slabs.centres)
    # the x-z slice of the last sample (Figs 4-6: phi_v averaged over y in 1 d bins)
    last = s.sample(-1)
    dom = {"x_in": s.x_in, "x_out": s.x_out, "width": s.width}
    field = phi_xz_field(last.position, last.phi_v, dom, XZ_BIN_D)
    arrays["phi_xz"] = field.phi.astype(np.float32)
    arrays["phi_xz_x_edges"] = field.x_edges
    arrays["phi_xz_z_edges"] = field.z_edges

    with h5py.File(path, "r") as f:
        shock = {k: _plain(v) for k, v in f["shock"].attrs.items()} if "shock" in f else {}
        scene = {k: _plain(v) for k, v in f["scene"].attrs.items()
                 if k not in ("toml", "source_text")} if "scene" in f else {}
        if "ledger" in f:
            lg = f["ledger"]
            nl = int(lg.attrs["count"])
            led_step, led_active = lg["step"][:nl], lg["active"][:nl]
        else:
            led_step = led_active = np.zeros(0)
    summary = {}
    if (run_dir / "summary.json").is_file():
        summary = json.loads((run_dir / "summary.json").read_text())
    act = np.asarray(led_active[np.asarray(led_step) > 0], dtype=float)
    q = max(1, len(act) // 4)
    drift = float((act[-q:].mean() - act[:q].mean()) / act.mean()) if len(act) else math.nan

    phi0 = float(shock.get("phi0", scene.get("gas.phi0", math.nan)))
    delta = float(shock.get("delta", scene.get("gas.delta", math.nan)))
    table = load_table()
    meta = {
        "format": FORMAT, "version": VERSION,
        "name": str(scene.get("name", run_dir.name)),
        "case": case_of(phi0, delta), "size": size_of(s.width),
        "e": float(scene.get("particles.restitution", math.nan)),
        "phi0": phi0, "delta": delta,
        "phie": float(shock.get("phie", math.nan)),
        "u0": float(shock.get("gas_u0", 1.0)),
        "u1": float(shock.get("gas_u1", shock.get("ue_u0", math.nan))),
        "x_in": s.x_in, "x_out": s.x_out, "width_d": s.width,
        "samples": int(s.n_samples), "particle_rows": s.n_rows,
        "samples_from_step": int(s.step[0]),
        "slice_step": int(s.step[-1]), "slice_time": float(s.time[-1]),
        "statistics": {k: _plain(v) for k, v in a.items()},
        "T_paper_peak": tpk, "T_paper_x_peak": xpk,
        "three_gamma_relaxed_upstream": bool(table.relaxed(min(a["phi_upstream"],
                                                               table.phi_max))),
        "three_gamma_relaxed_downstream": bool(table.relaxed(min(a["phi_downstream"],
                                                                 table.phi_max))),
        "three_gamma_unrelaxed_from": table.unrelaxed_from,
        "count_drift_sampling": drift,
        "run": {k: summary.get(k) for k in ("status", "steps", "warmup_steps", "stationary",
                                            "active", "inserted", "deleted", "wall_s", "arch",
                                            "precision", "cpu_threads", "taichi_compile",
                                            "voronoi_backend", "dt_s")},
        "machine": summary.get("machine") or f"{platform.platform()}, {os.cpu_count()} CPUs",
        "scene": scene,
    }
    return arrays, meta


def _plain(v):
    """HDF5 attribute -> JSON value."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def export_run(run_dir: Path, out_dir: Path, machine: str | None = None,
               from_step: int | None = None) -> tuple[Path, Path]:
    """Write ``<name>.npz`` and ``<name>.json`` of one run folder into ``out_dir``;
    ``machine``: how the run was made (CPUs, threads, what else ran), kept in place of the
    platform string the folder gives; ``from_step`` as in :func:`compact_statistics`."""
    arrays, meta = compact_statistics(Path(run_dir), from_step=from_step)
    if machine:
        meta["machine"] = machine
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta["arrays"] = sorted(arrays)
    npz = out / f"{meta['name']}.npz"
    js = out / f"{meta['name']}.json"
    np.savez_compressed(npz, **arrays)
    js.write_text(json.dumps(meta, indent=1, allow_nan=True) + "\n")
    return npz, js


COUPLED_SUMMARY_KEYS = ("scene", "steps", "gas_model", "gas_residuals", "gas_converged",
                        "gas_noise_floors", "gas_within_noise", "gas_noise_test",
                        "gas_updates", "gas_anchor_shifts_d", "gas_outflow",
                        "gas_skipped_windows", "wall_s", "arch", "precision", "cpu_threads",
                        "status")


def export_coupled(run_dir: Path, out_dir: Path, command: str | None = None,
                   machine: str | None = None,
                   from_step: int | None = None) -> tuple[Path, Path | None]:
    """The compact record of a coupled-gas run (``docs/reproduction/coupled/``):
    ``<name>.json`` with the summary's gas results, the scene's Table III state, the
    contact-stress switch and every update's u, rho, p on the slabs (``/gas`` of
    ``run.h5``); the particles' compact statistics in ``stats/<name>.npz`` and ``.json``
    (:func:`export_run`: the frozen-against-coupled comparison is drawn from them); and a
    copy of the run's ``gas_profiles.png`` as ``<name>_gas_profiles.png`` when ``analyze``
    drew it; ``machine`` and ``from_step`` (the particle statistics' first sample) as in
    :func:`export_run`. Returns (json, png or None)."""
    import shutil

    from taichi_shock.io.run_reader import read_run
    from taichi_shock.physics.units import nondimensionalize
    from taichi_shock.running.scene import load_scene

    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    scene = load_scene(run_dir / "scene.toml")
    if not scene.gas.coupled:
        raise ValueError(f"{run_dir}: not a coupled-gas run (gas.model = {scene.gas.model!r})")
    g = nondimensionalize(scene).gas
    gas = read_run(run_dir, snapshots="none", samples=False).gas
    rec = {k: summary[k] for k in COUPLED_SUMMARY_KEYS if k in summary}
    if rec.get("gas_residuals"):  # the present criterion, whatever code made the run
        from taichi_shock.running.coupling import noise_test

        res = rec["gas_residuals"]
        rec["gas_noise_test"] = noise_test(res, rec.get("gas_noise_floors") or [None] * len(res),
                                           np.asarray(gas["u"]))
        rec["gas_within_noise"] = rec["gas_noise_test"] is not None
    out = Path(out_dir)
    export_run(run_dir, out / "stats", machine=machine, from_step=from_step)
    rec.update({
        "statistics": f"stats/{scene.name}.json",
        "machine": (machine or summary.get("machine")
                    or f"{platform.platform()}, {os.cpu_count()} CPUs"),
        "command": command,
        "contact_stress": bool(scene.gas.coupling_contact_stress),
        "table_iii": {"u_u0": g.u1 / g.u0, "rho_rho0": g.rho1 / g.rho0, "p_p0": g.p1 / g.p0},
        "gas_profiles": {"x": _plain(np.asarray(gas["x"])),
                         **{k: _plain(np.asarray(gas[k])) for k in ("step", "u", "rho", "p")}},
    })
    js = out / f"{scene.name}.json"
    tmp = js.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rec, indent=1, allow_nan=True) + "\n")
    os.replace(tmp, js)
    png = None
    if (run_dir / "gas_profiles.png").is_file():
        png = out / f"{scene.name}_gas_profiles.png"
        shutil.copyfile(run_dir / "gas_profiles.png", png)
    return js, png


# ---------------------------------------------------------------------------------------------
# reading back


@dataclass
class Compact:
    meta: dict
    arrays: dict

    def __getitem__(self, key):
        return self.arrays[key]

    @property
    def label(self) -> str:
        return f"e = {self.meta['e']:g}"


def load_compact(json_path: Path) -> Compact:
    json_path = Path(json_path)
    meta = json.loads(json_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{json_path}: not a compact statistics file")
    with np.load(json_path.with_suffix(".npz"), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return Compact(meta, arrays)


def load_all(data_dir: Path) -> list[Compact]:
    runs = []
    for p in sorted(Path(data_dir).glob("*.json")):
        try:
            c = load_compact(p)
        except (ValueError, OSError, KeyError):
            continue
        runs.append(c)
    return sorted(runs, key=lambda c: (c.meta["case"] or 0, c.meta["size"], c.meta["e"]))


# ---------------------------------------------------------------------------------------------
# the numbers of one run


def relaxation_length(centre: np.ndarray, vx: np.ndarray, u1: float,
                      fraction: float = RELAX_FRACTION) -> float:
    """First slab centre behind the shock where the slip <v_x> - u1 has fallen below
    ``fraction`` of its value in the first slab behind the shock (NaN: not inside)."""
    rel = _slip_fraction(centre, vx, u1)
    if rel is None:
        return math.nan
    below = np.nonzero((centre > 0) & (rel < fraction))[0]
    return float(centre[below[0]]) if len(below) else math.nan


def _slip_fraction(centre: np.ndarray, vx: np.ndarray, u1: float) -> np.ndarray | None:
    """Per slab, the slip <v_x> - u1 as a fraction of its value in the first slab behind the
    shock (None: no slab behind it)."""
    down = centre > 0
    if not down.any():
        return None
    first = int(np.argmax(down))
    return (vx - u1) / (vx[first] - u1)


def slip_left(centre: np.ndarray, vx: np.ndarray, u1: float, window) -> tuple[float, float]:
    """(fraction, <v_x>): the slip left in the x ``window`` (mean of its slabs), as
    :func:`relaxation_length` measures it, and that window's <v_x>; NaN when empty."""
    rel = _slip_fraction(centre, vx, u1)
    win = (centre >= window[0]) & (centre < window[1])
    if rel is None or not win.any():
        return math.nan, math.nan
    return float(np.mean(rel[win])), float(np.mean(vx[win]))


def sub_slab_peak(T: np.ndarray, centre: np.ndarray, x_min: float = 0.0) -> tuple[float, float]:
    """(T_peak, x_peak): the largest slab value downstream of the shock, located by the vertex
    of the parabola through the peak slab and its neighbours."""
    t = np.where(centre >= x_min, T, np.nan)
    if not np.isfinite(t).any():
        return math.nan, math.nan
    i = int(np.nanargmax(t))
    x_peak = float(centre[i])
    if 0 < i < len(T) - 1 and np.all(np.isfinite(T[i - 1:i + 2])):
        y0, y1, y2 = T[i - 1:i + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            x_peak = float(centre[i] + 0.5 * (centre[i + 1] - centre[i]) * (y0 - y2) / den)
    return float(T[i]), x_peak


def run_numbers(c: Compact) -> dict:
    """The report's numbers of one run, from its compact files alone."""
    m, a = c.meta, c.meta["statistics"]
    centre = c["slab_centre"]
    phi = c["phi"]
    down = centre > 0
    d0, d1 = a["downstream_window"]
    win = (centre >= d0) & (centre < d1)
    far = down & (centre > PLANE_DEVIATION_FROM_D)
    rel = (c["phi_plane"].astype(float) - phi[None, :]) / phi[None, :]
    dev_rms = float(np.sqrt(np.nanmean(rel[:, far] ** 2))) if far.any() else math.nan
    n_slab = phi * float(a["slab_width"]) * m["width_d"] ** 2 / (math.pi / 6.0)
    noise = float(np.sqrt(np.nanmean(1.0 / n_slab[far]))) if far.any() else math.nan
    t_peak, x_peak = sub_slab_peak(c["T_paper"], centre)
    ts_peak, xs_peak = sub_slab_peak(c["T"], centre)
    i_peak = int(np.nanargmin(np.abs(centre - x_peak))) if math.isfinite(x_peak) else None
    shares = c["T_paper_shares"]
    slip = slip_left(centre, c["velocity_mean"][:, 0], m["u1"], (d0, d1))

    def f(v):
        return None if v is None or not math.isfinite(v) else float(v)

    return {
        "case": m["case"], "e": m["e"], "size": m["size"], "samples": m["samples"],
        "name": m["name"],
        "relaxation_length_d": f(relaxation_length(centre, c["velocity_mean"][:, 0], m["u1"])),
        "phi_downstream": f(a["phi_downstream"]), "phie": f(m["phie"]),
        "slip_left_downstream": f(slip[0]),
        "phi_continuity_downstream": f(m["phi0"] * m["u0"] / slip[1]),
        "peak_T": f(t_peak), "peak_T_x_d": f(x_peak),
        "tx_share_at_peak": f(shares[i_peak, 0]) if i_peak is not None else None,
        "peak_T_spline": f(ts_peak), "peak_T_x_d_spline": f(xs_peak),
        "var_phi_v_downstream": f(float(np.nanmean(c["phi_v_var"][win]))) if win.any() else None,
        "var_phi_v_downstream_scaled":
            f(float(np.nanmean(c["phi_v_var_scaled"][win]))) if win.any() else None,
        "plane_deviation_rms": f(dev_rms),
        "plane_deviation_max_last": f(float(np.nanmax(np.abs(rel[-1, far])))) if far.any()
        else None,
        "plane_noise_rms": f(noise),
        "ks_upstream": f(a.get("ks_upstream", math.nan)),
        "ks_downstream": f(a.get("ks_downstream", math.nan)),
        "three_gamma_relaxed_downstream": m["three_gamma_relaxed_downstream"],
        "count_drift_sampling": f(m["count_drift_sampling"]),
        "wall_s": f(m["run"].get("wall_s") or math.nan),
        "machine": m["machine"], "cpu_threads": m["run"].get("cpu_threads"),
        "arch": m["run"].get("arch"),
    }


def temperature_definition_difference(c: Compact) -> dict:
    """Where the paper's T (polynomial detrending of T_1) and the spline's differ: the largest
    relative difference downstream of the shock and where, and the difference at the peak."""
    centre = c["slab_centre"]
    tp, ts = c["T_paper"], c["T"]
    down = (centre > 0) & np.isfinite(tp) & np.isfinite(ts) & (ts > 0)
    if not down.any():
        return {"max_rel": None, "x_max_rel": None, "peak_rel": None}
    rel = tp[down] / ts[down] - 1.0
    i = int(np.argmax(np.abs(rel)))
    p_paper, _ = sub_slab_peak(tp, centre)
    p_spline, _ = sub_slab_peak(ts, centre)
    return {"max_rel": float(rel[i]), "x_max_rel": float(centre[down][i]),
            "peak_rel": float(p_paper / p_spline - 1.0) if p_spline else None}


def write_numbers(runs: list[Compact], path: Path) -> list[dict]:
    rows = [run_numbers(c) for c in runs]
    Path(path).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


def missing_runs(runs: list[Compact], size: str = "full") -> list[str]:
    """Scene names of the paper's 21 runs (cases 1-3 x E_VALUES) of ``size`` with no compact
    file."""
    have = {(c.meta["case"], round(c.meta["e"], 3)) for c in runs if c.meta["size"] == size}
    return [f"case{k}_{size}_e{e:.1f}" for k in CASES for e in E_VALUES
            if (k, round(e, 3)) not in have]
