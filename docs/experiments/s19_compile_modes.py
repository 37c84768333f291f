"""Taichi's compile modes (TAICHI_SHOCK_COMPILE=full / fast): compile time and run time of
the bench workload, and whether the two give the same bits.

    python docs/experiments/s19_compile_modes.py [N] [STEPS] [ROUNDS]

Each round runs one child process per mode (the order alternating from round to round),
each with an empty Taichi kernel cache (a fresh HOME), so its first call compiles every
kernel it meets: the engine's first run(20) (bench.WARMUP_STEPS) is that compilation
plus 20 steps, then run(STEPS) is timed. Prints both per round, the medians, and a hash
of the final positions and velocities in particle order (the same in both modes: the same
bits). Defaults: N = 100000, STEPS = 600, ROUNDS = 3.
"""

import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

MODES = ("full", "fast")


def child(n: int, steps: int) -> None:
    import numpy as np

    from taichi_shock.backend import init_taichi
    from taichi_shock.bench import WARMUP_STEPS, bench_engine, bench_workload

    init_taichi("cpu", "f64")  # TAICHI_SHOCK_COMPILE from the parent
    eng = bench_engine(bench_workload(n))
    t0 = time.perf_counter()
    eng.compute_forces()
    eng.run(WARMUP_STEPS)
    t1 = time.perf_counter()
    eng.run(steps)
    t2 = time.perf_counter()
    st = eng.state
    order = np.argsort(st.pid.to_numpy()[: st.n])
    h = hashlib.sha1()
    for f in (st.position, st.velocity):
        h.update(np.ascontiguousarray(f.to_numpy()[: st.n][order]).tobytes())
    print(json.dumps({"first_s": t1 - t0, "run_s": t2 - t1,
                      "ns_per_particle_step": (t2 - t1) / (n * steps) * 1e9,
                      "hash": h.hexdigest()[:16]}))


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 600
    rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    res = {m: [] for m in MODES}
    for r in range(rounds):
        for mode in (MODES if r % 2 == 0 else MODES[::-1]):
            with tempfile.TemporaryDirectory() as home:
                env = dict(os.environ, HOME=home, TAICHI_SHOCK_COMPILE=mode)
                out = subprocess.run([sys.executable, __file__, "--child", str(n), str(steps)],
                                     env=env, capture_output=True, text=True, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            res[mode].append(row)
            print(f"round {r} {mode}: first run({20}) {row['first_s']:.1f} s, run({steps}) "
                  f"{row['run_s']:.3f} s = {row['ns_per_particle_step']:.2f} ns per "
                  f"particle-step, hash {row['hash']}", flush=True)
    for mode in MODES:
        first = statistics.median(x["first_s"] for x in res[mode])
        ns = statistics.median(x["ns_per_particle_step"] for x in res[mode])
        print(f"{mode}: median first run {first:.1f} s, {ns:.2f} ns per particle-step")
    ratio = statistics.median(f["ns_per_particle_step"] / g["ns_per_particle_step"]
                              for f, g in zip(res["fast"], res["full"], strict=True))
    same = {x["hash"] for m in MODES for x in res[m]}
    print(f"fast / full run time, median of the rounds' ratios: {ratio:.3f}; "
          f"same bits in every run: {len(same) == 1}")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(int(sys.argv[2]), int(sys.argv[3]))
    else:
        main()
