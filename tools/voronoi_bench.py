"""Benchmark (not a test): host Voronoi (Voro++) against the Taichi backend, one run.

    python tools/voronoi_bench.py                      # both configurations, 150,000 points
    python tools/voronoi_bench.py --config uniform --arch cpu --repeat 3
    python tools/voronoi_bench.py --checkpoint RUN/checkpoints/ckpt_X.tsck \
        --scene RUN/scene.toml --bands -45 0 50 150 300 495 --threads 1

Configurations, both in the case 1 box (200 x 30 x 30 d, walls in x, periodic in y and z):

* ``uniform``: 150,000 uniformly random points (Poisson: the most faces per cell);
* ``shock``: hard-sphere-like, unit spheres that do not overlap: phi 0.1 upstream by random
  sequential addition, phi 0.56 downstream (an fcc lattice melted by 80 parallel hard-sphere
  Monte Carlo moves of 30 % of the particles each), about 149,000 points.

With ``--checkpoint`` (and the run's ``--scene`` for its domain), the Taichi backend alone on a
real bed: for each x band between consecutive ``--bands`` edges, the cells of that band built
with every particle a generator (as an adaptive refresh builds them), in us a cell, with the
band's phi and the first pass's mean diagnostics (points buffered, bisectors tested, clips,
rings + 1) and retries. ``--topology STEPS`` adds, per band, the share of its cells whose
combinatorics change when the bed drifts ballistically for STEPS steps of the run at the
checkpoint's velocities (the Delaunay tetrahedra of the cell's particle, from Qhull, change):
what a refresh that reused the previous cell's structure could keep.

Every timed call is a complete ``volumes(positions, bounds, periodic)`` (grid build, kernels,
retries, result extraction); Taichi is warmed up (compiled) first. Prints a table and the
ratios measured in this one run, plus a JSON line.
"""

import argparse
import json
import os
import platform
import resource
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

BOUNDS = ((-100.0, 100.0), (-15.0, 15.0), (-15.0, 15.0))
PERIODIC = (False, True, True)


def uniform(n, seed=1):
    rng = np.random.default_rng(seed)
    lo = np.array([b[0] for b in BOUNDS])
    hi = np.array([b[1] for b in BOUNDS])
    return lo + (hi - lo) * rng.random((n, 3))


def _rsa(n_target, lo, hi, box_y, box_z, rng):
    length = hi - lo
    box = np.array([length[0] + 3.0, box_y, box_z])
    pts = np.zeros((0, 3))
    while len(pts) < n_target:
        cand = rng.random((max(64, n_target // 10), 3)) * length
        if len(pts):
            d, _ = cKDTree(pts, boxsize=box).query(cand, k=1)
            cand = cand[d >= 1.0]
        pairs = cKDTree(cand, boxsize=box).query_pairs(1.0, output_type="ndarray")
        keep = np.ones(len(cand), bool)
        if len(pairs):
            keep[pairs.max(axis=1)] = False
        pts = np.concatenate([pts, cand[keep]])[:n_target]
    return pts + lo


def _melt(p, lo, hi, periodic_len, rng, sweeps, step, fraction=0.3):
    """Parallel hard-sphere MC: move a random fraction at once, undo the moves that overlap."""
    box = np.array([hi[0] - lo[0] + 3.0, periodic_len[0], periodic_len[1]])
    for _ in range(sweeps):
        trial = p.copy()
        moved = rng.random(len(p)) < fraction
        trial[moved] += rng.uniform(-step, step, (int(moved.sum()), 3))
        out = moved & ((trial[:, 0] < lo[0]) | (trial[:, 0] > hi[0] - 1e-9))
        trial[out] = p[out]
        moved &= ~out
        while True:
            q = trial - np.array([lo[0], -15.0, -15.0])
            q[:, 1:] = np.mod(q[:, 1:], periodic_len)
            tree = cKDTree(q, boxsize=box)
            idx = np.flatnonzero(moved)
            hits = tree.query_ball_point(q[idx], 1.0, return_length=True)
            bad = idx[hits > 1]  # itself and at least one other
            if not len(bad):
                break
            trial[bad] = p[bad]
            moved[bad] = False
        p = trial
    return p


def shock_like(seed=2, phi_up=0.1, phi_down=0.56, sweeps=80):
    rng = np.random.default_rng(seed)
    ly = BOUNDS[1][1] - BOUNDS[1][0]
    ny = 19
    a_yz = ly / ny
    a_x = 4 * (np.pi / 6) / (phi_down * a_yz**2)
    nx = 97
    x_s = BOUNDS[0][1] - nx * a_x
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]]) + 0.25
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(ny), indexing="ij"), -1)
    cells = (idx.reshape(-1, 1, 3) + basis[None]).reshape(-1, 3)
    down = cells * np.array([a_x, a_yz, a_yz]) + np.array([x_s, BOUNDS[1][0], BOUNDS[2][0]])
    start = down.copy()
    down = _melt(down, np.array([x_s, 0, 0]), np.array([BOUNDS[0][1], 0, 0]),
                 np.array([ly, ly]), rng, sweeps, 0.1)
    # a particle that never moved keeps exact lattice neighbours (degenerate vertices)
    unmoved = int(np.count_nonzero(np.all(down == start, axis=1)))
    n_up = int(round(phi_up * (x_s - BOUNDS[0][0] - 1.0) * ly * ly / (np.pi / 6)))
    up = _rsa(n_up, np.array([BOUNDS[0][0], BOUNDS[1][0], BOUNDS[2][0]]),
              np.array([x_s - 1.0, BOUNDS[1][1], BOUNDS[2][1]]), ly, ly, rng)
    p = np.concatenate([up, down])
    q = p - np.array([BOUNDS[0][0] - 1.0, BOUNDS[1][0], BOUNDS[2][0]])
    q[:, 1:] = np.mod(q[:, 1:], ly)
    dmin = cKDTree(q, boxsize=[203.0, ly, ly]).query(q, k=2)[0][:, 1].min()
    info = {"n_upstream": len(up), "n_downstream": len(down), "x_shock": float(x_s),
            "phi_up": phi_up, "phi_down": phi_down, "min_distance": float(dmin),
            "mc_sweeps": sweeps, "unmoved_lattice_points": unmoved}
    return p, info


