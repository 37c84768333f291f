"""PNG figures of ``taichi-shock analyze`` (matplotlib, Agg backend): the paper's figure types.

    phi.png                    <phi> (eq 27) and the plane average at one time     (Figs 7-9a)
    velocity.png               <v_x>, its smooth fit and a plane average           (Figs 7-9b)
    temperature_scaled.png     T / T_peak against x / x_peak                       (Figs 14, 20)
    temperature_components.png T_j / (3T), the component shares                    (Fig 18)
    voronoi_variance.png       <phi_v'^2> / upstream value, with the 3Gamma curve  (Figs 16, 22)
    voronoi_histograms.png     V/V_p histograms upstream and downstream vs 3Gamma   (Figs 10-12)
    gas_profiles.png           coupled gas only: gas u (updates), particle <v_x>, slip, residuals

:func:`wave_model_figure` draws the travelling-wave 3Gamma (eq 38) for several amplitudes
(Fig. 13); ``taichi-shock threegamma --phi PHI --wave A ... --plot FILE`` calls it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def write_figures(stats: dict, out_dir: Path) -> list[Path]:
    plt = _plt()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    a = stats["attrs"]
    xc = stats["slab_centre"]
    ip = a["plane_sample"]
    written = []

    def save(fig, name):
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    fig, ax = plt.subplots(figsize=(6.4, 4))
    ax.plot(xc, stats["phi"], "k-", label=r"$\langle\phi\rangle$ (counting, eq 27)")
    ax.plot(xc, stats["phi_plane"][ip], "C0o-", ms=3, lw=0.8,
            label=rf"$\overline{{\phi}}$ at $t$ = {a['plane_sample_time']:.4g}")
    ax.plot(xc, stats["phi_harmonic"], "C1--", lw=0.8, label="Voronoi estimate (eq 28)")
    ax.axvline(0.0, color="g", lw=0.8)
    ax.set_xlabel("x / d")
    ax.set_ylabel(r"$\phi$")
    ax.legend(fontsize=8)
    save(fig, "phi.png")

    fig, ax = plt.subplots(figsize=(6.4, 4))
    ax.plot(xc, stats["velocity_mean"][:, 0], "k-", label=r"$\langle v_x\rangle$")
    ax.plot(xc, stats["vx_fit"], "C3:", label="smooth fit (spline)")
    ax.plot(xc, stats["vx_plane"][ip], "C0o-", ms=3, lw=0.8,
            label=rf"$\overline{{v_x}}$ at $t$ = {a['plane_sample_time']:.4g}")
    ax.axvline(0.0, color="g", lw=0.8)
    ax.set_xlabel("x / d")
    ax.set_ylabel(r"$v_x / a_0$")
    ax.legend(fontsize=8)
    save(fig, "velocity.png")

    fig, ax = plt.subplots(figsize=(6.4, 4))
    if np.isfinite(a["T_peak"]) and a["T_peak"] > 0 and a["x_peak"] != 0:
        ax.plot(xc / a["x_peak"], stats["T"] / a["T_peak"], "k.-")
        ax.set_xlabel(r"$x / x_{peak}$")
        ax.set_ylabel(r"$T / T_{peak}$")
        ax.set_title(rf"$T_{{peak}}$ = {a['T_peak']:.4g} $a_0^2$ at $x$ = {a['x_peak']:.4g} d",
                     fontsize=9)
    else:
        ax.plot(xc, stats["T"], "k.-")
        ax.set_xlabel("x / d")
        ax.set_ylabel(r"$T / a_0^2$")
    save(fig, "temperature_scaled.png")

    fig, axs = plt.subplots(1, 2, figsize=(9, 3.8))
    for j, lab in enumerate("xyz"):
        axs[0].plot(xc, stats["T_components"][:, j], f"C{j}.-", ms=3, label=f"$T_{lab}$")
        axs[1].plot(xc, stats["T_shares"][:, j], f"C{j}.-", ms=3, label=f"$T_{lab}/3T$")
    for ax in axs:
        ax.axvline(0.0, color="g", lw=0.8)
        ax.set_xlabel("x / d")
        ax.legend(fontsize=8)
    axs[0].set_ylabel(r"$T_j / a_0^2$")
    axs[1].set_ylabel("share")
    axs[1].set_ylim(0, 1)
    save(fig, "temperature_components.png")

    fig, ax = plt.subplots(figsize=(6.4, 4))
    ax.plot(xc, stats["phi_v_var_scaled"], "k.-",
            label=r"DEM $\langle\phi_v'^2\rangle$ / upstream")
    ax.plot(xc, stats["phi_v_var_3gamma_scaled"], "C0-",
            label=rf"3$\Gamma$ at local $\langle\phi\rangle$ / at $\phi$ = "
                  rf"{a['phi_reference']:.3g}")
    ax.axvline(0.0, color="g", lw=0.8)
    ax.set_xlabel("x / d")
    ax.set_ylabel("scaled variance of $\\phi_v$")
    ax.legend(fontsize=8)
    save(fig, "voronoi_variance.png")

    names = [n for n in ("upstream", "downstream") if f"hist_{n}_edges" in stats]
    if names:
        fig, axs = plt.subplots(1, len(names), figsize=(4.6 * len(names), 3.8), squeeze=False)
        for ax, n in zip(axs[0], names, strict=True):
            e = stats[f"hist_{n}_edges"]
            c = 0.5 * (e[1:] + e[:-1])
            ax.bar(c, stats[f"hist_{n}_density"], width=np.diff(e), color="C2", alpha=0.6,
                   label="DEM")
            ax.plot(c, stats[f"hist_{n}_3gamma"], "C0-", label=r"3$\Gamma$")
            w = a[f"{n}_window"]
            ax.set_title(f"{n} x in [{w[0]:.4g}, {w[1]:.4g}] d, <phi> = {a[f'phi_{n}']:.3f}\n"
                         f"KS = {a.get(f'ks_{n}', float('nan')):.3f}", fontsize=8)
            ax.set_xlabel(r"$V / V_p$")
            ax.set_ylabel("pdf")
            ax.legend(fontsize=8)
        save(fig, "voronoi_histograms.png")
    return written


def wave_model_figure(phi: float, amplitudes, path: Path, weighting: str = "particles") -> Path:
    """Fig. 13: the 3Gamma of V/V_p averaged over one wavelength, for each amplitude."""
    from taichi_shock.analysis.three_gamma import FCC_VOLUME, load_table, wave_average_pdf

    plt = _plt()
    table = load_table()
    base = table.distribution(phi)
    hi = float(base.ppf(0.9995)) * 2.0
    x = np.linspace(1e-6, hi, 1500)
    fig, ax = plt.subplots(figsize=(6.4, 4))
    for a in [0.0, *[float(v) for v in amplitudes if v > 0]]:
        ax.plot(x + FCC_VOLUME, wave_average_pdf(x, phi, a, table, weighting=weighting),
                label=f"A = {a:g}")
    ax.set_xlabel(r"$V / V_p$")
    ax.set_ylabel("pdf")
    ax.set_title(rf"3$\Gamma$ over one wavelength, $\langle\phi\rangle$ = {phi:g} ({weighting})",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def gas_profiles_figure(gas: dict, stats: dict | None, path: Path) -> Path:
    """The coupled gas (``RunData.gas``): gas velocity of the first, middle and last update
    with the particles' <v_x> (when ``stats`` has it) and the slip u - <v_x>, ρ and p of the
    last update, and the fixed-point residual per update."""
    plt = _plt()
    x = gas["x"]
    n = len(gas["step"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    ax = axes[0]
    for k in sorted({0, n // 2, n - 1}):
        ax.plot(x, gas["u"][k], "-", lw=1.0,
                label=f"gas u, update {int(gas['iteration'][k])} (step {int(gas['step'][k])})")
    if stats is not None and "velocity_mean" in stats:
        xc = stats["slab_centre"]
        vx = stats["velocity_mean"][:, 0]
        ax.plot(xc, vx, "k--", lw=1.0, label=r"particles $\langle v_x\rangle$")
        ax.plot(xc, np.interp(xc, x, gas["u"][n - 1]) - vx, "C3:", label="slip (last update)")
    ax.axvline(0.0, color="g", lw=0.8)
    ax.set_xlabel("x / d")
    ax.set_ylabel("velocity / a0")
    ax.legend(fontsize=7)
    ax = axes[1]
    ax.plot(x, gas["rho"][n - 1], "C0-", label=r"$\rho/\rho_0$")
    p_last = gas["p"][n - 1]
    ax.plot(x, p_last / p_last[0], "C1-", label="p / p(first slab)")
    ax.set_xlabel("x / d")
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.semilogy(gas["iteration"], np.maximum(gas["residual"], 1e-16), "ko-", ms=3)
    ax.set_xlabel("update")
    ax.set_ylabel("residual max |du|/|u|")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
