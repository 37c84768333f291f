#!/usr/bin/env python3
"""The paper's reproduction: compact statistics of runs, every figure, numbers.json, the report.

    python tools/reproduce.py export RUN_DIR... [--data docs/reproduction/data]
    python tools/reproduce.py figures [--data DIR] [--out docs/reproduction]
    python tools/reproduce.py report  [--data DIR] [--out docs/reproduction] \
        [--markdown docs/reproduction.md]

``export`` reduces each run folder (run.h5 with /samples) to ``<name>.npz`` + ``<name>.json``
(taichi_shock.analysis.reproduction; well under 1 MB per run). ``figures`` redraws every figure
of the report from those files alone (no run.h5 needed) and writes ``numbers.json`` (one
object per run); ``report`` does the same and writes the Markdown report with its tables
filled from the numbers. Missing runs are listed, never fatal.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from taichi_shock.analysis import reproduction as rp  # noqa: E402
from taichi_shock.analysis.reproduction_figures import (  # noqa: E402
    coupled_comparison_figure,
    write_figures,
)

sys.path.insert(0, str(ROOT / "tools"))
from make_scenes import CASES as PAPER_CASES  # noqa: E402  (phi0, delta, downstream_d)

DEFAULT_DATA = ROOT / "docs" / "reproduction" / "data"
DEFAULT_OUT = ROOT / "docs" / "reproduction"
DEFAULT_REPORT = ROOT / "docs" / "reproduction.md"
FIGURE_TYPES = [
    ("phi_xz", "Figs 4-6", "Voronoi phi on the x-z plane (mean over y, 1 d bins), last sample, "
                           "e = 1, 0.7, 0.4"),
    ("averages", "Figs 7-9", "ensemble averages of phi and v_x for every e, with one plane "
                             "average (e = 0.7, last sample)"),
    ("voronoi_histograms", "Figs 10-12", "Voronoi volume histograms upstream and downstream "
                                         "against the 3Gamma at each window's <phi>"),
    ("temperature_scaled", "Figs 14, 20, 23", "T / T_peak against x / x_peak (paper's T)"),
    ("peak_temperature", "Figs 15, 21, 25", "peak T and its location against e"),
    ("voronoi_variance", "Figs 16, 22", "var(phi_v) scaled by its upstream value, with the "
                                        "3Gamma at the local <phi>"),
    ("velocity", "Figs 17, 19, 23", "<v_x> and the slip's relaxation for every e"),
    ("temperature_components", "Figs 18, 24", "T_x, T_y, T_z and their shares (paper's T)"),
    ("temperature_definitions", "section III C", "the paper's T against the spline's"),
]


def _span(values, fmt: str) -> str:
    """'lo to hi' of the values in ``fmt``, or the one value when they all print alike."""
    lo, hi = format(min(values), fmt), format(max(values), fmt)
    return lo if lo == hi else f"{lo} to {hi}"


def cmd_export(args) -> int:
    rc = 0
    for run in args.runs:
        try:
            npz, js = rp.export_run(Path(run), Path(args.data), machine=args.machine,
                                    from_step=args.from_step)
        except (OSError, ValueError, KeyError) as exc:
            print(f"{run}: {exc}", file=sys.stderr)
            rc = 1
            continue
        size = npz.stat().st_size + js.stat().st_size
        print(f"{run} -> {npz.name}, {js.name} ({size / 1024:.0f} KiB)")
    return rc


def cmd_export_coupled(args) -> int:
    rc = 0
    for run in args.runs:
        try:
            js, png = rp.export_coupled(Path(run), Path(args.data), command=args.command,
                                         machine=args.machine, from_step=args.from_step)
        except (OSError, ValueError, KeyError) as exc:
            print(f"{run}: {exc}", file=sys.stderr)
            rc = 1
            continue
        print(f"{run} -> {js.name}" + (f", {png.name}" if png else ""))
    return rc


def _figures(args) -> tuple[list, list[dict], list[Path]]:
    runs = rp.load_all(Path(args.data))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = rp.write_numbers(runs, out / "numbers.json")
    figs = write_figures(runs, out, particle=not args.no_particle)
    print(f"{len(runs)} runs in {args.data}; wrote {out / 'numbers.json'}")
    for p in figs:
        print(f"  wrote {p}")
    missing = rp.missing_runs(runs, "full")
    if missing:
        print(f"  full-size runs without compact data ({len(missing)}): {' '.join(missing)}")
    return runs, rows, figs


def cmd_figures(args) -> int:
    _figures(args)
    return 0


def cmd_report(args) -> int:
    runs, rows, figs = _figures(args)
    md = Path(args.markdown)
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(report(runs, rows, figs, Path(args.out), md.parent))
    print(f"  wrote {md}")
    return 0


# ---------------------------------------------------------------------------------------------
# the report


def _fmt(v, spec=".3g", none="-"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return format(v, spec)


def _trend(rows: list[dict], key: str) -> float | None:
    """Sign of the rank correlation of ``key`` with e (None with fewer than 3 runs)."""
    pts = [(r["e"], r[key]) for r in rows if r.get(key) is not None]
    if len(pts) < 3:
        return None
    import numpy as np
    from scipy import stats

    e, v = np.array(pts).T
    return float(stats.spearmanr(e, v).statistic)


def _rows_of(rows: list[dict], case: int) -> tuple[str | None, list[dict]]:
    """The rows of a case: full size where any exist, else reduced."""
    for size in ("full", "reduced"):
        rs = sorted((r for r in rows if r["case"] == case and r["size"] == size),
                    key=lambda r: r["e"])
        if rs:
            return size, rs
    return None, []


PAPER_RELAX = {1: 50.0, 2: 200.0, 3: 400.0}
REPRESENTATIVE_RELAX = {1: 43.0, 2: 173.0, 3: 313.0}
"""The representative particle's relaxation length (5 % of the slip left), d: one particle
with the same force laws and phi from continuity, `taichi-shock particle --case N
--volume-fraction continuity` (docs/model.md section 3 gives the commands)."""
REPRESENTATIVE_RELAX_1PCT = {1: 58.0, 2: 328.0, 3: 657.0}
"""The same particle's distance to 1 % of the slip left, d."""
MIN_CONTRAST = 0.01
"""How far (relative) peak T must rise at both ends of the e range above its lowest value for
the report to call that a minimum (the values of two e within it are a plateau)."""


