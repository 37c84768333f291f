#!/usr/bin/env python3
"""Reproduction report: the paper's case-level numbers from analysed runs of this code.

    python tools/reproduce.py runs/repro/case1_reduced_e0.4 runs/repro/case1_reduced_e0.7 ... \
        --out docs/reproduction --markdown docs/reproduction/table.md

Each RUN_DIR must hold run.h5 with /statistics (``taichi-shock run`` analyses at the end;
``taichi-shock analyze RUN_DIR`` does it again). For each run it prints and tabulates: e, the
relaxation length (where the slip <v_x> - u1 falls to 5 % of its value behind the shock),
<phi> far downstream against phie, the peak granular temperature and its location, the T_x
share at the peak, the downstream Voronoi variance, the largest plane-average deviation of
phi from the ensemble mean downstream (with the Poisson counting noise of a slab of that many
particles, and the rms deviation in excess of it), the upstream 3Gamma KS distance, and the
drift of the particle count over the samples (last quarter against first). It writes figures
across e (Figs 15, 16, 21, 25 types) to --out. Reads run files with h5py only (no Taichi).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np


def run_numbers(run_dir: Path) -> dict:
    path = Path(run_dir) / "run.h5"
    with h5py.File(path, "r") as f:
        st = f["statistics"]
        a = dict(st.attrs)
        centre = st["slab_centre"][...]
        phi = st["phi"][...]
        phi_plane = st["phi_plane"][...]
        vx = st["velocity_mean"][...][:, 0]
        shares = st["T_shares"][...]
        st_T = st["T"][...]
        var_scaled = st["phi_v_var_scaled"][...]
        var = st["phi_v_var"][...]
        sh = dict(f["shock"].attrs)
        e = float(f["scene"].attrs.get("particles.restitution", np.nan))
        name = str(f["scene"].attrs.get("name", Path(run_dir).name))
        timings = dict(f["timings"].attrs) if "timings" in f else {}
        width = float(f["domain"].attrs["width"])
        lg = f["ledger"]
        nl = int(lg.attrs["count"])
        led_step, led_active = lg["step"][:nl], lg["active"][:nl]
    u1 = float(sh.get("gas_u1", sh.get("ue_u0", np.nan)))
    phie = float(sh["phie"])
    down = centre > 0
    # relaxation length: slip relative to its first downstream slab value
    slip = vx - u1
    first = np.argmax(down)
    rel = slip / slip[first]
    below = np.nonzero(down & (rel < 0.05))[0]
    x_relax = float(centre[below[0]]) if len(below) else float("nan")
    i_peak = int(np.nanargmin(np.abs(centre - a["x_peak"])))
    T = st_T
    x_peak = float(a["x_peak"])
    if 0 < i_peak < len(T) - 1 and np.all(np.isfinite(T[i_peak - 1:i_peak + 2])):
        # vertex of the parabola through the peak slab and its neighbours (sub-slab location)
        y0, y1, y2 = T[i_peak - 1:i_peak + 2]
        h = centre[i_peak + 1] - centre[i_peak]
        den = y0 - 2 * y1 + y2
        if den < 0:
            x_peak = float(centre[i_peak] + 0.5 * h * (y0 - y2) / den)
    d0, d1 = a["downstream_window"]
    win = (centre >= d0) & (centre < d1)
    ip = int(a["plane_sample"])
    rel = (phi_plane - phi[None, :]) / phi[None, :]  # (samples, slabs)
    far = down & (centre > 10)
    # counting noise of a plane average: a slab holds N = phi w A / V_p particles on average,
    # and a Poisson count has relative sd 1/sqrt(N) (an upper bound for an equilibrium fluid,
    # whose S(0) < 1; a clustering granular gas can exceed it)
    n_slab = phi * float(a["slab_width"]) * width**2 / (np.pi / 6.0)
    noise_rms = float(np.sqrt(np.nanmean(1.0 / n_slab[far])))
    dev_rms = float(np.sqrt(np.nanmean(rel[:, far] ** 2)))
    # stationarity during sampling: the active count (ledger rows, one per sample) in the last
    # quarter of the samples against the first quarter
    act = led_active[led_step > 0].astype(float)
    q = max(1, len(act) // 4)
    drift = float((act[-q:].mean() - act[:q].mean()) / act.mean()) if len(act) else float("nan")
    return {
        "run": name, "e": e, "x_relax_d": x_relax, "count_drift_sampling": drift,
        "phi_downstream": float(a["phi_downstream"]), "phie": phie,
        "T_peak": float(a["T_peak"]), "x_peak_d": x_peak,
        "Tx_share_at_peak": float(shares[i_peak, 0]),
        "Tx_share_downstream_range": [float(np.nanmin(shares[down, 0])),
                                      float(np.nanmax(shares[down, 0]))],
        "phi_v_var_downstream": float(np.nanmean(var[win])),
        "phi_v_var_scaled_downstream": float(np.nanmean(var_scaled[win])),
        "plane_dev_max_downstream": float(np.nanmax(np.abs(rel[ip, far]))),
        "plane_dev_rms_downstream": dev_rms,
        "plane_noise_rms_downstream": noise_rms,
        "plane_excess_rms_downstream": float(np.sqrt(max(dev_rms**2 - noise_rms**2, 0.0))),
        "ks_upstream": float(a.get("ks_upstream", np.nan)),
        "n_samples": int(a["n_samples"]),
        "wall_s": float(timings.get("wall_s", np.nan)) if timings else float("nan"),
    }


def _case(row: dict) -> str:
    return row["run"].rsplit("_e", 1)[0]


def figures(rows: list[dict], out: Path) -> list[Path]:
    """Across e, one line per case (scene name without its _e suffix)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    cases = sorted({_case(r) for r in rows})
    panels = [("T_peak", "peak T / a0^2", "peak_temperature_vs_e.png"),
              ("x_peak_d", "x of peak T / d", "peak_location_vs_e.png"),
              ("phi_v_var_scaled_downstream", "downstream var(phi_v) / upstream",
               "voronoi_variance_vs_e.png"),
              ("Tx_share_at_peak", "T_x / 3T at the peak", "tx_share_vs_e.png")]
    paths = []
    for key, label, name in panels:
        fig, ax = plt.subplots(figsize=(4.8, 3.6))
        for c in cases:
            rs = sorted((r for r in rows if _case(r) == c), key=lambda r: r["e"])
            ax.plot([r["e"] for r in rs], [r[key] for r in rs], "o-", label=c)
        ax.set_xlabel("e")
        ax.set_ylabel(label)
        if key in ("T_peak", "phi_v_var_scaled_downstream"):
            ax.set_yscale("log")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        paths.append(p)
        plt.close(fig)
    return paths


