#!/usr/bin/env python
"""Figure of the upstream (inflow) structure: slab volume fraction along x, g(r) against the
equilibrium hard-sphere fluid (Percus-Yevick g(r), Carnahan-Starling contact value), and the
density across the insertion seams.

Two sources:

* default: the open boundaries alone, force-free (pure advection at u0 through
  [x_in, x_out], exactly step 2 of Simulation.step), for a scene's geometry and phi0::

      python tools/upstream_structure.py --out upstream.png                  # default scene
      python tools/upstream_structure.py --scene scenes/case2_full_e0.7.toml --width 30 \
          --length 600 --out case2_upstream.png

* ``--run RUN_DIR/run.h5``: the statistics samples of a real run (docs/architecture.md layout),
  restricted to the upstream part x in [x_in, 0 - 1 d) (before the shock acts)::

      python tools/upstream_structure.py --run runs/default/run.h5 --out up.png

Prints one JSON line with the numbers (slab deviations, contact value, chi^2 against PY,
insertion cost per batch).
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.domain.hard_spheres import (  # noqa: E402
    SPHERE_VOLUME,
    bin_average,
    carnahan_starling_contact,
    contact_value_fit,
    cs_structure_factor_zero,
    percus_yevick_contact,
    percus_yevick_rdf,
    rdf_from_counts,
    slab_pair_counts,
)

SLAB = 5.0


def from_stream(args) -> dict:
    from taichi_shock.domain.free_stream import ForceFreeStream
    from taichi_shock.domain.inflow import InflowInserter
    from taichi_shock.domain.outflow import OutflowRemover
    from taichi_shock.engine.backend import init_taichi
    from taichi_shock.engine.state import ParticleState
    from taichi_shock.running.scene import load_scene

    scene = load_scene(args.scene)
    phi0 = args.phi0 if args.phi0 is not None else scene.gas.phi0
    width = args.width if args.width is not None else scene.domain.width_d
    x_in = -scene.domain.upstream_d
    x_out = scene.domain.downstream_d if args.x_out is None else args.x_out
    init_taichi("cpu", "f64")
    ins = InflowInserter(x_in, width, phi0, 1.0, batch_width=scene.inflow.batch_width_d,
                         mc_sweeps=scene.inflow.mc_sweeps,
                         rng=np.random.default_rng(args.seed))
    cap = int(1.3 * ins.mean_count(x_out - ins.lowest_x)) + 256
    fs = ForceFreeStream(ParticleState(cap), ins, OutflowRemover(x_out))
    t0 = time.perf_counter()
    fs.fill()
    fill_s = time.perf_counter() - t0
    fill_batches = ins.batches
    xi0 = ins.frontier
    dt = 0.5
    edges_x = np.arange(x_in, x_out + 1e-9, SLAB)
    counts, n_samples = np.zeros(len(edges_x) - 1), 0
    snaps = []
    snap_every = int(round((x_out - x_in) / dt))
    stream = []
    t_batches = time.process_time()
    for k in range(1, int(round(args.length / dt)) + 1):
        _, new = fs.step(dt)
        if len(new):
            stream.append(new - np.array([fs.time, 0.0, 0.0]))
        if k % 2 == 0:
            counts += np.histogram(fs.positions()[:, 0], bins=edges_x)[0]
            n_samples += 1
        if k % snap_every == 0:
            snaps.append(fs.positions())
    stream_cpu = time.process_time() - t_batches
    stream_batches = ins.batches - fill_batches
    slab_phi = counts / max(n_samples, 1) * SPHERE_VOLUME / (SLAB * width**2)
    n_passed = phi0 / SPHERE_VOLUME * width**2 * args.length
    sigma = math.sqrt(cs_structure_factor_zero(phi0) / n_passed)
    s = np.concatenate(stream) if stream else np.zeros((0, 3))
    if len(s):  # g(r) from all the streamed material at once (one long configuration)
        snaps, x_range = [s], (float(s[:, 0].min()), float(s[:, 0].max()))
    else:
        x_range = (x_in, x_out)
    return dict(
        phi0=phi0, width=width, x_in=x_in, x_out=x_out, edges_x=edges_x, slab_phi=slab_phi,
        slab_sigma=np.full(len(slab_phi), sigma), snaps=snaps, x_range=x_range,
        stream=s, xi0=xi0, batch_width=ins.batch_width, ledger=fs.ledger.as_dict(),
        cost={"fill_s": fill_s, "fill_batches": fill_batches,
              "stream_batches": stream_batches,
              "cpu_s_per_batch_incl_stepping": stream_cpu / max(stream_batches, 1),
              "particles_per_batch": ins.mean_count(ins.batch_width),
              "insert_s_per_batch": ins.timings()["seconds_per_batch"]},
        source=f"force-free stream, {args.length:g} d of material",
    )


def from_run(args) -> dict:
    import h5py

    with h5py.File(args.run, "r") as f:
        dom = f["/domain"].attrs
        x_in, width = float(dom["x_in"]), float(dom["width"])
        smp = f["/samples"]
        off = smp["offset"][:]
        pos = smp["position"][:]
        sc = f["/scene"].attrs["toml"]
    from taichi_shock.running.scene import loads_scene

    phi0 = loads_scene(sc).gas.phi0
    x_hi = -1.0  # the shock acts on particles with x > -1/2; keep clear of it
    edges_x = np.arange(x_in, x_hi - SLAB + 1e-9 + SLAB, SLAB)
    edges_x = edges_x[edges_x <= x_hi + 1e-9]
    counts = np.zeros(len(edges_x) - 1)
    snaps = []
    for k in range(len(off) - 1):
        p = pos[off[k]:off[k + 1]].astype(float)
        counts += np.histogram(p[:, 0], bins=edges_x)[0]
        snaps.append(p)
    n_samples = max(len(off) - 1, 1)
    slab_phi = counts / n_samples * SPHERE_VOLUME / (SLAB * width**2)
    # samples are correlated in time; the error bar assumes independent material per sample
    sigma = np.sqrt(cs_structure_factor_zero(phi0) / np.maximum(counts, 1))
    return dict(phi0=phi0, width=width, x_in=x_in, x_out=x_hi, edges_x=edges_x,
                slab_phi=slab_phi, slab_sigma=sigma, snaps=snaps, x_range=(x_in, x_hi),
                stream=None, source=f"{args.run}: {n_samples} samples, x < {x_hi:g}",
                ledger=None, cost=None)


def structure(data: dict) -> dict:
    phi0, width = data["phi0"], data["width"]
    r_max = min(3.0, 0.5 * width - 1e-9)
    edges = np.arange(1.0, r_max + 1e-9, 0.025)
    lo, hi = data["x_range"]
    h = [np.zeros(len(edges) - 1), np.zeros(len(edges) - 1)]
    n_ref, rhos = 0, []
    for p in data["snaps"]:
        (a, b), nr, rho = slab_pair_counts(p, width, lo, hi, edges)
        h[0] += a
        h[1] += b
        n_ref += nr
        rhos.append(rho)
    # the full g(r), from 0 (the core) for the plot
    g, err = rdf_from_counts(h, n_ref, float(np.mean(rhos)), edges)
    contact, c_err = contact_value_fit(g, err, edges, r_fit=1.3 if phi0 <= 0.15 else 1.15)
    py = bin_average(lambda r: percus_yevick_rdf(r, phi0), edges)
    chi2 = float((((g - py) / err) ** 2).sum())
    return dict(edges=edges, g=g, err=err, py=py, contact=contact, contact_err=c_err,
                chi2=chi2, dof=len(g))


def bench(args) -> int:
    """Cost of insertion alone: the initial fill of the scene's domain, then batches."""
    from taichi_shock.domain.inflow import InflowInserter
    from taichi_shock.running.scene import load_scene

    scene = load_scene(args.scene)
    phi0 = args.phi0 if args.phi0 is not None else scene.gas.phi0
    width = args.width if args.width is not None else scene.domain.width_d
    x_in = -scene.domain.upstream_d
    x_out = scene.domain.downstream_d if args.x_out is None else args.x_out
    ins = InflowInserter(x_in, width, phi0, 1.0, batch_width=scene.inflow.batch_width_d,
                         mc_sweeps=scene.inflow.mc_sweeps,
                         rng=np.random.default_rng(args.seed))
    w0, c0 = time.perf_counter(), time.process_time()
    pos, _ = ins.initial_fill(x_in, x_out)
    fill = {"fill_wall_s": time.perf_counter() - w0, "fill_cpu_s": time.process_time() - c0,
            "fill_particles": len(pos), "fill_length_d": x_out - ins.frontier}
    wall, cpu, sizes = [], [], []
    while len(wall) < args.batches:
        w0, c0 = time.perf_counter(), time.process_time()
        p, _ = ins.advance(ins.batch_width)  # exactly one batch per call
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        sizes.append(len(p))
    print(json.dumps({"phi0": phi0, "width": width, "batch_width": ins.batch_width,
                      "mc_sweeps": ins.mc_sweeps, **fill, "batches": len(wall),
                      "particles_per_batch": float(np.mean(sizes)),
                      "batch_wall_s_mean": float(np.mean(wall)),
                      "batch_wall_s_max": float(np.max(wall)),
                      "batch_cpu_s_mean": float(np.mean(cpu))}))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=None, help="scene file (default: the packaged one)")
    ap.add_argument("--run", default=None, help="read RUN_DIR/run.h5 instead of streaming")
    ap.add_argument("--phi0", type=float, default=None)
    ap.add_argument("--width", type=float, default=None, help="cross-section (d)")
    ap.add_argument("--x-out", type=float, default=None, help="outflow plane (d)")
    ap.add_argument("--length", type=float, default=300.0, help="material streamed (d)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="upstream_structure.png")
    ap.add_argument("--bench", action="store_true",
                    help="only time the insertion (fill + --batches batches), no figure")
    ap.add_argument("--batches", type=int, default=20)
    args = ap.parse_args(argv)
    if args.bench:
        return bench(args)

    data = from_run(args) if args.run else from_stream(args)
    st = structure(data)
    phi0 = data["phi0"]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = 3 if data["stream"] is not None else 2
    fig, ax = plt.subplots(1, ncol, figsize=(5.2 * ncol, 4.2))
    xc = 0.5 * (data["edges_x"][1:] + data["edges_x"][:-1])
    ax[0].errorbar(xc, data["slab_phi"] / phi0, yerr=data["slab_sigma"], fmt="o", ms=4,
                   label="slab (5 d) ensemble")
    ax[0].axhspan(0.99, 1.01, color="0.85", label="phi0 +- 1 %")
    ax[0].axhline(1.0, color="k", lw=0.8)
    ax[0].set_xlabel("x / d")
    ax[0].set_ylabel("phi / phi0")
    ax[0].set_title(f"volume fraction, phi0 = {phi0:g}")
    ax[0].legend(fontsize=8)

    e = st["edges"]
    rc = 0.5 * (e[1:] + e[:-1])
    r_line = np.linspace(1.0, e[-1], 400)
    ax[1].errorbar(rc, st["g"], yerr=st["err"], fmt=".", ms=3, label="inserted")
    ax[1].plot(r_line, percus_yevick_rdf(r_line, phi0), "r-", lw=1, label="Percus-Yevick")
    ax[1].plot([1.0], [carnahan_starling_contact(phi0)], "k*", ms=10,
               label="Carnahan-Starling g(d+)")
    ax[1].errorbar([1.0], [st["contact"]], yerr=[st["contact_err"]], fmt="s", mfc="none",
                   color="C0", label="fit g(d+)")
    ax[1].set_xlabel("r / d")
    ax[1].set_ylabel("g(r)")
    ax[1].set_title(f"chi2/dof vs PY = {st['chi2'] / st['dof']:.2f}")
    ax[1].legend(fontsize=8)

    seam = None
    if data["stream"] is not None and len(data["stream"]):
        s, b = data["stream"], data["batch_width"]
        sel = s[:, 0] < data["xi0"] - b
        phase = np.mod(s[sel, 0] - data["xi0"], b)
        h, edges = np.histogram(phase, bins=20, range=(0.0, b))
        mean = sel.sum() / 20
        seam = h / mean
        ax[2].errorbar(0.5 * (edges[1:] + edges[:-1]), seam, yerr=1 / np.sqrt(mean), fmt="o",
                       ms=4)
        ax[2].axhline(1.0, color="k", lw=0.8)
        ax[2].set_xlabel(f"position within a batch / d (seams at 0 and {b:g})")
        ax[2].set_ylabel("density / mean")
        ax[2].set_title("across the insertion seams")
    fig.suptitle(data["source"], fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)

    dev = data["slab_phi"] / phi0 - 1
    summary = {
        "source": data["source"], "phi0": phi0, "width": data["width"],
        "slab_max_abs_dev": float(np.abs(dev).max()), "slab_sigma": float(
            np.max(data["slab_sigma"])),
        "contact": st["contact"], "contact_err": st["contact_err"],
        "contact_cs": float(carnahan_starling_contact(phi0)),
        "contact_py": float(percus_yevick_contact(phi0)),
        "chi2_py": st["chi2"], "dof": st["dof"],
        "seam_max_abs_dev": None if seam is None else float(np.abs(seam - 1).max()),
        "ledger": data["ledger"], "cost": data["cost"], "figure": args.out,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