def statement_rows(case: int, rs: list[dict], all_rows: list[dict]) -> list[tuple[str, str, str]]:
    """(paper, this code, verdict with reason) for the paper's statements about ``case``."""
    out = []
    es = ", ".join(f"{r['e']:g}" for r in rs)

    # relaxation length
    lens = [r["relaxation_length_d"] for r in rs]
    fin = [v for v in lens if v is not None]
    paper = PAPER_RELAX[case]
    code = f"{', '.join(_fmt(v, '.0f', 'not reached') for v in lens)} d (e = {es})"
    if not fin:
        v = "not resolved: the slip stays above 5 % inside the domain"
    elif all(abs(v / paper - 1) <= 0.3 for v in fin) and len(fin) == len(lens):
        v = ("agrees (within 30 %; a little shorter is expected: averaging (1 - phi_v)^-3.7 "
             "over fluctuating phi_v strengthens the drag)")
    else:
        rep = REPRESENTATIVE_RELAX[case]
        short = [1 - x / rep for x in fin]
        v = "disagrees: more than 30 % from the paper's length"
        if len(fin) == len(lens) and all(0 <= s <= 0.3 for s in short):
            v += (f"; the representative particle of the same force laws relaxes in "
                  f"{rep:.0f} d, and the DEM's mean {_span([100 * s for s in short], '.0f')} % "
                  "sooner, as expected (averaging (1 - phi_v)^-3.7 over fluctuating phi_v "
                  "strengthens the drag): the gap to the paper's length is already in "
                  "one particle of these laws, not in the DEM")
    out.append((f"relaxation length (5 % of the slip) about {paper:.0f} d", code, v))

    # phi tends to phie
    ph = [r["phi_downstream"] for r in rs]
    phie = rs[0]["phie"]
    code = f"{', '.join(_fmt(v, '.3f') for v in ph)} against phi_e = {phie:.4f}"
    worst = max((r for r in rs if r["phi_downstream"] is not None),
                key=lambda r: abs(r["phi_downstream"] / phie - 1))
    dev = abs(worst["phi_downstream"] / phie - 1)
    left = worst.get("slip_left_downstream")
    if dev <= 0.02:
        v = "agrees (within 2 %)"
    elif left is not None and left > 0.005:
        # phi <v_x> = phi0 u0 holds everywhere; phi_e is its value at u_e, so the slip still
        # left in the downstream window is what keeps <phi> below phi_e there
        v = (f"disagrees: {dev:.1%} below phi_e (e = {worst['e']:g}): the slip is not fully "
             f"relaxed in the downstream window ({left:.1%} of it left), and continuity, "
             f"phi0 u0 / <v_x> = {worst['phi_continuity_downstream']:.4f}, gives the measured "
             "<phi>")
        one = REPRESENTATIVE_RELAX_1PCT[case]
        x_out = PAPER_CASES[case][2]  # the paper's outflow plane, d behind the shock
        if one > x_out:
            v += (f"; one particle of these laws keeps 1 % of its slip until {one:.0f} d, "
                  f"past the outflow at {x_out:.0f} d")
    elif lens and any(x is None for x in lens):
        v = f"disagrees: {dev:.0%} below phi_e (the domain ends inside the relaxation zone)"
    else:
        v = f"disagrees: {dev:.1%} off phi_e"
    out.append(("<phi> tends to phi_e for every e", code, v))

    # upstream histogram
    ks = [r["ks_upstream"] for r in rs if r["ks_upstream"] is not None]
    if ks:
        v = "agrees (KS < 0.02)" if max(ks) < 0.02 else (
            "not resolved: KS above 0.02 (too few upstream cells for the comparison)")
        out.append(("upstream Voronoi histogram matches 3Gamma at phi0",
                    f"KS {_span(ks, '.3f')}", v))

    # downstream variance rises as e falls
    t = _trend(rs, "var_phi_v_downstream")
    code = ", ".join(_fmt(r["var_phi_v_downstream"], ".3g") for r in rs) + f" (e = {es})"
    v = ("not resolved: fewer than three e" if t is None else
         "agrees" if t < -0.5 else "disagrees: no fall with e")
    out.append(("downstream var(phi_v) rises as e falls (Figs 16, 22)", code, v))

    # plane deviation
    dv = [r["plane_deviation_rms"] for r in rs if r["plane_deviation_rms"] is not None]
    nz = [r["plane_noise_rms"] for r in rs if r["plane_noise_rms"] is not None]
    if dv:
        code = (f"{_span(dv, '.1%')} rms (counting noise of a slab "
                f"{_fmt(max(nz) if nz else None, '.1%')})")
        # a plane of a reduced cross-section holds few particles (its counting noise) and
        # its clusters can span it: its deviations cannot test the paper's 30 d x 30 d ones
        narrow = ("not resolved: a plane of the reduced cross-section holds few particles "
                  f"(counting noise alone {_fmt(max(nz) if nz else None, '.1%')}) and its "
                  "clusters can span it; the paper's number is for 30 d x 30 d")
        reduced = rs[0]["size"] == "reduced"
        if case == 1:
            ok = max(dv) < 0.05
            v = "agrees (below 5 %)" if ok else narrow if reduced else (
                "disagrees: not much less than 10 %")
            paper_s = "plane-averaged phi deviates much less than 10 % (case 1)"
        else:
            ok = 0.05 <= max(dv) <= 0.2
            v = "agrees (5-20 %)" if ok else narrow if reduced else "disagrees: outside 5-20 %"
            paper_s = "plane-averaged phi deviates about 10 % from the ensemble mean"
        out.append((paper_s, code, v))

    # temperature
    code_T = ", ".join(_fmt(r["peak_T"], "#.3g") for r in rs) + f" a0^2 (e = {es})"
    t = _trend(rs, "peak_T")
    if case == 1:
        v = ("not resolved: fewer than three e" if t is None else
             "agrees" if t > 0.5 else "disagrees: no rise with e")
        out.append(("peak T rises with e (Fig 15)", code_T, v))
        xs = [r["peak_T_x_d"] for r in rs if r["peak_T_x_d"] is not None]
        t = _trend(rs, "peak_T_x_d")
        code = ", ".join(_fmt(x, ".1f") for x in xs) + " d"
        if t is None or (xs and max(xs) - min(xs) < 2.5):
            v = "not resolved: the locations differ by less than half a slab (5 d)"
        else:
            v = "agrees" if t < -0.5 else "disagrees: the peak does not move toward the shock"
        out.append(("... and its location moves toward the shock", code, v))
        sh = [r["tx_share_at_peak"] for r in rs if r["tx_share_at_peak"] is not None]
        if sh:
            ok = min(sh) >= 0.51 and max(sh) <= 0.87
            out.append(("T_x carries 56-82 % of the fluctuation energy",
                        f"{_span(sh, '.0%')} at the peak",
                        "agrees (within 5 points)" if ok else "disagrees: outside 51-87 %"))
    if case == 3:
        pts = [(r["e"], r["peak_T"]) for r in rs if r["peak_T"] is not None]
        if len(pts) >= 4 and pts[0][0] < 0.6 < pts[-1][0]:
            e_min, t_min = min(pts, key=lambda p: p[1])
            # a minimum only where both ends rise above it by more than MIN_CONTRAST
            rise_lo, rise_hi = pts[0][1] / t_min - 1.0, pts[-1][1] / t_min - 1.0
            interior = pts[0][0] < e_min < pts[-1][0]
            if interior and min(rise_lo, rise_hi) > MIN_CONTRAST:
                v = (f"agrees (lowest at e = {e_min:g})" if 0.5 <= e_min <= 0.7 else
                     f"disagrees: lowest at e = {e_min:g}")
            elif interior and rise_hi > MIN_CONTRAST:
                v = (f"not resolved: peak T falls with e down to e = {e_min:g} and is flat "
                     f"below it (e = {pts[0][0]:g} within {100 * rise_lo:.1g} %; a minimum "
                     f"needs both ends {100 * MIN_CONTRAST:.0f} % above it)")
            else:
                v = f"disagrees: lowest at e = {e_min:g}"
        elif len(pts) >= 2 and pts[0][0] >= 0.6:
            v = (f"not resolved: no run below e = 0.6 yet (peak T falls with e down to "
                 f"{pts[0][0]:g}, the lowest e run)" if
                 all(a[1] <= b[1] for a, b in zip(pts, pts[1:], strict=False)) else
                 "not resolved: no run below e = 0.6 yet")
        else:
            v = "not resolved: fewer than four e"
        out.append(("peak T has a minimum near e = 0.6", code_T, v))
    if case == 2:
        _, c1 = _rows_of(all_rows, 1)
        r1 = {round(r["e"], 2): r["peak_T"] for r in c1 if r["peak_T"]}
        ratios = [r1[round(r["e"], 2)] / r["peak_T"] for r in rs
                  if r["peak_T"] and round(r["e"], 2) in r1]
        if ratios:
            ok = 2.5 <= min(ratios) and max(ratios) <= 4.5
            out.append(("peak T 3 to 4 times smaller than case 1's",
                        f"case 1 / case 2: {_span(ratios, '.2f')}",
                        "agrees (within 2.5-4.5)" if ok else "disagrees: outside 2.5-4.5"))
        else:
            out.append(("peak T 3 to 4 times smaller than case 1's", "-",
                        "not resolved: no case 1 run at the same e"))
    return out