def markdown(rows: list[dict]) -> str:
    head = ("| run | e | relax. length (d) | <phi> downstream / phie | peak T (a0^2) | x peak (d) "
            "| T_x share at peak | var(phi_v) downstream (scaled) | plane dev. max / rms "
            "| Poisson noise rms / excess rms | KS up | count drift while sampling |")
    lines = [head, "|" + "---|" * 12]
    for r in sorted(rows, key=lambda r: (r["run"], r["e"])):
        lines.append(
            f"| {r['run']} | {r['e']:.1f} | {r['x_relax_d']:.0f} | {r['phi_downstream']:.3f} / "
            f"{r['phie']:.4f} | {r['T_peak']:.3g} | {r['x_peak_d']:.1f} | "
            f"{r['Tx_share_at_peak']:.2f} | {r['phi_v_var_downstream']:.3g} "
            f"({r['phi_v_var_scaled_downstream']:.2f}) | {r['plane_dev_max_downstream']:.1%} / "
            f"{r['plane_dev_rms_downstream']:.1%} | {r['plane_noise_rms_downstream']:.1%} / "
            f"{r['plane_excess_rms_downstream']:.1%} | {r['ks_upstream']:.3f} | "
            f"{r['count_drift_sampling']:+.1%} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="analysed run folders")
    ap.add_argument("--out", default="docs/reproduction", help="figure folder")
    ap.add_argument("--markdown", help="write the table here")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args()
    rows = [run_numbers(Path(r)) for r in args.runs]
    print(markdown(rows))
    for p in figures(rows, Path(args.out)):
        print(f"wrote {p}")
    if args.markdown:
        Path(args.markdown).write_text(markdown(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
