#!/usr/bin/env python3
"""Where a shock step's time goes on a formed bed: each part of the step timed on its own.

    python tools/dem_parts.py --scene RUN/scene.toml --checkpoint RUN/checkpoints/CKPT.tsck \\
        [--threads 1] [--repeat 15] [--no-gas-peer] [--laws] [--dense-from 40] \\
        [--dilute-below 10] [--law-launches] [--json OUT.json]

``taichi-shock bench --scene`` times whole steps by phase; this splits the phases into the
calls the step makes, each called ``--repeat`` times on the checkpoint's bed (after a short
warm-up that compiles every kernel), medians in ms:

- the list build as the plain kernels make it (a GPU's schedule), part by part: the sort by
  cell (every per-particle field permuted), the rows (the 27-cell scan), and the finish
  (CSR offsets and compression, reference positions, slabs and chunks); then the whole
  build as a run makes it on this arch (``VerletList.rebuild``: pooled on the CPU);
- the force pass (contacts, a distance test per list entry, and the gas laws of every
  particle in the same pass), and the same pass without the gas laws on a second
  Simulation of the same bed (``--no-gas-peer`` skips it): their difference is the gas
  laws' cost; with ``--laws`` also each law alone in the pass (quasi-steady drag, pressure
  gradient, inviscid-unsteady with its history), a Simulation each; with ``--law-launches``
  each law as a launch of its own on the same bed (``GasForces.apply`` with that law alone,
  with all of the scene's, and with none: the active count), the launches interleaved call by
  call, which a shared machine's drift between Simulations does not reach;
- the first half-kick and drift (with a zero time step: the same work, the bed unmoved);
- the Voronoi volumes: every cell, and the subsets of the dense bed downstream (x > 40 d,
  ``--dense-from``) and of the dilute bed upstream of it (x < 10 d, ``--dilute-below``), in
  us a cell.

Without ``--checkpoint`` the bed is the scene's initial fill advanced ``--form-steps``
steps (not formed: for trying the tool on a small scene).

The parts that reorder the state (the sort) leave the bed as it was in every other
respect; the force passes advance the inviscid-unsteady history by one step each call.
Counts that set the costs are printed with them: list entries a row, candidates a particle
(the 27 cells' slots), touching pairs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.shock_bench import GAS_LAWS as LAWS  # noqa: E402


def _median_ms(fn, repeat: int) -> float:
    import taichi as ti

    out = []
    for _ in range(repeat):
        ti.sync()
        t0 = time.perf_counter()
        fn()
        ti.sync()
        out.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(out)


def _bed(scene, checkpoint, threads, form_steps: int, laws=None):
    """A Simulation of ``scene`` on the bed, warmed up; ``laws``: the gas laws left on (names
    of :data:`~taichi_shock.benchmarks.shock_bench.GAS_LAWS`; None: the scene's own)."""
    from taichi_shock.benchmarks.shock_bench import load_bed, warm_up, with_gas_laws
    from taichi_shock.running.simulation import Simulation

    if laws is not None:
        scene = with_gas_laws(scene, laws)
    sim = Simulation(scene, threads=threads, health=True)
    bed = load_bed(sim, checkpoint, form_steps)
    warm_up(sim, 20)
    sim.settle()
    return sim, bed


def _pass_ms(sim, repeat: int) -> float:
    """The force pass of ``sim`` (contacts and its gas laws), median ms."""
    d, nl = sim.dem, sim.dem.nlist
    d._rebuild()
    return _median_ms(lambda: d.forces.compute(sim.state.n, nl.n_active, nl.csr), repeat)


def _candidates(sim) -> float:
    """Mean slots a particle scans in its 27 cells (the rows' candidates)."""
    nl = sim.dem.nlist
    n = nl.n_active
    start = nl.cell_start.to_numpy()
    nc = [int(v) for v in nl.nc]
    counts = np.diff(start[: nc[0] * nc[1] * nc[2] + 1]).reshape(nc)
    around = np.zeros_like(counts)
    for ox in (-1, 0, 1):
        for oy in (-1, 0, 1):
            for oz in (-1, 0, 1):
                c = counts
                c = np.roll(c, -oy, axis=1) if nl.periodic[1] else _shift(c, oy, 1)
                c = np.roll(c, -oz, axis=2) if nl.periodic[2] else _shift(c, oz, 2)
                c = np.roll(c, -ox, axis=0) if nl.periodic[0] else _shift(c, ox, 0)
                around += c
    return float((counts * around).sum() / max(1, n))


def _shift(c, o, axis):
    """c moved by -o along a walled axis (cells beyond the wall count 0)."""
    if o == 0:
        return c
    out = np.zeros_like(c)
    src = [slice(None)] * 3
    dst = [slice(None)] * 3
    if o > 0:
        src[axis], dst[axis] = slice(o, None), slice(None, -o)
    else:
        src[axis], dst[axis] = slice(None, o), slice(-o, None)
    out[tuple(dst)] = c[tuple(src)]
    return out


def parts(scene, checkpoint=None, threads=None, repeat: int = 15, gas_peer: bool = True,
          dense_from: float = 40.0, dilute_below: float = 10.0, form_steps: int = 0,
          per_law: bool = False, law_launches: bool = False) -> dict:
    """The parts' medians (module docstring) as a dict."""
    sim, bed = _bed(scene, checkpoint, threads, form_steps)
    if law_launches:
        launches = _law_launch_ms(sim, scene, repeat)
    dem, nl, st = sim.dem, sim.dem.nlist, sim.state
    n = st.n
    dem._rebuild()
    res = {"scene": scene.name, "bed": bed, "particles": int(nl.n_active), "repeat": repeat,
           "threads": threads, "list_entries_per_row": nl.nnz / max(1, nl.n_active),
           "candidates_per_particle": _candidates(sim),
           "ms": {}}
    ms = res["ms"]
    ms["sort (plain kernels)"] = _median_ms(lambda: nl._sort(n), repeat)
    nact = nl.n_active
    ms["rows (plain kernels)"] = _median_ms(lambda: nl._build(n, nact, nl.nbr, nl.K), repeat)
    ms["finish (plain kernels)"] = _median_ms(
        lambda: nl._rows_and_finish(n, nl.nbr, nl.K, nl.csr, nl.csr_capacity, nl.chunk), repeat)
    ms["list build (as runs take it)"] = _median_ms(dem._rebuild, repeat)
    ms["force pass, contacts + gas laws"] = _pass_ms(sim, repeat)
    res["touching_pairs"] = int(dem.contact_count())
    ms["kick-drift (zero dt)"] = _median_ms(
        lambda: dem.integrator.kick_drift(n, 0.0, 0.0, 1), repeat)
    pos = st.read_slots("position").astype(np.float64)
    act = st.read_slots("active") == 1
    vor = sim.voronoi
    inside = act & vor._inside(pos)
    p_in = pos[inside]
    be = vor.backend
    us = {}
    for label, sub in (("all cells", None),
                       (f"dense, x > {dense_from:g} d",
                        np.flatnonzero(p_in[:, 0] > dense_from)),
                       (f"dilute, x < {dilute_below:g} d",
                        np.flatnonzero(p_in[:, 0] < dilute_below))):
        k = len(p_in) if sub is None else len(sub)
        if k == 0:
            raise ValueError(f"no cell in the Voronoi subset {label!r} of this bed (x from "
                             f"{p_in[:, 0].min():.1f} to {p_in[:, 0].max():.1f} d)")
        t = _median_ms(lambda sub=sub: be.volumes(p_in, vor.bounds, vor.periodic, subset=sub),
                       max(3, repeat // 5))
        us[label] = {"cells": int(k), "ms": t, "us_per_cell": 1e3 * t / k}
    res["voronoi"] = us
    # the list's lifetime on this bed: 100 steps of the run, builds counted
    sim.voronoi.refresh(st, full=True)  # the bed's phi_v as the subsets left it
    b0 = dem.rebuilds
    sim.run(100)
    res["rebuild_every_steps"] = 100 / max(1, dem.rebuilds - b0)
    if law_launches:
        res["law_launches_ms"] = launches
    del sim
    if gas_peer or per_law:
        sim2, _ = _bed(scene, checkpoint, threads, form_steps, laws=())
        ms["force pass, contacts alone"] = _pass_ms(sim2, repeat)
        del sim2
        ms["gas laws in the pass (difference)"] = (ms["force pass, contacts + gas laws"]
                                                   - ms["force pass, contacts alone"])
    if per_law:
        for law in LAWS:
            if not getattr(scene.forces, law):
                continue
            sim3, _ = _bed(scene, checkpoint, threads, form_steps, laws=(law,))
            t = _pass_ms(sim3, repeat)
            del sim3
            ms[f"{law} alone in the pass (difference)"] = t - ms["force pass, contacts alone"]
    return res


def _law_launch_ms(sim, scene, repeat: int) -> dict:
    """Median ms of ``GasForces.apply`` on ``sim``'s bed with each of the scene's gas laws
    alone, with all of them and with none, the launches interleaved call by call. Each call
    advances the inviscid-unsteady history by a step, as the force pass does."""
    import taichi as ti

    from taichi_shock.benchmarks.shock_bench import with_gas_laws
    from taichi_shock.physics.forces import GasForces

    on = [law for law in LAWS if getattr(scene.forces, law)]
    sets = {"all laws": on, **{f"{law} alone": [law] for law in on}, "no law": []}
    gas = {k: GasForces(sim.state, sim.params, with_gas_laws(scene, keep).forces)
           for k, keep in sets.items()}
    times = {k: [] for k in gas}
    for rnd in range(repeat + 1):
        for k, g in gas.items():
            t0 = time.perf_counter()
            g.apply()
            ti.sync()
            if rnd:  # the first round compiles
                times[k].append(1e3 * (time.perf_counter() - t0))
    return {f"gas launch, {k}": statistics.median(v) for k, v in times.items()}


def format_parts(r: dict) -> str:
    ms = {**r["ms"], **r.get("law_launches_ms", {})}
    w = max(len(k) for k in ms)
    L = [f"dem_parts {r['scene']}: bed {r['bed']}, {r['particles']} particles, threads "
         f"{r['threads'] or 'default'}, medians of {r['repeat']} calls",
         f"  {r['list_entries_per_row']:.2f} list entries a row, "
         f"{r['candidates_per_particle']:.1f} candidates a particle, "
         f"{r['touching_pairs']} touching pairs, a list build every "
         f"{r['rebuild_every_steps']:.1f} steps",
         f"  {'part':<{w}} {'ms':>8}"]
    for k, v in ms.items():
        L.append(f"  {k:<{w}} {v:8.2f}")
    L.append("  Voronoi                 cells        ms   us/cell")
    for k, v in r["voronoi"].items():
        L.append(f"  {k:<20} {v['cells']:>8d} {v['ms']:9.1f} {v['us_per_cell']:9.2f}")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", required=True, help="the run's scene.toml")
    ap.add_argument("--checkpoint", default=None, help="a checkpoint of a formed bed")
    ap.add_argument("--form-steps", type=int, default=0,
                    help="without --checkpoint: steps run from the initial fill first (0)")
    ap.add_argument("--dense-from", type=float, default=40.0,
                    help="the dense Voronoi subset: x above this (d; 40)")
    ap.add_argument("--dilute-below", type=float, default=10.0,
                    help="the dilute Voronoi subset: x below this (d; 10)")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default: all)")
    ap.add_argument("--repeat", type=int, default=15, help="calls per part (median)")
    ap.add_argument("--no-gas-peer", action="store_true",
                    help="skip the force pass without gas laws (a second Simulation)")
    ap.add_argument("--laws", action="store_true",
                    help="also each gas law alone in the pass (a Simulation each)")
    ap.add_argument("--law-launches", action="store_true",
                    help="also each gas law as a launch of its own, interleaved on the bed")
    ap.add_argument("--json", type=Path, default=None, help="write the result here too")
    a = ap.parse_args(argv)
    for flag, path in (("--scene", a.scene), ("--checkpoint", a.checkpoint)):
        if path is not None and not Path(path).is_file():
            ap.error(f"{flag}: no such file: {path}")
    if a.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {a.repeat}")
    from taichi_shock.running.scene import load_scene

    r = parts(load_scene(a.scene), a.checkpoint, a.threads, a.repeat, not a.no_gas_peer,
              a.dense_from, a.dilute_below, a.form_steps, a.laws, a.law_launches)
    print(format_parts(r))
    if a.json:
        a.json.write_text(json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