PEER_SUFFIX = "_frozen"
"""A coupled scene's frozen-gas peer is the scene of its name plus this
(``scenes/coupled/case1_e0.7_frozen.toml``: the same cross-section and inflow, the paper's
gas). Its compact statistics are exported with the paper's runs (``export RUN``, into
``docs/reproduction/data/``), where it also stands as a reduced cross-section run of its
case; an older layout kept them in the records' ``stats/``, which is still read."""


def _frozen_peer(runs, coupled, peers=()):
    """The frozen run to set beside a coupled one: its own peer (the compact named after it
    plus :data:`PEER_SUFFIX`, among ``peers`` and ``runs``), else the paper's run of the same
    case and e (full size first), else None."""
    own = [c for c in [*peers, *runs] if c.meta["name"] == coupled.meta["name"] + PEER_SUFFIX]
    if own:
        return own[0]
    same = [c for c in runs if c.meta["case"] == coupled.meta["case"]
            and abs(c.meta["e"] - coupled.meta["e"]) < 1e-9]
    same.sort(key=lambda c: c.meta["size"] != "full")
    return same[0] if same else None


def coupled_comparison(js: Path, r: dict, runs, rel, peers=()) -> list[str]:
    """Frozen against coupled for one record with particle statistics: a table of the
    numbers and the figure (drawn next to the record)."""
    stats = js.parent / r["statistics"]
    if not stats.is_file():
        return []
    cp = rp.load_compact(stats)
    fr = _frozen_peer(runs, cp, peers)
    png = coupled_comparison_figure(fr, cp, r, js.with_name(js.stem + "_vs_frozen.png"))
    nc = rp.run_numbers(cp)
    nf = rp.run_numbers(fr) if fr is not None else {}

    def row(label, key, fmt):
        return (f"| {label} | {_fmt(nf.get(key), fmt) if nf else '-'} | "
                f"{_fmt(nc.get(key), fmt)} |")
    def geo(c):
        return (f"{c.meta['x_out'] - c.meta['x_in']:.0f} d x {c.meta['width_d']:.0f} d x "
                f"{c.meta['width_d']:.0f} d")
    frozen = (f"{fr.meta['name']}, {geo(fr)}" if fr else "no frozen run of this case and e")
    narrower = (fr is not None and cp.meta["width_d"] < fr.meta["width_d"] - 1e-9)
    note = ("; the narrower cross-section raises the coupled run's plane-average fluctuations"
            if narrower else "")
    L = [f"**{r.get('scene')}**, frozen against coupled gas (frozen: {frozen}; coupled: "
         f"{geo(cp)}{note}):", "",
         "| quantity | frozen gas | coupled gas |", "|---|---|---|",
         row("relaxation length (d, 5 % of the slip to Table III's u_e left)",
             "relaxation_length_d", ".0f"),
         row("<phi> downstream", "phi_downstream", ".3f"),
         row("peak T (a0^2, the paper's definition)", "peak_T", ".3g"),
         row("x of the peak T (d)", "peak_T_x_d", ".1f"),
         row("T_x share at the peak", "tx_share_at_peak", ".2f"),
         row("var(phi_v) downstream", "var_phi_v_downstream", ".3g"),
         row("samples", "samples", "d"),
         row("wall time (s)", "wall_s", ".0f"),
         f"| machine | {fr.meta.get('machine', '-') if fr else '-'} | {r.get('machine', '-')} |",
         "",
         f"![{r.get('scene')} against the frozen gas]({rel(png)})", ""]
    return L


