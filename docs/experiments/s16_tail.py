"""Session 16: where 1e4's tail in the interleaved flatness run comes from. Runs
``tools/dem_scaling.py --interleave P --json`` in this process and sorts its pieces (listed
in order with the size run before each, its list builds and its steal) by what came
before them and whether they built a list.

    # rounds, piece steps, sizes:
    python docs/experiments/s16_tail.py 3 100 10000 100000 1000000
"""
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
import dem_scaling  # noqa: E402

rounds, P = sys.argv[1], sys.argv[2]
sizes = sys.argv[3:]
out = io.StringIO()
with contextlib.redirect_stdout(out):
    dem_scaling.main(["--sizes", *sizes, "--repeat", rounds, "--interleave", P, "--json"])
r = json.loads(out.getvalue().strip().splitlines()[-1])
log = r["pieces"]
for row in r["rows"]:
    n = row["particles"]
    mine = [q for q in log if q["particles"] == n]
    t = np.array([q["ns_per_particle_step"] for q in mine])
    print(f"N {n}: total {row['ns_per_particle_step']:.2f} ns  median piece {np.median(t):.2f}"
          f"  pieces {len(t)}")
    for what, sel in (("after itself", lambda q, n=n: q["after"] == n),
                      ("after another size", lambda q, n=n: q["after"] not in (n, None)),
                      ("with a build", lambda q: q["rebuilds"] > 0),
                      ("without a build", lambda q: q["rebuilds"] == 0),
                      ("after itself, no build",
                       lambda q, n=n: q["after"] == n and q["rebuilds"] == 0),
                      ("after another, no build",
                       lambda q, n=n: q["after"] not in (n, None) and q["rebuilds"] == 0)):
        s = np.array([q["ns_per_particle_step"] for q in mine if sel(q)])
        if len(s):
            print(f"  {what:26s} n {len(s):4d}  mean {s.mean():6.2f}  median {np.median(s):6.2f}"
                  f"  max {s.max():6.2f}")
    worst = sorted(mine, key=lambda q: -q["ns_per_particle_step"])[:8]

    def steal(q):
        return "-" if q["steal_share"] is None else f"{100 * q['steal_share']:.0f} %"
    print("  slowest: " + ", ".join(
        f"{q['ns_per_particle_step']:.1f} (after {q['after']}, {q['rebuilds']} b, steal "
        f"{steal(q)})" for q in worst))
