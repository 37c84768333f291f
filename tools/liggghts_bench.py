#!/usr/bin/env python3
"""Run the `taichi-shock bench` workload in taichi_shock and in LIGGGHTS 3.8, in one run.

Same positions, velocities, dt, steps, skin (LIGGGHTS reads the arrays from a data file
written here). LIGGGHTS runs ``--warmup`` steps then ``--steps`` timed steps; its "Loop time"
of the second run is used. taichi_shock's timed loop likewise follows ``--warmup`` steps
(which also absorb the JIT compilation). Prints one table and the throughput ratios.

    python tools/liggghts_bench.py [--particles 50000] [--steps 1000] [--ranks 1 2]
                                   [--repeat R] [--json]

``--repeat R`` runs every code R times, in rounds: each round runs each code once, the order
rotated from round to round, so that a slow spell of this shared VM falls on all codes alike.
Each row then gives the median of its rounds' throughputs (and the best), and each ratio is
the median over the rounds of taichi_shock's throughput over the peer's in the same round.
For each rank count the ratio to its fastest LIGGGHTS setting (the highest median) is
printed last (``ratio_over_fastest_setting`` in ``--json``).
"""

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.bench import (  # noqa: E402
    DENSITY,
    DIAMETER_M,
    POISSON,
    YOUNGS_PA,
    bench_workload,
    run_bench,
)

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "liggghts_bench.in"


def write_data(path: Path, w) -> None:
    d = DIAMETER_M
    L = w.box_d * d
    x = w.positions_d * d
    v = w.velocities_m_s
    n = len(x)
    with open(path, "w") as f:
        f.write("taichi_shock bench workload\n\n")
        f.write(f"{n} atoms\n1 atom types\n\n")
        f.write(f"0 {L!r} xlo xhi\n0 {L!r} ylo yhi\n0 {L!r} zlo zhi\n\nAtoms\n\n")
        ids = np.arange(1, n + 1)
        np.savetxt(f, np.column_stack([ids, np.ones(n), np.full(n, d), np.full(n, DENSITY), x]),
                   fmt=["%d", "%d", "%.17g", "%.17g", "%.17g", "%.17g", "%.17g"])
        f.write("\nVelocities\n\n")
        np.savetxt(f, np.column_stack([ids, v, np.zeros((n, 3))]),
                   fmt=["%d"] + ["%.17g"] * 6)


def liggghts_input(w, steps: int, warmup: int, newton: str, tangential: str) -> str:
    text = TEMPLATE.read_text()
    subs = {
        "NEWTON": newton,
        "TANGENTIAL": tangential,
        "SKIN": repr(w.skin_d * DIAMETER_M),
        "YOUNG": repr(YOUNGS_PA),
        "POISSON": repr(POISSON),
        "REST": repr(w.restitution),
        "DT": repr(w.dt_s),
        "WARMUP": str(warmup),
        "STEPS": str(steps),
    }
    for k, v in subs.items():
        text = text.replace("${" + k + "}", v)
    return text


LOOP_RE = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps")