SMOOTH_SLABS = 11
"""Slabs of the moving average in :func:`smoothed_residuals`."""


def smoothed_residuals(record: dict, slabs: int = SMOOTH_SLABS) -> list[float]:
    """The fixed point's residual (max over the slabs of |u_new - u_old| / |u_old|) of the
    gas velocity averaged over ``slabs`` neighbouring slabs, update by update, from the
    record's profiles: what is left of the residual without the slabs' sampling noise."""
    import numpy as np
    from scipy.ndimage import uniform_filter1d

    u = np.asarray(record.get("gas_profiles", {}).get("u", []), dtype=float)
    if u.ndim != 2 or len(u) < 2:
        return []
    s = uniform_filter1d(u, slabs, axis=1, mode="reflect")
    return [float(np.max(np.abs(s[k] - s[k - 1]) / np.abs(s[k - 1]))) for k in range(1, len(s))]


def half_jump_positions(record: dict) -> list[float]:
    """x (d) where the gas has made half its velocity jump (from the first slab's u, the
    inflow's, to the last slab's), update by update, from the record's profiles (linear
    between slab centres; None where the profile does not fall through it): how far the
    wave still moves, which the residual, a largest relative change of u, understates when
    the wave widens slowly."""
    import numpy as np

    from taichi_shock.physics.coupled_gas.fixed_point import jump_point

    g = record.get("gas_profiles", {})
    x = np.asarray(g.get("x", []), dtype=float)
    return [jump_point(x, u, u[0], 0.5) for u in np.asarray(g.get("u", []), dtype=float)
            if len(u) >= 2]


