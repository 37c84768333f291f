#!/usr/bin/env python
"""Regenerate taichi_shock/data/three_gamma_fit.json: the 3Gamma delta(phi), m(phi) table.

One Monte Carlo chain of N hard spheres in a periodic cube (taichi_shock.analysis.hard_spheres)
is compressed through the tabulated volume fractions. At each phi it is equilibrated, then
sampled every few sweeps; each sample is tessellated with the engine's Voro++ binding. Per phi:

* the free volumes x = V/V_p - 3 sqrt(2)/pi of all samples are fitted by maximum likelihood,
  alpha fixed by the mean (eq 36) - `fit_three_gamma`;
* sampling errors by a jackknife over blocks of consecutive samples (delete one block, refit);
* direct measurements to check the fit against: mean and variance of phi_v, the KS distance
  between the sample cdf and the fitted 3Gamma, 99 quantiles of x/<x>;
* equilibrium checks: g(d+) against Carnahan-Starling; at phi >= 0.494 (metastable fluid) the
  ten Wolde-Frenkel solid-like fraction from q6, and samples above the threshold are rejected
  (the chain restarts from the last fluid state with a fresh seed when most are).

The phi = 0 row is the Poisson-Voronoi limit: uniform random points, same fit.

    python tools/fit_three_gamma.py                      # the shipped size (see docs/analysis.md)
    python tools/fit_three_gamma.py --n 1000 --samples 8 --out /tmp/t.json   # a quick look

Volumes are kept in --work (npz per phi) so `--refit` redoes the fits without new sampling.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

from taichi_shock.analysis import hard_spheres as hs
from taichi_shock.analysis.three_gamma import (
    FCC_VOLUME,
    ThreeGamma,
    fit_three_gamma,
    fit_three_gamma_moments,
    ks_distance,
    load_table,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "taichi_shock" / "data" / "three_gamma_fit.json"
DEFAULT_PHIS = [0.005, 0.01, 0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45,
                0.50, 0.525, 0.55, 0.56, 0.57]
# 0.56 and 0.57 reach the paper's case 1 equilibrium (phi_e = 0.565); above, the metastable
# fluid relaxes too slowly (glass transition near 0.58) and crystallises too readily


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def jackknife(blocks: list[np.ndarray], stat) -> tuple[float, float]:
    """stat on all data, and its jackknife standard error over the blocks."""
    full = stat(np.concatenate(blocks))
    nb = len(blocks)
    if nb < 2:
        return full, float("nan")
    loo = np.array([stat(np.concatenate(blocks[:i] + blocks[i + 1:])) for i in range(nb)])
    err = math.sqrt((nb - 1) / nb * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))
    return full, float(err)


def fit_row(phi: float, x_per_sample: list[np.ndarray], n_blocks: int) -> dict:
    """Fit and direct statistics at one phi from the free volumes x = V_f/V_p of each sample."""
    ns = len(x_per_sample)
    nb = min(n_blocks, ns)
    edges = np.linspace(0, ns, nb + 1).astype(int)
    blocks = [np.concatenate(x_per_sample[a:b]) for a, b in zip(edges[:-1], edges[1:],
                                                                strict=True)]
    x = np.concatenate(blocks)
    mean = float(np.mean(x))  # = 1/phi - 3 sqrt2/pi to rounding: the cells tile the box
    fit = fit_three_gamma(x, mean=mean)  # unconstrained likelihood: its errors and shape
    phiv_all = 1.0 / (x + FCC_VOLUME)
    dist = fit_three_gamma_moments(mean, float(np.var(phiv_all)), x=x).dist

    def fpar(v):
        f = fit_three_gamma(v, mean=float(np.mean(v))).dist
        return np.array([f.delta, f.m, f.phi_v_var])

    loo = np.array([fpar(np.concatenate(blocks[:i] + blocks[i + 1:])) for i in range(nb)])
    perr = np.sqrt((nb - 1) / nb * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))

    phiv = [1.0 / (b + FCC_VOLUME) for b in blocks]
    var_s, var_s_err = jackknife(phiv, lambda v: float(np.var(v)))
    mean_s, mean_s_err = jackknife(phiv, lambda v: float(np.mean(v)))
    y = x / mean
    q = np.quantile(y, np.arange(1, 100) / 100.0)
    return {
        "phi": phi,
        "fit": MOMENTS_FIT,
        "delta_ml": fit.dist.delta, "m_ml": fit.dist.m,
        "delta": dist.delta, "delta_err": float(perr[0]),
        "m": dist.m, "m_err": float(perr[1]),
        "alpha": dist.alpha,
        "mean_vf": mean, "mean_vf_exact": float(1.0 / phi - FCC_VOLUME),
        "var_phi_v_sample": var_s, "var_phi_v_sample_err": var_s_err,
        "var_phi_v_fit": dist.phi_v_var, "var_phi_v_fit_err": float(perr[2]),
        "mean_phi_v_sample": mean_s, "mean_phi_v_sample_err": mean_s_err,
        "mean_phi_v_fit": dist.phi_v_mean,
        "ks": ks_distance(x, dist),
        "n_volumes": int(x.size), "n_samples": ns, "n_blocks": nb, "dropped": fit.dropped,
        "fit_on_bound": fit.on_bound,
        "quantiles_x_over_mean": [float(v) for v in q],
    }


MOMENTS_FIT = ("alpha by the mean free volume (eq 36), var(phi_v) of eq 39 equal to the "
               "sample's, delta by maximum likelihood along that constraint (m follows)")


def refit_summary_row(row: dict) -> dict:
    """Refit one stored row from its summary alone: the sample's mean free volume and
    var(phi_v) exactly, delta by the multinomial likelihood of the 99 stored percentiles
    of x/<x> (100 bins of 1 %). The unconstrained maximum-likelihood parameters are kept
    as delta_ml, m_ml; delta_err, m_err are their jackknife errors."""
    r = dict(row)
    if "delta_ml" not in r:
        r["delta_ml"], r["m_ml"] = r["delta"], r["m"]
    fit = fit_three_gamma_moments(r["mean_vf"], r["var_phi_v_sample"],
                                  quantiles=np.array(r["quantiles_x_over_mean"]))
    g = fit.dist
    r.update({"fit": MOMENTS_FIT + " (percentile likelihood)", "delta": g.delta, "m": g.m,
              "alpha": g.alpha, "var_phi_v_fit": g.phi_v_var, "mean_phi_v_fit": g.phi_v_mean,
              "fit_on_bound": fit.on_bound})
    unit = ThreeGamma.from_mean(g.delta, g.m, 1.0)
    q = np.array(r["quantiles_x_over_mean"])
    if "ks_ml" not in r:
        r["ks_ml"] = r["ks"]  # KS of the unconstrained fit over all the sample's cells
    # the refitted cdf against the sample at its 99 percentiles: KS at 1 % resolution
    r["ks"] = float(np.max(np.abs(unit.cdf(q) - np.arange(1, 100) / 100)))
    return r


def independent_check(args) -> dict:
    """New hard-sphere configurations (another seed and N, the same chain) at a few phi: the
    sample var(phi_v) with its jackknife error against the shipped table's."""
    rng = np.random.default_rng(args.seed)
    table = load_table()
    rows = []
    mc = None
    t0 = time.time()
    for phi in sorted(args.phis):
        if mc is None:
            pos, box = hs.random_configuration(args.n, min(phi, 0.05), rng)
            mc = hs.HardSphereMC(pos, box, rng, step=0.3)
        xs, checks = sample_phi(mc, phi, args, rng)
        phiv = [1.0 / (x + FCC_VOLUME) for x in xs]
        nb = min(args.blocks, len(phiv))
        edges = np.linspace(0, len(phiv), nb + 1).astype(int)
        blocks = [np.concatenate(phiv[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        var_s, var_e = jackknife(blocks, lambda v: float(np.var(v)))
        mean_s, mean_e = jackknife(blocks, lambda v: float(np.mean(v)))
        g = table.distribution(phi)
        rows.append({"phi": phi, "var_phi_v_sample": var_s, "var_phi_v_sample_err": var_e,
                     "mean_phi_v_sample": mean_s, "mean_phi_v_sample_err": mean_e,
                     "var_phi_v_table": g.phi_v_var, "mean_phi_v_table": g.phi_v_mean,
                     "z": (var_s - g.phi_v_var) / var_e,
                     "solid_fraction_max": checks["solid_fraction_max"],
                     "g_contact": checks["g_contact"], "g_contact_cs": checks["g_contact_cs"],
                     "seconds": checks["seconds"]})
        log(f"check phi = {phi}: var(phi_v) {var_s:.4e} +- {var_e:.1e}, table "
            f"{g.phi_v_var:.4e} ({rows[-1]['z']:+.1f} sigma) [{checks['seconds']:.0f} s]")
    return {"description": f"N = {args.n}, {args.samples} samples per phi, seed {args.seed}, "
                           f"{args.equil} equilibration sweeps below phi = 0.4, "
                           f"{args.spacing} between samples; "
                           f"{time.time() - t0:.0f} s of sampling",
            "n_particles": args.n, "samples_per_phi": args.samples, "seed": args.seed,
            "rows": rows}


def equilibrium_ok(row: dict) -> bool:
    """g(d+) within 4 standard errors + 3 % of Carnahan-Starling (the criterion the tests use;
    below phi = 0.05 too few pairs come near contact to judge, and the row passes)."""
    if row["phi"] < 0.05:
        return True
    cs = row["g_contact_cs"]
    return bool(abs(row["g_contact"] - cs) < 4 * row["g_contact_err"] + 0.03 * cs)


def poisson_row(n: int, boxes: int, rng: np.random.Generator, n_blocks: int) -> dict:
    """Poisson-Voronoi (phi -> 0): fit of V/<V> for uniform random points."""
    vols = []
    box = hs.box_length(n, 0.1)  # any size: the fit of V/<V> is scale-free
    for _ in range(boxes):
        p = rng.uniform(0.0, box, size=(n, 3))
        vols.append(hs.voronoi_volumes(p, box) / box ** 3 * n)  # V/<V>
    edges = np.linspace(0, boxes, min(n_blocks, boxes) + 1).astype(int)
    blocks = [np.concatenate(vols[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    y = np.concatenate(blocks)
    fit = fit_three_gamma(y, mean=1.0)

    def fpar(v):
        f = fit_three_gamma(v, mean=float(np.mean(v))).dist
        return np.array([f.delta, f.m])

    nb = len(blocks)
    loo = np.array([fpar(np.concatenate(blocks[:i] + blocks[i + 1:])) for i in range(nb)])
    perr = np.sqrt((nb - 1) / nb * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))
    return {"phi": 0.0, "delta": fit.dist.delta, "delta_err": float(perr[0]),
            "m": fit.dist.m, "m_err": float(perr[1]),
            "var_v_over_mean_sample": float(np.var(y)),
            "var_v_over_mean_fit": fit.dist.var, "ks": ks_distance(y, fit.dist),
            "n_volumes": int(y.size), "tanemura_2003": {"delta": 1.17, "m": 5.6}}


def sample_phi(mc: hs.HardSphereMC, phi: float, args, rng) -> tuple[list, dict]:
    """Compress to phi, equilibrate, sample. Returns the free volumes per sample and checks."""
    t0 = time.time()
    dense = phi >= 0.4
    rounds = mc.compress_to(phi, rate=0.002, sweeps_between=10) if dense else mc.compress_to(phi)
    equil = args.equil_dense if dense else args.equil
    if phi >= hs.FREEZING_PHI:
        equil = args.equil_freezing
    if phi > 0.5505:
        equil = args.equil_glassy
    spacing = args.spacing_dense if dense else args.spacing
    mc.run(equil // 2, adapt=True)
    mc.run(equil - equil // 2)  # fixed step from here on
    acc0 = mc.stats.accepted
    att0 = mc.stats.attempted
    xs, confs, orders, rejected = [], [], [], 0
    for _ in range(args.samples):
        mc.run(spacing)
        order = hs.bond_order(mc.pos, mc.box)
        if phi >= hs.FREEZING_PHI and hs.is_crystalline(order):
            rejected += 1
            orders.append(order)
            continue
        orders.append(order)
        confs.append(mc.pos.copy())
        v = hs.voronoi_volumes(mc.pos, mc.box)
        if abs(v.sum() - mc.box ** 3) > 1e-6 * mc.box ** 3:
            raise RuntimeError("Voronoi volumes do not tile the box")
        xs.append(v / hs.SPHERE_VOLUME - FCC_VOLUME)
    g, gerr = hs.contact_value(confs, mc.box) if confs else (float("nan"), float("nan"))
    checks = {
        "compress_rounds": rounds, "equil_sweeps": equil, "spacing_sweeps": spacing,
        "step": mc.step,
        "acceptance": (mc.stats.accepted - acc0) / max(mc.stats.attempted - att0, 1),
        "g_contact": g, "g_contact_err": gerr,
        "g_contact_cs": float(hs.carnahan_starling_contact(phi)),
        "solid_fraction_max": max(o.solid_fraction for o in orders),
        "solid_fraction_mean": float(np.mean([o.solid_fraction for o in orders])),
        "q6_global_max": max(o.q6_global for o in orders),
        "rejected_crystalline": rejected, "overlaps": hs.count_overlaps(mc.pos, mc.box),
        "seconds": time.time() - t0,
    }
    return xs, checks


def summary_markdown(data: dict) -> str:
    """The table's summary as Markdown (docs/analysis.md quotes it)."""
    p = data["poisson"]
    lines = [f"Poisson-Voronoi (phi -> 0, V/<V>): delta = {p['delta']:.3f} +- {p['delta_err']:.3f},"
             f" m = {p['m']:.3f} +- {p['m_err']:.3f}, var(V/<V>) = "
             f"{p['var_v_over_mean_sample']:.4f} (fit {p['var_v_over_mean_fit']:.4f}), "
             f"KS {p['ks']:.4f}, {p['n_volumes']} cells", "",
             "| phi | delta | m | var(phi_v) sample | var(phi_v) 3Gamma | ratio to 0.1 (sample) "
             "| KS | g(d+) | CS | solid max |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(
            f"| {r['phi']:.3f} | {r['delta']:.3f} +- {r['delta_err']:.3f} | {r['m']:.2f} +- "
            f"{r['m_err']:.2f} | {r['var_phi_v_sample']:.4e} +- {r['var_phi_v_sample_err']:.1e}"
            f" | {r['var_phi_v_fit']:.4e} | {r.get('var_ratio_sample', float('nan')):.3f} | "
            f"{r['ks']:.4f} | {r['g_contact']:.3f} +- {r['g_contact_err']:.3f} | "
            f"{r['g_contact_cs']:.3f} | {r['solid_fraction_max']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000, help="spheres in the box (3000, as shipped)")
    ap.add_argument("--phis", type=float, nargs="+", default=DEFAULT_PHIS)
    ap.add_argument("--samples", type=int, default=24, help="samples per phi (24)")
    ap.add_argument("--equil", type=int, default=400, help="equilibration sweeps, phi < 0.4")
    ap.add_argument("--equil-dense", type=int, default=1200, help="... phi >= 0.4 (1200)")
    ap.add_argument("--equil-freezing", type=int, default=5000,
                    help="... phi >= 0.494, the metastable fluid (5000)")
    ap.add_argument("--equil-glassy", type=int, default=8000,
                    help="... phi > 0.55, approaching the glass transition (8000)")
    ap.add_argument("--spacing", type=int, default=25, help="sweeps between samples, phi < 0.4")
    ap.add_argument("--spacing-dense", type=int, default=50, help="... phi >= 0.4 (50)")
    ap.add_argument("--blocks", type=int, default=8, help="jackknife blocks (8)")
    ap.add_argument("--poisson-boxes", type=int, default=24, help="Poisson boxes of N points")
    ap.add_argument("--seed", type=int, default=20180308)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "three_gamma")
    ap.add_argument("--refit", action="store_true",
                    help="refit the volumes saved in --work, no new sampling")
    ap.add_argument("--summary", action="store_true",
                    help="print the table in --out as Markdown and exit")
    ap.add_argument("--refit-summary", action="store_true",
                    help="refit every row of --out from its stored percentiles and sample "
                         "moments (no volumes needed) and rewrite it")
    ap.add_argument("--check", action="store_true",
                    help="independent sampling at --phis (use another --seed and --n); "
                         "stored as independent_check in --out")
    args = ap.parse_args(argv)
    if args.refit_summary:
        data = json.loads(args.out.read_text())
        data["rows"] = [refit_summary_row(r) for r in data["rows"]]
        data["description"] = ("3Gamma parameters of the Voronoi free volume V_f/V_p (paper "
                               "eq 35) of equilibrium hard-sphere fluids: " + MOMENTS_FIT
                               + "; generated by tools/fit_three_gamma.py")
        data["generator"]["refit_summary"] = _dt.datetime.now(_dt.timezone.utc).isoformat(
            timespec="seconds")
        args.out.write_text(json.dumps(data, indent=1) + "\n")
        for r in data["rows"]:
            log(f"phi = {r['phi']}: delta {r['delta_ml']:.3f} -> {r['delta']:.3f}, m "
                f"{r['m_ml']:.2f} -> {r['m']:.2f}; mean phi_v "
                f"{r['mean_phi_v_fit'] / r['mean_phi_v_sample'] - 1:+.1e}, var "
                f"{r['var_phi_v_fit'] / r['var_phi_v_sample'] - 1:+.1e}")
        return 0
    if args.check:
        data = json.loads(args.out.read_text())
        data["independent_check"] = independent_check(args)
        args.out.write_text(json.dumps(data, indent=1) + "\n")
        return 0
    if args.summary:
        print(summary_markdown(json.loads(args.out.read_text())))
        return 0
    args.work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    t_start = time.time()

    log(f"Poisson-Voronoi row: {args.poisson_boxes} boxes of {args.n} points")
    poisson = poisson_row(args.n, args.poisson_boxes, np.random.default_rng(args.seed + 1),
                          args.blocks)
    log(f"  delta = {poisson['delta']:.4f} +- {poisson['delta_err']:.4f}, m = "
        f"{poisson['m']:.4f} +- {poisson['m_err']:.4f}")

    rows = []
    skipped: list[float] = []
    mc = None
    for phi in sorted(args.phis):
        npz = args.work / f"phi_{phi:.4f}.npz"
        if args.refit:
            with np.load(npz, allow_pickle=False) as z:
                xs = [z[f"x{i}"] for i in range(int(z["n_samples"]))]
                checks = json.loads(str(z["checks"]))
        else:
            if mc is None:
                start = min(phi, 0.05)
                pos, box = hs.random_configuration(args.n, start, rng)
                mc = hs.HardSphereMC(pos, box, rng, step=0.3)
            snapshot = (mc.pos.copy(), mc.box, mc.step)
            for attempt in range(3):
                xs, checks = sample_phi(mc, phi, args, rng)
                checks["attempt"] = attempt
                if len(xs) >= args.samples // 2:
                    break
                log(f"  phi = {phi}: {checks['rejected_crystalline']} samples crystallised; "
                    "restarting from the last fluid state with a fresh seed")
                rng = np.random.default_rng(rng.integers(2 ** 63))
                mc = hs.HardSphereMC(snapshot[0], snapshot[1], rng, step=snapshot[2])
            else:
                log(f"  phi = {phi}: the fluid keeps crystallising; stopping the chain here")
                skipped = [p for p in sorted(args.phis) if p >= phi]
                break
            np.savez_compressed(npz, n_samples=len(xs), checks=json.dumps(checks),
                                final_positions=mc.pos, final_box=mc.box, final_step=mc.step,
                                **{f"x{i}": x.astype(np.float64) for i, x in enumerate(xs)})
        row = fit_row(phi, xs, args.blocks)
        row.update(checks)
        row["equilibrium_ok"] = equilibrium_ok(row)
        rows.append(row)
        log(f"phi = {phi:.3f}: delta = {row['delta']:.4f}+-{row['delta_err']:.4f} m = "
            f"{row['m']:.3f}+-{row['m_err']:.3f} var(phi_v) sample {row['var_phi_v_sample']:.4e}"
            f" fit {row['var_phi_v_fit']:.4e} KS {row['ks']:.4f} g(d+) {row['g_contact']:.3f}"
            f" (CS {row['g_contact_cs']:.3f}) solid {row['solid_fraction_max']:.3f}"
            f" rejected {row['rejected_crystalline']} [{row['seconds']:.0f} s]")

    ref = next((r for r in rows if abs(r["phi"] - 0.1) < 1e-9), None)
    if ref is not None:
        for r in rows:
            r["var_ratio_sample"] = r["var_phi_v_sample"] / ref["var_phi_v_sample"]
            r["var_ratio_fit"] = r["var_phi_v_fit"] / ref["var_phi_v_fit"]
    out = {
        "format": "taichi_shock-three-gamma-fit", "version": 1,
        "description": "3Gamma parameters of the Voronoi free volume V_f/V_p (paper eq 35) of "
                       "equilibrium hard-sphere fluids, fitted by maximum likelihood with alpha "
                       "fixed by the mean (eq 36); generated by tools/fit_three_gamma.py",
        "units": "free volume in units of the particle volume V_p; alpha for that unit",
        "generator": {"n_particles": args.n, "samples_per_phi": args.samples,
                      "equil_sweeps": args.equil, "equil_sweeps_dense": args.equil_dense,
                      "equil_sweeps_freezing": args.equil_freezing,
                      "equil_sweeps_glassy": args.equil_glassy,
                      "spacing_sweeps": args.spacing, "spacing_sweeps_dense": args.spacing_dense,
                      "jackknife_blocks": args.blocks, "seed": args.seed,
                      "command": " ".join(["python", "tools/fit_three_gamma.py"]
                                          + (argv if argv is not None else sys.argv[1:])),
                      "python": platform.python_version(),
                      "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                      "seconds": round(time.time() - t_start, 1),
                      "sampling_seconds": round(sum(r["seconds"] for r in rows), 1),
                      "refit": bool(args.refit)},
        "poisson": poisson,
        "skipped_crystallised": skipped,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    log(f"wrote {args.out} ({time.time() - t_start:.0f} s)")
    # a reminder of the fitted law's own consistency
    for r in rows:
        g = ThreeGamma.at_phi(r["delta"], r["m"], r["phi"])
        assert abs(g.mean - r["mean_vf_exact"]) < 1e-9 * max(1.0, r["mean_vf_exact"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