def _cpu_s():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(fn, repeat):
    """Best wall time of `repeat` calls, all wall times, the CPU seconds of the best call."""
    best, out, cpu_best = float("inf"), None, 0.0
    times = []
    for _ in range(repeat):
        c0 = _cpu_s()
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        if times[-1] < best:
            best, cpu_best = times[-1], _cpu_s() - c0
    return best, times, out, cpu_best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", choices=("uniform", "shock", "both"), default="both")
    ap.add_argument("--n", type=int, default=150_000, help="points for 'uniform'")
    ap.add_argument("--arch", default="auto", help="Taichi arch: auto, cpu, cuda")
    ap.add_argument("--threads", type=int, default=None, help="Taichi CPU threads")
    ap.add_argument("--repeat", type=int, default=2, help="timed calls per backend (best kept)")
    ap.add_argument("--layout", nargs="+", default=["auto"],
                    choices=("auto", "slot", "interleaved"),
                    help="scratch layouts of the Taichi backend to time, one after another "
                         "(auto: slot on the CPU, interleaved on a GPU)")
    ap.add_argument("--cache", default=None,
                    help="save/load the 'shock' configuration here (.npy) to skip generating")
    ap.add_argument("--no-public", action="store_true",
                    help="skip pyvoro2's public compute route (slow Python duplicate scan)")
    ap.add_argument("--checkpoint", default=None, help="a run's checkpoint: its bed, by band")
    ap.add_argument("--scene", default=None, help="the run's scene.toml (its domain)")
    ap.add_argument("--topology", type=int, default=None, metavar="STEPS",
                    help="with --bands: the share of each band's cells whose topology changes "
                         "in STEPS steps of ballistic drift")
    ap.add_argument("--bands", type=float, nargs="+", default=None, metavar="X",
                    help="band edges in d for --checkpoint")
    args = ap.parse_args(argv)

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    if args.checkpoint:
        return bands(args)
    from taichi_shock.benchmarks.machine import proc_stat
    from taichi_shock.domain.voronoi.host import HostVoronoi
    from taichi_shock.domain.voronoi.taichi_cells import TaichiVoronoi
    from taichi_shock.engine.backend import init_taichi

    arch = init_taichi(args.arch, "f64", threads=args.threads)
    machine = {"cpus": os.cpu_count(), "platform": platform.platform(), "arch": arch,
               "load_avg_start": os.getloadavg()}
    stat0 = proc_stat()
    configs = ["uniform", "shock"] if args.config == "both" else [args.config]
    results = []
    for name in configs:
        if name == "uniform":
            p, info = uniform(args.n), {"n": args.n}
        else:
            t0 = time.perf_counter()
            if args.cache and os.path.exists(args.cache):
                p, info = np.load(args.cache), {"cached": args.cache}
            else:
                p, info = shock_like()
                if args.cache:
                    np.save(args.cache, p)
            info["generate_s"] = time.perf_counter() - t0
        info["n"] = len(p)
        t_host, th, v_host, c_host = timed(
            lambda p=p: HostVoronoi().volumes(p, BOUNDS, PERIODIC), args.repeat)
        t_pub = c_pub = None
        if not args.no_public:
            t_pub, _, _, c_pub = timed(
                lambda p=p: HostVoronoi(fast=False).volumes(p, BOUNDS, PERIODIC), 1)
        for layout in args.layout:
            tv = TaichiVoronoi(layout=layout)
            tv.volumes(p[:2000], BOUNDS, PERIODIC)  # compile / load the kernel
            t_taichi, tt, v_taichi, c_taichi = timed(
                lambda p=p, tv=tv: tv.volumes(p, BOUNDS, PERIODIC), args.repeat)
            stats = dict(tv.stats)
            row = {"config": name, **info, "layout": layout, "taichi_s": t_taichi,
                   "taichi_all_s": tt, "taichi_cpu_s": c_taichi, "host_fast_s": t_host,
                   "host_fast_all_s": th, "host_fast_cpu_s": c_host,
                   "ratio_host_fast": t_host / t_taichi,
                   "max_rel_diff": float(np.max(np.abs(v_taichi - v_host) / v_host)),
                   "n_rel_diff_above_1e-10": int(np.count_nonzero(
                       np.abs(v_taichi - v_host) > 1e-10 * v_host)),
                   "taichi_stats": stats}
            if t_pub is not None:
                row.update(host_public_s=t_pub, host_public_cpu_s=c_pub,
                           ratio_host_public=t_pub / t_taichi)
            results.append(row)
            print(f"{name:8s} n={len(p):7d}  taichi({arch}, {layout}) {t_taichi:7.3f} s   "
                  f"host(fast) {t_host:7.3f} s  x{t_host / t_taichi:5.1f}"
                  + (f"   host(pyvoro2.compute) {t_pub:7.3f} s  x{t_pub / t_taichi:5.1f}"
                     if t_pub is not None else "")
                  + f"   max rel diff {row['max_rel_diff']:.2e}"
                  + f"   retried {stats.get('retried')}, from the host {stats.get('host')}"
                  + f"   (cpu s: taichi {c_taichi:.2f}, host {c_host:.2f})", flush=True)
    machine["load_avg_end"] = os.getloadavg()
    stat1 = proc_stat()
    if stat0 and stat1:
        total = stat1[2] - stat0[2]
        machine["machine_busy_fraction"] = (stat1[0] - stat0[0]) / total
        machine["steal_fraction"] = (stat1[1] - stat0[1]) / total
        print(f"machine during the run: busy {machine['machine_busy_fraction']:.0%}, "
              f"stolen by the hypervisor {machine['steal_fraction']:.0%}, load average "
              f"{machine['load_avg_start'][0]:.1f} -> {machine['load_avg_end'][0]:.1f}")
    print(json.dumps({"machine": machine, "results": results}))
    return 0


