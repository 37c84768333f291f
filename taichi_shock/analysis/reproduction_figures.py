"""The reproduction report's figures, drawn from compact statistics alone
(:mod:`taichi_shock.analysis.reproduction`): every figure type of the paper's section IV for
each case (:func:`case_figures`), the travelling-wave model, the 3Gamma reference and the
isolated particle (:func:`write_figures` draws them all)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from taichi_shock.analysis.reproduction import (
    RELAX_FRACTION,
    SLICE_E,
    Compact,
    sub_slab_peak,
)

# ---------------------------------------------------------------------------------------------
# figures


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _pick(runs: list[Compact], targets=SLICE_E) -> list[Compact]:
    """For each target e, the run nearest to it (each run at most once), in target order."""
    out, used = [], set()
    for t in targets:
        cands = [c for c in runs if id(c) not in used]
        if not cands:
            break
        c = min(cands, key=lambda c: abs(c.meta["e"] - t))
        if abs(c.meta["e"] - t) < 0.051:
            out.append(c)
            used.add(id(c))
    return out


def _colour(e: float):
    import matplotlib

    return matplotlib.colormaps["viridis"]((e - 0.4) / 0.6 * 0.9)


def case_figures(runs: list[Compact], prefix: str, out: Path) -> list[Path]:
    """Every per-case figure of section IV from the compact files of one case and size."""
    plt = _plt()
    written = []
    runs = sorted(runs, key=lambda c: c.meta["e"])

    def save(fig, name):
        p = out / f"{prefix}_{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)

    def shock(ax):
        ax.axvline(0.0, color="g", lw=0.8)

    # Figs 4-6: x-z slices of phi_v at e = 1, 0.7, 0.4
    sl = _pick(runs)
    if sl:
        w = sl[0].meta["x_out"] - sl[0].meta["x_in"]
        h = sl[0].meta["width_d"]
        fig, axs = plt.subplots(len(sl), 1, squeeze=False,
                                figsize=(10, 0.6 + len(sl) * max(1.2, 9.0 * h / w + 0.5)))
        for ax, c in zip(axs[:, 0], sl, strict=True):
            mesh = ax.pcolormesh(c["phi_xz_x_edges"], c["phi_xz_z_edges"],
                                 np.ma.masked_invalid(c["phi_xz"]), cmap="inferno", vmin=0,
                                 vmax=0.6, shading="flat")
            shock(ax)
            ax.set_aspect("equal")
            ax.set_ylabel("z / d")
            ax.set_title(f"{c.label}, t = {c.meta['slice_time']:.4g} d/a0 (last sample)",
                         fontsize=8)
        axs[-1, 0].set_xlabel("x / d")
        fig.colorbar(mesh, ax=axs[:, 0].tolist(), label=r"$\phi_V$ (mean over y)",
                     fraction=0.03, pad=0.01)
        p = out / f"{prefix}_phi_xz.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)

    # Figs 7-9: ensemble against plane averages of phi and v_x
    ref = _pick(runs, (0.7,)) or runs[-1:]
    ref = ref[0]
    fig, axs = plt.subplots(1, 2, figsize=(11, 3.8))
    for c in runs:
        axs[0].plot(c["slab_centre"], c["phi"], "-", color=_colour(c.meta["e"]), lw=1.2,
                    label=rf"$\langle\phi\rangle$, {c.label}")
        axs[1].plot(c["slab_centre"], c["velocity_mean"][:, 0], "-", color=_colour(c.meta["e"]),
                    lw=1.2, label=rf"$\langle v_x\rangle$, {c.label}")
    axs[0].plot(ref["slab_centre"], ref["phi_plane"][-1], "ko", ms=3,
                label=rf"plane average, {ref.label}, last sample")
    axs[1].plot(ref["slab_centre"], ref["vx_plane"][-1], "ko", ms=3,
                label=rf"plane average, {ref.label}, last sample")
    axs[0].axhline(ref.meta["phie"], color="0.5", ls=":", lw=0.8, label=r"$\phi_e$")
    axs[1].axhline(ref.meta["u1"], color="0.5", ls=":", lw=0.8, label=r"$u_e$")
    for ax, lab in zip(axs, (r"$\phi$", r"$v_x / a_0$"), strict=True):
        shock(ax)
        ax.set_xlabel("x / d")
        ax.set_ylabel(lab)
        ax.legend(fontsize=6)
    save(fig, "averages")

    # Figs 10-12: Voronoi histograms upstream and downstream against 3Gamma, three e
    hs = [c for c in _pick(runs) if "hist_upstream_edges" in c.arrays]
    if hs:
        fig, axs = plt.subplots(2, len(hs), figsize=(3.6 * len(hs), 6), squeeze=False)
        for j, c in enumerate(hs):
            for i, n in enumerate(("upstream", "downstream")):
                ax = axs[i, j]
                if f"hist_{n}_edges" not in c.arrays:
                    ax.set_axis_off()
                    continue
                e = c[f"hist_{n}_edges"]
                xc = 0.5 * (e[1:] + e[:-1])
                ax.bar(xc, c[f"hist_{n}_density"], width=np.diff(e), color="C2", alpha=0.6,
                       label="DEM")
                ax.plot(xc, c[f"hist_{n}_3gamma"], "C0-", label=r"3$\Gamma$")
                st = c.meta["statistics"]
                note = ""
                if n == "downstream" and not c.meta["three_gamma_relaxed_downstream"]:
                    note = r" (3$\Gamma$ rows not fully relaxed)"
                ax.set_title(f"{c.label}, {n}, <phi> = {st[f'phi_{n}']:.3f}\n"
                             f"KS = {st.get(f'ks_{n}', float('nan')):.3f}{note}", fontsize=7)
                ax.set_xlabel(r"$V / V_p$")
                ax.legend(fontsize=7)
        save(fig, "voronoi_histograms")

    # Figs 14, 20, 23: scaled temperature; Figs 15, 21, 25: peak T and its location vs e
    fig, ax = plt.subplots(figsize=(6.4, 4))
    peaks = []
    for c in runs:
        tp, xp = sub_slab_peak(c["T_paper"], c["slab_centre"])
        peaks.append((c.meta["e"], tp, xp))
        if math.isfinite(tp) and tp > 0 and xp:
            ax.plot(c["slab_centre"] / xp, c["T_paper"] / tp, ".-", ms=3,
                    color=_colour(c.meta["e"]), label=c.label)
    ax.set_xlabel(r"$x / x_{peak}$")
    ax.set_ylabel(r"$T / T_{peak}$")
    ax.set_xlim(left=-1)
    ax.legend(fontsize=7)
    save(fig, "temperature_scaled")

    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    es = [p[0] for p in peaks]
    axs[0].plot(es, [p[1] for p in peaks], "ko-")
    axs[0].set_ylabel(r"peak $T / a_0^2$")
    axs[1].plot(es, [p[2] for p in peaks], "ko-")
    axs[1].set_ylabel(r"$x_{peak} / d$")
    for ax in axs:
        ax.set_xlabel("e")
    save(fig, "peak_temperature")

    # Figs 16, 22: Voronoi variance profiles with the 3Gamma curve
    fig, ax = plt.subplots(figsize=(6.4, 4))
    for c in runs:
        ax.plot(c["slab_centre"], c["phi_v_var_scaled"], ".-", ms=3, color=_colour(c.meta["e"]),
                label=c.label)
    ax.plot(ref["slab_centre"], ref["phi_v_var_3gamma_scaled"], "k--",
            label=r"3$\Gamma$ at the local $\langle\phi\rangle$")
    shock(ax)
    ax.set_xlabel("x / d")
    ax.set_ylabel(r"$\langle\phi_v'^2\rangle$ / upstream value")
    ax.legend(fontsize=7)
    save(fig, "voronoi_variance")

    # Figs 17, 19, 23: mean velocity relaxation for all e
    fig, axs = plt.subplots(1, 2, figsize=(11, 3.8))
    for c in runs:
        xc, vx = c["slab_centre"], c["velocity_mean"][:, 0]
        axs[0].plot(xc, vx, "-", color=_colour(c.meta["e"]), label=c.label)
        down = xc > 0
        if down.any():
            first = int(np.argmax(down))
            slip = (vx - c.meta["u1"]) / (vx[first] - c.meta["u1"])
            axs[1].semilogy(xc[down], np.abs(slip[down]), "-", color=_colour(c.meta["e"]),
                            label=c.label)
    axs[0].axhline(ref.meta["u1"], color="0.5", ls=":", lw=0.8)
    axs[1].axhline(RELAX_FRACTION, color="0.5", ls=":", lw=0.8, label="5 %")
    shock(axs[0])
    axs[0].set_ylabel(r"$\langle v_x\rangle / a_0$")
    axs[1].set_ylabel(r"slip $(\langle v_x\rangle - u_e)$ / its value behind the shock")
    for ax in axs:
        ax.set_xlabel("x / d")
        ax.legend(fontsize=7)
    save(fig, "velocity")

    # Figs 18, 24: temperature components and their shares
    fig, axs = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for c in runs:
        for j in range(3):
            axs[0, j].plot(c["slab_centre"], c["T_paper_components"][:, j], "-",
                           color=_colour(c.meta["e"]), label=c.label)
            axs[1, j].plot(c["slab_centre"], c["T_paper_shares"][:, j], "-",
                           color=_colour(c.meta["e"]), label=c.label)
    for j, lab in enumerate("xyz"):
        axs[0, j].set_ylabel(rf"$T_{lab} / a_0^2$")
        axs[1, j].set_ylabel(rf"$T_{lab} / 3T$")
        axs[1, j].set_ylim(0, 1)
        axs[1, j].set_xlabel("x / d")
        for i in range(2):
            shock(axs[i, j])
    axs[0, 0].legend(fontsize=7)
    save(fig, "temperature_components")

    # the two temperature definitions
    fig, ax = plt.subplots(figsize=(6.4, 4))
    for c in runs:
        ax.plot(c["slab_centre"], c["T_paper"], "-", color=_colour(c.meta["e"]),
                label=f"{c.label}, paper (polynomial)")
        ax.plot(c["slab_centre"], c["T"], ":", color=_colour(c.meta["e"]),
                label=f"{c.label}, spline")
    shock(ax)
    ax.set_xlabel("x / d")
    ax.set_ylabel(r"$T / a_0^2$")
    ax.legend(fontsize=6)
    save(fig, "temperature_definitions")
    return written


def wave_model_figure(path: Path) -> Path:
    """Fig. 13: the 3Gamma averaged over one wavelength at each case's phi_e, several A."""
    from taichi_shock.analysis.three_gamma import FCC_VOLUME, load_table, wave_average_pdf

    plt = _plt()
    table = load_table()
    panels = [(0.5648, (0.0, 0.002, 0.004)), (0.2564, (0.0, 0.05, 0.1, 0.2)),
              (0.3063, (0.0, 0.05, 0.1, 0.2))]
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.8))
    for k, (ax, (phi, amps)) in enumerate(zip(axs, panels, strict=True)):
        hi = float(table.distribution(phi).ppf(0.9995)) * 2.0
        x = np.linspace(1e-6, hi, 800)
        for a in amps:
            ax.plot(x + FCC_VOLUME, wave_average_pdf(x, phi, a, table), label=f"A = {a:g}")
        ax.set_title(rf"case {k + 1}: $\phi_e$ = {phi:g}", fontsize=9)
        ax.set_xlabel(r"$V / V_p$")
        ax.legend(fontsize=7)
    axs[0].set_ylabel("pdf")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def three_gamma_figure(path: Path) -> Path:
    """The 3Gamma reference: var(phi_v) of the hard-sphere samples and of the table."""
    from taichi_shock.analysis.three_gamma import load_table

    plt = _plt()
    t = load_table()
    ph = np.linspace(0.005, t.phi_max, 80)
    fig, ax = plt.subplots(figsize=(6.4, 4))
    ax.plot(ph, t.var_phi_v(ph), "k-", label=r"3$\Gamma$ table (interpolated)")
    rows = t.rows
    ok = [r for r in rows if r.get("equilibrium_ok", True)]
    bad = [r for r in rows if not r.get("equilibrium_ok", True)]
    ax.errorbar([r["phi"] for r in ok], [r["var_phi_v_sample"] for r in ok],
                yerr=[r["var_phi_v_sample_err"] for r in ok], fmt="o", ms=4, color="C0",
                label="hard-sphere samples")
    if bad:
        ax.plot([r["phi"] for r in bad], [r["var_phi_v_sample"] for r in bad], "o", ms=4,
                mfc="none", color="C3", label="samples not fully relaxed")
    chk = t.data.get("independent_check", {}).get("rows", [])
    if chk:
        ax.errorbar([r["phi"] for r in chk], [r["var_phi_v_sample"] for r in chk],
                    yerr=[r["var_phi_v_sample_err"] for r in chk], fmt="s", ms=4, color="C1",
                    label="independent check (other seed, other N)")
    ax.set_xlabel(r"$\phi$")
    ax.set_ylabel(r"var($\phi_v$)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def isolated_particle_figure(path: Path, work: Path) -> Path | None:
    """Fig. 3: ``taichi-shock particle --case 1`` (one isolated particle through the shock);
    returns None where the command cannot run here."""
    import shutil
    import subprocess
    import sys

    work = Path(work)
    r = subprocess.run([sys.executable, "-m", "taichi_shock.cli", "particle", "--case", "1",
                        "--out", str(work), "--arch", "cpu"], capture_output=True, text=True)
    src = work / "force_history.png"
    if r.returncode != 0 or not src.is_file():
        return None
    shutil.copyfile(src, path)
    return Path(path)


def coupled_comparison_figure(frozen: Compact | None, coupled: Compact, record: dict,
                              path: Path) -> Path:
    """Frozen against coupled gas for one case and e: the particles' and the gas's mean
    velocity, the slip, the granular temperature (the paper's definition) and var(phi_v)
    along x. The coupled gas is its last update (``record["gas_profiles"]``); the frozen gas
    the paper's step to Table III's u1 at x = 0."""
    plt = _plt()
    g = record["gas_profiles"]
    gx, gu = np.asarray(g["x"], dtype=float), np.asarray(g["u"][-1], dtype=float)
    fig, ax = plt.subplots(2, 2, figsize=(10.5, 6.5), sharex=True)
    runs = [(r, lab, col) for r, lab, col in ((frozen, "frozen gas", "C0"),
                                              (coupled, "coupled gas", "C3")) if r is not None]
    for r, lab, col in runs:
        x = r["slab_centre"]
        vx = r["velocity_mean"][:, 0]
        if r is coupled:
            ug = np.interp(x, gx, gu)
            ax[0, 0].plot(gx, gu, "--", color=col, lw=1.0, label=f"{lab}: gas u")
        else:
            ug = np.where(x < 0.0, r.meta["u0"], r.meta["u1"])
            ax[0, 0].step(x, ug, "--", color=col, lw=1.0, where="mid", label=f"{lab}: gas u")
        ax[0, 0].plot(x, vx, "-", color=col, lw=1.4, label=f"{lab}: particles <v_x>")
        ax[0, 1].plot(x, vx - ug, "-", color=col, lw=1.4, label=lab)
        ax[1, 0].plot(x, r["T_paper"], "-", color=col, lw=1.4, label=lab)
        ax[1, 1].plot(x, r["phi_v_var"], "-", color=col, lw=1.4, label=lab)
    for a, yl in zip(ax.ravel(), ("u / a0", "slip <v_x> - u  (a0)", "T (a0^2)",
                                  "var(phi_v)"), strict=True):
        a.set_ylabel(yl)
        a.axvline(0.0, color="0.6", lw=0.6)
        a.grid(alpha=0.3)
    ax[0, 0].legend(fontsize=7)
    ax[1, 0].legend(fontsize=8)
    for a in ax[1]:
        a.set_xlabel("x / d (shock at 0)")
    name = record.get("scene", "coupled")
    fig.suptitle(f"{name}: frozen against coupled gas (e = {coupled.meta['e']:g})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_figures(runs: list[Compact], out: Path, particle: bool = True) -> list[Path]:
    """Every figure of the report into ``out``: per case from the compact files of the size
    the report uses (full size where a case has any, else reduced; the other size's figures
    of that case are removed from ``out``), plus Fig. 3 (``particle``), Fig. 13 and the
    3Gamma reference (no run data needed)."""
    import tempfile

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    groups: dict = {}
    for c in runs:
        groups.setdefault((c.meta["case"], c.meta["size"]), []).append(c)
    for (case, size), rs in sorted(groups.items(), key=lambda kv: (kv[0][0] or 0, kv[0][1])):
        prefix = f"case{case}_{size}" if case else f"other_{size}"
        if size == "reduced" and (case, "full") in groups:
            for old in out.glob(f"{prefix}_*.png"):
                old.unlink()
            continue
        written += case_figures(rs, prefix, out)
    written.append(wave_model_figure(out / "wave_model.png"))
    written.append(three_gamma_figure(out / "three_gamma_variance.png"))
    if particle:
        with tempfile.TemporaryDirectory() as tmp:
            p = isolated_particle_figure(out / "isolated_particle.png", Path(tmp))
        if p is not None:
            written.append(p)
    return written
