"""Do the VM's two vCPUs share one physical core's execution units (SMT siblings)?

    python docs/experiments/s19_shared_core_probe.py [SECONDS] [ROUNDS] [WORK...]

Two independent processes, each one Taichi thread pinned to its own vCPU (0 and 1), run
the same work for SECONDS (default 3), first each alone (the other vCPU idle), then both at
once; ROUNDS (default 3) rounds. No data is shared and nothing synchronises, so a process
that runs slower beside the other one does so because of the hardware they share:

- ``fma``: CHAINS independent chains of multiply-adds (x -> x^2 / 2 + b) in registers
  (bound by the core's floating-point pipes: SMT siblings halve each other's rate,
  separate cores do not);
- ``chain``: one dependent chain (bound by the latency of an add: siblings hardly slow
  each other; the session 17 spinner was of this kind);
- ``demN``: run(100) of the bench workload with N particles (``dem10000`` fits the L3,
  ``dem1000000`` streams from memory).

WORK defaults to ``fma chain dem10000 dem100000``. Prints, per work, each round's rate
together over alone (per process; 1.0: no interference, ~0.5-0.6: one core shared).
"""

import json
import statistics
import subprocess
import sys
import time

CHAINS = 32
"""Independent chains of ``fma`` (LLVM packs them 4 to an AVX2 register: 8 registers, enough
to fill the core's two multiply-add pipes)."""


def child(work: str, cpu: int, seconds: float, start_at: float) -> None:
    from taichi_shock.backend import init_taichi

    init_taichi("cpu", "f64", cpus=[cpu])  # one thread, pinned
    import taichi as ti

    if work in ("fma", "chain"):
        acc = ti.field(ti.f64, 8)

        @ti.kernel
        def chains(k: ti.i32, width: ti.template()):
            ti.loop_config(serialize=True)
            for _ in range(1):
                b = acc[1]  # read at run time: the loops cannot be folded
                a = ti.Vector([0.1 + 0.001 * c for c in range(width)], ti.f64)
                for _i in range(k):
                    a = a * a * 0.5 + b
                acc[0] = a.sum()

        acc[1] = 0.3  # x -> x^2 / 2 + 0.3 stays in (0, 1)
        width = CHAINS if work == "fma" else 1
        k = 2_000_000

        def unit():
            chains(k, width)
            acc[0]  # sync
    else:
        from taichi_shock.bench import bench_engine, bench_workload

        eng = bench_engine(bench_workload(int(work[3:])))
        eng.compute_forces()

        def unit():
            eng.run(100)
    unit()  # compile
    unit()
    while time.time() < start_at:
        time.sleep(0.001)
    t0 = time.perf_counter()
    units = 0
    while time.perf_counter() - t0 < seconds:
        unit()
        units += 1
    print(json.dumps({"rate": units / (time.perf_counter() - t0)}))


def measure(work: str, cpus: list[int], seconds: float) -> list[float]:
    start_at = time.time() + (60.0 if work.startswith("dem1000000") else 12.0)
    procs = [subprocess.Popen([sys.executable, __file__, "--child", work, str(c),
                               str(seconds), repr(start_at)],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
             for c in cpus]
    return [json.loads(p.communicate()[0].strip().splitlines()[-1])["rate"] for p in procs]


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 3.0
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    works = sys.argv[3:] or ["fma", "chain", "dem10000", "dem100000"]
    for work in works:
        ratios = []
        for r in range(rounds):
            alone = [measure(work, [0], seconds)[0], measure(work, [1], seconds)[0]]
            both = measure(work, [0, 1], seconds)
            ratio = [b / a for a, b in zip(alone, both, strict=True)]
            ratios += ratio
            print(f"{work} round {r}: alone {alone[0]:.3g} / {alone[1]:.3g} units/s, "
                  f"together {both[0]:.3g} / {both[1]:.3g}: together / alone "
                  f"{ratio[0]:.3f} / {ratio[1]:.3f}", flush=True)
        print(f"{work}: median together / alone {statistics.median(ratios):.3f}", flush=True)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]))
    else:
        main()