PAD = 5.0  # d of neighbours and images around a band for its triangulation


def _tetrahedra(pts, ids, width):
    """Delaunay tetrahedra (sorted particle ids, periodic images in y and z tagged by their
    shift) of ``pts`` in a box periodic in y and z of side ``width`` centred on 0. ``pts``
    are not wrapped here: a particle that drifted across a face keeps its tag."""
    from scipy.spatial import Delaunay

    allp, alli = [pts], [ids]
    for k, (sy, sz) in enumerate([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)
                                  if (a, b) != (0, 0)]):
        img = pts + np.array([0.0, sy * width, sz * width])
        near = np.all(np.abs(img[:, 1:]) < width / 2 + PAD, axis=1)
        allp.append(img[near])
        alli.append(ids[near] + (k + 1) * (1 << 40))
    ids_all = np.concatenate(alli)
    tets = np.sort(ids_all[Delaunay(np.concatenate(allp)).simplices], axis=1)
    return set(map(tuple, tets))


def topology_change(pos, drift, sub, width) -> float:
    """The share of the cells ``sub`` whose Delaunay tetrahedra change when every particle
    moves by ``drift`` (triangulated with the particles and images within PAD of the band:
    a cell's tetrahedra are its own and its images', so only the originals are counted)."""
    from taichi_shock.domain.voronoi.backends import wrap_into

    lo, hi = pos[sub, 0].min(), pos[sub, 0].max()
    near = np.flatnonzero((pos[:, 0] > lo - PAD) & (pos[:, 0] < hi + PAD))
    half = width / 2
    base = wrap_into(pos[near], ((-np.inf, np.inf), (-half, half), (-half, half)), PERIODIC)
    before = _tetrahedra(base, near, width)
    after = _tetrahedra(base + drift[near], near, width)  # unwrapped: the same images
    changed = {q for t in before ^ after for q in t if q < (1 << 40)}
    return len(changed & set(sub.tolist())) / len(sub)