CONTRACTION_UPDATES = 6
"""Updates the fixed point's contraction is fitted over (:func:`contraction`)."""


STALLED_RATE = 0.97
"""A record whose residuals contract by this or more an update has stalled."""


def contraction(residuals, tol: float, last: int = CONTRACTION_UPDATES):
    """(rate, updates left): the residuals' geometric rate an update over the ``last``
    updates (a least-squares line through log r; the first update, from the frozen gas, left
    out) and how many more updates that rate needs to bring the last residual below ``tol``
    (0 when it is there; None when the residuals do not fall or are too few)."""
    import numpy as np

    r = np.asarray(residuals[1:], dtype=float)[-last:]
    if len(r) < 3 or np.any(r <= 0):
        return None, None
    rate = float(np.exp(np.polyfit(np.arange(len(r)), np.log(r), 1)[0]))
    if r[-1] < tol:
        return rate, 0
    if rate >= 1.0:
        return rate, None
    return rate, int(np.ceil(np.log(tol / r[-1]) / np.log(rate)))


def coupled_section(records: Path, rel, runs=()) -> list[str]:
    """Beyond the paper: one row per coupled-gas record (``export-coupled``) against the
    frozen gas's Table III state, each record's figure, and frozen against coupled where
    the record has particle statistics."""
    import json

    recs = sorted(records.glob("*.json")) if records.is_dir() else []
    if not recs:
        return []
    peers = [c for c in (rp.load_all(records / "stats") if (records / "stats").is_dir() else [])
             if c.meta["name"].endswith(PEER_SUFFIX)]
    L = ["## Beyond the paper: the two-way coupled gas", "",
         "Records in `docs/reproduction/coupled/` (`python tools/reproduce.py export-coupled "
         "RUN`); the model and its fixed point are in docs/model.md section 10. The outflow "
         "state is the coupled gas at the last slab centre; the frozen gas jumps straight to "
         "Table III's.", "",
         "| scene | contact stress | updates (converged) | last residuals | their noise "
         "floors (within the noise: below twice the floor) | the same of u "
         f"averaged over {SMOOTH_SLABS} slabs | contraction an update (last "
         f"{CONTRACTION_UPDATES}); updates left to the tolerance | the gas's half jump at "
         "the last updates (x, d) | outflow u/u0 | "
         "rho/rho0 | p/p0 | Table III u/u0, rho/rho0, p/p0 | wall time | machine |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    figs = []
    loaded = [(js, json.loads(js.read_text())) for js in recs]
    def stalled(js, r):  # the residuals no longer fall
        rate = contraction(r.get("gas_residuals", []), _tolerance(js, r))[0]
        return rate is not None and rate >= STALLED_RATE

    unsettled = [(js, r) for js, r in loaded
                 if not r.get("gas_converged") and not r.get("gas_within_noise")]
    stuck = [r.get("scene") for js, r in unsettled if stalled(js, r)]
    open_ = [r.get("scene") for js, r in unsettled if not stalled(js, r)]
    noisy = [r.get("scene") for _, r in loaded
             if not r.get("gas_converged") and r.get("gas_within_noise")]
    notes = []
    if stuck:
        notes += [f"Stalled: {', '.join(stuck)} (residuals above the tolerance and above twice "
                  f"their noise floors that no longer fall: contraction >= {STALLED_RATE} an "
                  f"update over the last {CONTRACTION_UPDATES}), whose steps still keep a "
                  "direction or alternate (the step test fails): a mode that barely contracts "
                  "or an oscillation, not the windows' noise (docs/model.md section 10).", ""]
    if open_:
        notes += [f"Not converged: {', '.join(open_)} (residual above the scene's tolerance "
                  "at the last update, and neither noise test passes). Their coupled numbers "
                  "below are the last update's, with the wave still moving (the half-jump "
                  "column): the fixed point's state when the run ended, not its limit.", ""]
    from taichi_shock.running.coupling import NOISE_STEPS, STEP_ALIGNED, STEP_ALTERNATING

    by = {r.get("scene"): r.get("gas_noise_test") or "floor" for _, r in loaded}
    if noisy:
        notes += ["Within the noise: " + ", ".join(f"{n} (by the {by[n]} test)" for n in noisy)
                  + ": residual above the scene's tolerance, but either below twice the floor "
                  "its windows' sampling noise sets (floor test), or made of steps that no "
                  "longer keep a direction, successive updates undoing each other's noise "
                  f"(step test: over the last {NOISE_STEPS} step pairs the mean cosine of "
                  f"successive steps at most {STEP_ALIGNED:g} and of steps two apart at most "
                  f"{STEP_ALTERNATING:g}; docs/model.md section 10). "
                  "Further updates move the gas no more than that noise.", ""]
    L[-2:-2] = notes
    for js, r in loaded:
        out, t3 = r.get("gas_outflow", {}), r.get("table_iii", {})
        res = ", ".join(_fmt(v, ".2g") for v in r.get("gas_residuals", [])[-3:])
        floors = r.get("gas_noise_floors")
        noise = "not recorded" if not floors else ", ".join(
            _fmt(v, ".2g") for v in floors[-3:]) + (
            f" (within, {by[r.get('scene')]} test)" if r.get("gas_within_noise")
            else " (not within)")
        smooth = ", ".join(_fmt(v, ".2g") for v in smoothed_residuals(r)[-3:]) or "-"
        cs = {True: "yes", False: "no"}.get(r.get("contact_stress"), "no (not measured)")
        rate, left = contraction(r.get("gas_residuals", []), _tolerance(js, r))
        rate_s = "-" if rate is None else f"{rate:.2f}; " + (
            "none: within the noise" if r.get("gas_within_noise")
            else "-" if left is None else str(left))
        xh = ", ".join(_fmt(v, ".1f") for v in half_jump_positions(r)[-3:]) or "-"

        d = {k: (f"{_fmt(out[k], '.3g')} ({100 * (out[k] / t3[k] - 1):+.1f} %)"
                 if out.get(k) and t3.get(k) else "-") for k in ("u_u0", "rho_rho0", "p_p0")}
        L.append(f"| {r.get('scene')} | {cs} | {r.get('gas_updates')} "
                 f"({'yes' if r.get('gas_converged') else 'no'}) | {res} | {noise} | "
                 f"{smooth} | "
                 f"{rate_s} | {xh} | "
                 f"{d['u_u0']} | "
                 f"{d['rho_rho0']} | {d['p_p0']} | {_fmt(t3.get('u_u0'), '.4g')}, "
                 f"{_fmt(t3.get('rho_rho0'), '.4g')}, {_fmt(t3.get('p_p0'), '.4g')} | "
                 f"{_fmt(r.get('wall_s'), '.0f')} s | {r.get('machine', '-')} |")
        png = js.with_name(js.stem + "_gas_profiles.png")
        if png.is_file():
            figs += [f"**{r.get('scene')}** (gas and particle velocity, slip, gas density and "
                     "pressure along x, every update):", "", f"![{r.get('scene')}]({rel(png)})",
                     ""]
        if r.get("statistics"):
            figs += coupled_comparison(js, r, runs, rel, peers)
    return L + [""] + figs


def _tolerance(js: Path, record: dict) -> float:
    """The record's fixed-point tolerance: its scene's ``gas.coupling_tolerance`` (from the
    statistics' scene), else the schema's default."""
    import json

    from taichi_shock.running.scene_schema import SCHEMA

    st = js.parent / record["statistics"] if record.get("statistics") else None
    if st is not None and st.is_file():
        v = json.loads(st.read_text()).get("scene", {}).get("gas.coupling_tolerance")
        if v is not None:
            return float(v)
    return float(next(k.default for k in SCHEMA["gas"] if k.name == "coupling_tolerance"))


def report(runs, rows: list[dict], figs: list[Path], fig_dir: Path, md_dir: Path) -> str:
    import os

    from taichi_shock.analysis.three_gamma import load_table

    def rel(p: Path) -> str:
        return os.path.relpath(Path(p).resolve(), md_dir.resolve())

    fignames = {Path(p).name for p in figs}
    L = ["# Reproducing Stewart, Balachandar & McGrath (2018) with taichi_shock", "",
         "This report is generated by `python tools/reproduce.py report` from the compact "
         "statistics in `docs/reproduction/data/` (one `<run>.npz` + `<run>.json` per run, "
         "written by `python tools/reproduce.py export RUN_DIR...`); its tables come from "
         "`docs/reproduction/numbers.json`, which the same command writes. Nothing here needs "
         "the run files themselves.", ""]
    L += ["## The runs", ""]
    if rows:
        L += ["| run | case | size | e | samples | particles at the end | wall time | machine |",
              "|---|---|---|---|---|---|---|---|"]
        for c, r in zip(runs, rows, strict=True):
            m = c.meta["run"]
            thr = f", {m.get('cpu_threads')} threads" if m.get("cpu_threads") else ""
            L.append(f"| {r['name']} | {r['case']} | {r['size']} | {r['e']:g} | {r['samples']} "
                     f"| {_fmt(m.get('active'), 'd')} | {_fmt(r['wall_s'], '.0f')} s | "
                     f"{m.get('arch')}{thr}, {r['machine']} |")
        L.append("")
    else:
        L += ["No run has compact data yet.", ""]
    missing = rp.missing_runs(runs, "full")
    L += [f"**Pending: {len(missing)} of the 21 full-size runs** (cases 1-3 x e = 0.4 ... 1.0)"
          + (": " + ", ".join(f"`{m}`" for m in missing) if missing else "") + ".", "",
          "They are made, exported and reported with", "", "```bash",
          "taichi-shock sweep scenes/case1_full_e*.toml scenes/case2_full_e*.toml "
          "scenes/case3_full_e*.toml --out runs/full",
          "python tools/reproduce.py export runs/full/case*_full_e*/",
          "python tools/reproduce.py report", "```", "",
          "(`taichi-shock sweep` resumes unfinished runs and skips finished ones; "
          "`--threads-per-run N` sets the CPU threads of each.)", ""]

    # per case
    for case in (1, 2, 3):
        size, rs = _rows_of(rows, case)
        L += [f"## Case {case}", ""]
        if not rs:
            L += ["No run of this case has compact data: every statement is pending.", ""]
            continue
        e_list = ", ".join(f"{r['e']:g}" for r in rs)
        names = {r["name"] for r in rs}
        geo = sorted({f"{c.meta['x_out'] - c.meta['x_in']:g} d x {c.meta['width_d']:g} d x "
                      f"{c.meta['width_d']:g} d" for c in runs if c.meta["name"] in names})
        L += [f"From the {size}-size runs (e = {e_list}; {', '.join(geo)})"
              + ("; the full-size runs (30 d x 30 d) are pending." if size == "reduced"
                 else "."), ""]
        L += ["| e | samples | relax. length (d) | <phi> down / phi_e | peak T (a0^2) | "
              "x peak (d) | T_x share at peak | var(phi_v) down (scaled) | plane dev. rms "
              "(noise) | KS up / down |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            L.append(
                f"| {r['e']:g} | {r['samples']} | {_fmt(r['relaxation_length_d'], '.0f')} | "
                f"{_fmt(r['phi_downstream'], '.3f')} / {r['phie']:.4f} | "
                f"{_fmt(r['peak_T'], '#.3g')} | {_fmt(r['peak_T_x_d'], '.1f')} | "
                f"{_fmt(r['tx_share_at_peak'], '.2f')} | "
                f"{_fmt(r['var_phi_v_downstream'], '.3g')} "
                f"({_fmt(r['var_phi_v_downstream_scaled'], '.2f')}) | "
                f"{_fmt(r['plane_deviation_rms'], '.1%')} ({_fmt(r['plane_noise_rms'], '.1%')})"
                f" | {_fmt(r['ks_upstream'], '.3f')} / {_fmt(r['ks_downstream'], '.3f')} |")
        L += ["", "| the paper | this code | agrees? |", "|---|---|---|"]
        for p, c, v in statement_rows(case, rs, rows):
            L.append(f"| {p} | {c} | {v} |")
        L.append("")
        unrelaxed = [r for r in rs if not r["three_gamma_relaxed_downstream"]]
        if unrelaxed:
            L += ["The downstream 3Gamma of these runs is interpolated from table rows that are "
                  "not fully relaxed (phi >= "
                  f"{load_table().unrelaxed_from:g}, see below): its curve and KS distance are "
                  "less certain than the upstream ones.", ""]
        prefix = f"case{case}_{size}"
        for key, figref, what in FIGURE_TYPES:
            name = f"{prefix}_{key}.png"
            if name in fignames:
                L += [f"**{figref}** ({what}):", "", f"![{figref}]({rel(fig_dir / name)})", ""]

    # the two temperature definitions
    L += ["## Granular temperature: the paper's definition and the spline", "",
          "The paper (section III C) detrends v_x by an interpolating polynomial fitted to the "
          "ensemble-averaged <v_x>(x); here it is the quadratic through each slab's <v_x> and its "
          "two neighbours', evaluated at each particle's x (T_y, T_z about the slab means). The "
          "project's default detrends by a least-squares cubic spline with 1 d knots "
          "(docs/analysis.md, section 2). Every figure and number above uses the paper's "
          "definition; the spline's is stored beside it. Where they differ: at the shock, where "
          "<v_x> falls within about 1 d, the slab-scale polynomial cannot follow the drop and "
          "counts part of it as temperature; elsewhere the two agree to the sampling noise.", ""]
    if runs:
        L += ["| run | peak T paper / spline | largest difference downstream (at x) |",
              "|---|---|---|"]
        for c, r in zip(runs, rows, strict=True):
            d = rp.temperature_definition_difference(c)
            L.append(f"| {r['name']} | {_fmt(r['peak_T'], '.4g')} / "
                     f"{_fmt(r['peak_T_spline'], '.4g')} ({_fmt(d['peak_rel'], '+.1%')}) | "
                     f"{_fmt(d['max_rel'], '+.1%')} (x = {_fmt(d['x_max_rel'], '.1f')} d) |")
        L.append("")
    else:
        L += ["No run data yet to measure the difference on.", ""]

    # 3Gamma
    t = load_table()
    dm = max(abs(r["mean_phi_v_fit"] / r["mean_phi_v_sample"] - 1) for r in t.rows)
    dv = max(abs(r["var_phi_v_fit"] / r["var_phi_v_sample"] - 1) for r in t.rows)
    bad = [r["phi"] for r in t.rows if not r.get("equilibrium_ok", True)]
    L += ["## The 3Gamma reference", "",
          f"`taichi_shock/data/three_gamma_fit.json` ({len(t.rows)} volume fractions of "
          "equilibrium hard spheres, docs/analysis.md section 4): the fitted 3Gamma reproduces "
          f"the samples' mean of phi_v within {dm:.2%} and their variance within {dv:.1e} "
          "(relative) at every tabulated phi. "
          + (f"Rows {', '.join(f'{p:g}' for p in bad)} are flagged as not fully relaxed "
             "(g(d+) above Carnahan-Starling); case 1's phi_e = 0.5648 lies between them." if bad
             else "")]
    chk = t.data.get("independent_check")
    if chk:
        L += ["", f"Independent check ({chk['description']}):", "",
              "| phi | var(phi_v) new samples | table "
              "| difference / the new samples' jackknife error |",
              "|---|---|---|---|"]
        for r in chk["rows"]:
            L.append(f"| {r['phi']:g} | {r['var_phi_v_sample']:.4e} +- "
                     f"{r['var_phi_v_sample_err']:.1e} | {r['var_phi_v_table']:.4e} | "
                     f"{r['z']:+.1f} |")
    L += ["", f"![3Gamma reference]({rel(fig_dir / 'three_gamma_variance.png')})", "",
          "The paper's 3Gamma curve (from Kumar & Kumaran's fit) scaled by its value at phi = 0.1 "
          "peaks at 2.00 near phi = 0.28 and is 0.545 at 0.55; the sampled table gives "
          f"{t.var_phi_v([0.28])[0] / t.var_phi_v([0.1])[0]:.2f} at 0.28 and "
          f"{t.var_phi_v([0.55])[0] / t.var_phi_v([0.1])[0]:.2f} at 0.55: agrees near the peak, "
          "disagrees at high phi, where the table follows direct sampling (docs/analysis.md "
          "section 5).", ""]

    L += ["## Figures that need no run", ""]
    if "isolated_particle.png" in fignames:
        L += ["**Fig 3** (one isolated particle through the shock, case 1: "
              "`taichi-shock particle --case 1`):", "",
              f"![Fig 3]({rel(fig_dir / 'isolated_particle.png')})", ""]
    L += ["**Fig 13** (the 3Gamma averaged over one wavelength of a sinusoidal phi at each case's "
          "phi_e; case 1's amplitude is limited by the table's phi <= 0.57):", "",
          f"![Fig 13]({rel(fig_dir / 'wave_model.png')})", "",
          "## Table III", "",
          "`taichi-shock shock --phi0 0.1 --delta 1` (and 0.05/1, 0.1/0) reproduces Table III to "
          "every printed digit (`tests/test_shock.py`), with case 1's phi_e = 0.5648 (the "
          "table's 0.5658 is a typo: phi0 u0/ue = 0.1/0.17706 = 0.5648).", ""]
    L += coupled_section(fig_dir / "coupled", rel, runs)
    L += ["## What is left", ""]
    if missing:
        L.append(f"- The {len(missing)} pending full-size runs listed above; with them this report "
                 "fills every case's table from full-size data.")
    L.append("- Statements marked *not resolved* need more samples or a longer domain; "
             "the reason is in each row.")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("export", help="compact statistics of run folders")
    p.add_argument("runs", nargs="+", help="run folders holding run.h5")
    p.add_argument("--data", default=str(DEFAULT_DATA), help="where the compact files go")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("export-coupled", help="the compact record of coupled-gas runs")
    p.add_argument("runs", nargs="+", help="coupled run folders")
    p.add_argument("--data", default=str(DEFAULT_OUT / "coupled"),
                   help="where the records go (docs/reproduction/coupled)")
    p.add_argument("--command", help="the command that made the runs, kept in the record")
    p.set_defaults(func=cmd_export_coupled)
    for p in sub.choices["export"], sub.choices["export-coupled"]:
        p.add_argument("--from-step", type=int, metavar="STEP",
                       help="statistics from the samples at STEP and after only (e.g. the "
                            "last flow-throughs of a coupled run whose gas still converged)")
        p.add_argument("--machine", help="how the runs were made (CPUs, threads, what else "
                       "ran), kept in the record instead of the platform string")
    for name, func, hlp in (("figures", cmd_figures, "every figure and numbers.json"),
                            ("report", cmd_report, "figures, numbers.json and the report")):
        p = sub.add_parser(name, help=hlp)
        p.add_argument("--data", default=str(DEFAULT_DATA), help="compact statistics folder")
        p.add_argument("--out", default=str(DEFAULT_OUT), help="figure and numbers folder")
        p.add_argument("--no-particle", action="store_true",
                       help="skip Fig 3 (it runs taichi-shock particle)")
        if name == "report":
            p.add_argument("--markdown", default=str(DEFAULT_REPORT), help="the report file")
        p.set_defaults(func=func)
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