def run_liggghts(workdir: Path, ranks: int, w, steps: int, warmup: int, newton: str,
                 tangential: str, binary: str, input_text: str | None = None) -> dict:
    """One LIGGGHTS run of ``w`` (its data file written already); ``input_text``: the input
    script (default: the bench template filled in for ``w``)."""
    tag = f"{ranks}.{newton}.{tangential}"
    inp = workdir / f"in.bench.{tag}"
    log = workdir / f"log.bench.{tag}"
    if input_text is None:
        input_text = liggghts_input(w, steps, warmup, newton, tangential)
    inp.write_text(input_text)
    cmd = [binary, "-in", inp.name, "-log", log.name, "-echo", "none", "-screen", "none"]
    if ranks > 1 or shutil.which("mpirun"):
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", str(ranks),
               "--bind-to", "none"] + cmd
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, env=env)
    text = log.read_text(errors="replace") if log.exists() else ""
    loops = LOOP_RE.findall(text)
    if p.returncode != 0 or len(loops) < 2:
        raise RuntimeError(f"LIGGGHTS failed (rc {p.returncode}); log tail:\n{text[-2000:]}\n"
                           f"{p.stderr[-2000:]}")
    t, procs, k = float(loops[-1][0]), int(loops[-1][1]), int(loops[-1][2])
    builds = re.findall(r"Neighbor list builds = (\d+)", text)
    dangerous = re.findall(r"Dangerous builds = (\d+)", text)
    n = len(w.positions_d)
    return {"code": f"LIGGGHTS {ranks} rank{'s' if ranks > 1 else ''} "
                    f"(newton {newton}, tangential {tangential})",
            "ranks": procs, "wall_s": t, "particle_steps_per_s": n * k / t,
            "rebuilds": int(builds[-1]) if builds else None,
            "dangerous_builds": int(dangerous[-1]) if dangerous else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=50_000)
    ap.add_argument("--phi", type=float, default=0.30)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--newton", nargs="+", default=["off"], choices=("on", "off"),
                    help="LIGGGHTS newton setting(s) to run (off: the granular default)")
    ap.add_argument("--tangential", nargs="+", default=["off"], choices=("off", "history"),
                    help="LIGGGHTS tangential model(s) to run (friction 0 either way)")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--precision", default="f64")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--taichi-threads", type=int, nargs="+", default=[2],
                    help="CPU thread counts for taichi_shock rows (the first one gives the "
                         "ratios)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds of every code, the order rotated (medians; default 1)")
    ap.add_argument("--keep", help="keep the LIGGGHTS files in this folder")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        print(f"liggghts_bench: --repeat must be >= 1, got {args.repeat}", file=sys.stderr)
        return 2
    binary = shutil.which(os.environ.get("LIGGGHTS", "liggghts"))
    if binary is None:
        print("liggghts_bench: no LIGGGHTS binary on PATH", file=sys.stderr)
        return 1
    w = bench_workload(args.particles, args.phi, seed=args.seed)
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="liggghts_bench_"))
    tmp.mkdir(parents=True, exist_ok=True)
    write_data(tmp / "bench.data", w)
    jobs = [("taichi", th) for th in args.taichi_threads]
    jobs += [("liggghts", (r, newton, tang)) for r in args.ranks for newton in args.newton
             for tang in args.tangential]
    runs = {job: [] for job in jobs}  # every round's result, in the order of the rounds
    first = jobs[0]  # taichi_shock on the first thread count: the ratios' numerator
    try:
        for k in range(args.repeat):
            live = [job for job in jobs if job in runs]
            order = live[k % len(live):] + live[:k % len(live)]
            for job in order:
                kind, cfg = job
                if kind == "taichi":
                    r = run_bench(steps=args.steps, warmup=args.warmup, arch=args.arch,
                                  precision=args.precision, workload=w, threads=cfg)
                    r["code"] = f"taichi_shock {r['arch']} {r['precision']} {cfg} thread(s)"
                    runs[job].append(r)
                    continue
                try:
                    runs[job].append(run_liggghts(tmp, cfg[0], w, args.steps, args.warmup,
                                                  cfg[1], cfg[2], binary))
                except RuntimeError as exc:  # e.g. shear history with newton on: drop it
                    err = [ln for ln in str(exc).splitlines() if "ERROR" in ln]
                    print(f"skipped LIGGGHTS {cfg[0]} ranks newton {cfg[1]} tangential "
                          f"{cfg[2]}: {err[0] if err else exc}", file=sys.stderr)
                    del runs[job]
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    rows, ratios = [], {}
    for job, rs in runs.items():
        rate = [r["particle_steps_per_s"] for r in rs]
        row = {"code": rs[0]["code"], "wall_s": float(np.median([r["wall_s"] for r in rs])),
               "particle_steps_per_s": float(np.median(rate)),
               "best_particle_steps_per_s": max(rate), "rounds": len(rs),
               "per_round_particle_steps_per_s": rate, "rebuilds": rs[0]["rebuilds"]}
        if job[0] == "liggghts":
            row.update(ranks=rs[0]["ranks"], dangerous_builds=rs[0]["dangerous_builds"])
            ratios[row["code"]] = float(np.median([
                a["particle_steps_per_s"] / b["particle_steps_per_s"]
                for a, b in zip(runs[first], rs, strict=True)]))
        rows.append(row)
    # for each rank count, the LIGGGHTS setting with the highest median throughput (the
    # median of its own rounds' ratios: a per-round maximum over settings would pit one
    # taichi_shock sample against the best of several noisy ones)
    fastest = {}
    for nr in args.ranks:
        peers = [row for row in rows if row.get("ranks") == nr]
        if peers:
            top = max(peers, key=lambda row: row["particle_steps_per_s"])
            fastest[nr] = {"code": top["code"], "ratio": ratios[top["code"]]}
    ours = runs[first][0]
    out = {"particles": len(w.positions_d), "steps": args.steps, "rounds": args.repeat,
           "taichi_shock": ours, "rows": rows, "ratio_taichi_over": ratios,
           "ratio_over_fastest_setting": fastest}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"workload: {out['particles']} particles, phi {args.phi}, {args.steps} steps, "
          f"dt {w.dt_s:g} s, skin {w.skin_d} d, e {w.restitution}"
          + (f"; medians of {args.repeat} rounds" if args.repeat > 1 else ""))
    print(f"{'code':<50} {'wall_s':>9} {'particle-steps/s':>17} {'best':>11} {'rebuilds':>9}")
    for row in rows:
        print(f"{row['code']:<50} {row['wall_s']:>9.3f} {row['particle_steps_per_s']:>17.4g} "
              f"{row['best_particle_steps_per_s']:>11.4g} {str(row['rebuilds']):>9}")
    for k, v in ratios.items():
        print(f"taichi_shock / {k}: {v:.2f}"
              + (" (median of the rounds' ratios)" if args.repeat > 1 else ""))
    for nr, top in fastest.items():
        print(f"taichi_shock / the fastest LIGGGHTS setting on {nr} rank(s), "
              f"{top['code']}: {top['ratio']:.2f}")
    print(f"contacts per particle (taichi_shock, end): {ours['contacts_per_particle']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