def bands(args) -> int:
    """The Taichi backend on a checkpoint's bed, band by band (see the module docstring)."""
    from taichi_shock.domain.voronoi.taichi_cells import TaichiVoronoi
    from taichi_shock.engine.backend import init_taichi
    from taichi_shock.io.checkpoint import read_checkpoint
    from taichi_shock.running.scene import load_scene

    if not args.scene or not args.bands or len(args.bands) < 2:
        raise SystemExit("--checkpoint needs --scene and at least two --bands edges")
    arch = init_taichi(args.arch, "f64", threads=args.threads)
    d = load_scene(args.scene).domain
    x_in, x_out, w = -d.upstream_d, d.downstream_d, d.width_d
    ck = read_checkpoint(args.checkpoint)
    act = ck.arrays["active"] == 1
    pos = np.asarray(ck.arrays["position"], float)[act]
    vel = np.asarray(ck.arrays["velocity"], float)[act]
    inside = (pos[:, 0] >= x_in) & (pos[:, 0] <= x_out)
    pos, vel = pos[inside], vel[inside]
    drift = None
    if args.topology:
        drift = args.topology * ck.meta["time"] / ck.meta["step"] * vel
    bounds = ((x_in, x_out), (-w / 2, w / 2), (-w / 2, w / 2))
    tv = TaichiVoronoi()
    tv.volumes(pos[:2000], bounds, PERIODIC)  # compile / load the kernel
    rows = []
    print(f"{args.checkpoint}: {len(pos)} particles inside the walls, {arch}, "
          f"{args.threads or 'all'} threads")
    for lo, hi in zip(args.bands[:-1], args.bands[1:], strict=True):
        sub = np.flatnonzero((pos[:, 0] >= lo) & (pos[:, 0] < hi)).astype(np.int32)
        if not len(sub):
            continue
        best, _, _, _ = timed(lambda sub=sub: tv.volumes(pos, bounds, PERIODIC, subset=sub),
                              args.repeat)
        diag = np.mean(tv.last_diag[sub] if len(tv.last_diag) == len(pos) else tv.last_diag,
                       axis=0)
        row = {"x": [lo, hi], "phi": float(np.pi / 6 * len(sub) / ((hi - lo) * w * w)),
               "cells": len(sub), "us_per_cell": 1e6 * best / len(sub),
               "buffered": diag[0], "tested": diag[1], "clips": diag[2],
               "rings": diag[3] - 1, "retried": tv.stats.get("retried")}
        if drift is not None:
            row["topology_changed"] = topology_change(pos, drift, sub, w)
        rows.append(row)
        print(f"  x {lo:6.1f} .. {hi:6.1f}  phi {row['phi']:.3f}  {len(sub):7d} cells  "
              f"{row['us_per_cell']:6.2f} us a cell  buffered {diag[0]:5.1f}  tested "
              f"{diag[1]:5.1f}  clips {diag[2]:5.1f}  rings {diag[3] - 1:4.2f}  retried "
              f"{row['retried']}" + (f"  topology changed {100 * row['topology_changed']:.1f} %"
                                     if drift is not None else ""), flush=True)
    print(json.dumps({"checkpoint": args.checkpoint, "bands": rows}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
