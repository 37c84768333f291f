#!/usr/bin/env python3
"""The `taichi-shock collide` collision in LIGGGHTS 3.8 (tools/liggghts_collide.in).

Same start (taichi_shock.benchmarks.collide.initial_pair), same dt, same definitions: e_eff from the
velocities after separation, contact time = steps ending with an overlap x dt, largest
overlap at the end of a step. LIGGGHTS' screen output is lost on abort: the log is parsed.

    python tools/liggghts_collide.py --e 0.7 --speed 1 [--dt 5e-10] [--json]
    python tools/liggghts_collide.py --table [--out tests/data/liggghts_collide.json]
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_shock.benchmarks.bench import DIAMETER_M  # noqa: E402
from taichi_shock.benchmarks.collide import DEFAULT_DT_S, hertz_time, initial_pair  # noqa: E402

TEMPLATE = Path(__file__).resolve().parent / "liggghts_collide.in"
TABLE_E = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
TABLE_V = (1.0, 10.0)


def liggghts_collide(restitution: float, speed_m_s: float, dt_s: float = DEFAULT_DT_S,
                     binary: str | None = None) -> dict:
    binary = binary or shutil.which(os.environ.get("LIGGGHTS", "liggghts"))
    if binary is None:
        raise RuntimeError("no LIGGGHTS binary on PATH")
    x, v = initial_pair(speed_m_s, dt_s)
    steps = int(2.5 * hertz_time(speed_m_s) / dt_s) + 20
    subs = {"REST": repr(restitution), "DT": repr(dt_s), "X1": repr(float(x[0, 0] * DIAMETER_M)),
            "X2": repr(float(x[1, 0] * DIAMETER_M)), "V1": repr(float(v[0, 0])),
            "V2": repr(float(v[1, 0])),
            "STEPS": str(steps)}
    text = TEMPLATE.read_text()
    for k, val in subs.items():
        text = text.replace("${" + k + "}", val)
    with tempfile.TemporaryDirectory(prefix="liggghts_collide_") as tmp:
        Path(tmp, "in.collide").write_text(text)
        p = subprocess.run([binary, "-in", "in.collide", "-log", "log.collide", "-screen",
                            "none"], cwd=tmp, capture_output=True, text=True)
        log = Path(tmp, "log.collide")
        lines = log.read_text(errors="replace").splitlines() if log.exists() else []
    rows = []
    table = False
    for line in lines:
        parts = line.split()
        if parts[:1] == ["Step"]:
            table = True
            continue
        if table:
            if line.startswith("Loop time"):
                break
            try:
                rows.append([float(t) for t in parts])
            except ValueError:
                continue
    if p.returncode != 0 or not rows:
        raise RuntimeError(f"LIGGGHTS failed (rc {p.returncode}):\n" + "\n".join(lines[-30:]))
    overlaps = [1.0 - r[1] / DIAMETER_M for r in rows[1:]]
    in_contact = sum(1 for o in overlaps if o > 0.0)
    if overlaps[-1] > 0.0 or in_contact == 0:
        raise RuntimeError("the LIGGGHTS collision did not complete; raise STEPS")
    v1, v2 = rows[-1][2], rows[-1][3]
    return {"restitution": restitution, "speed_m_s": speed_m_s, "dt_s": dt_s,
            "e_eff": -(v1 - v2) / (v[0, 0] - v[1, 0]),
            "contact_time_s": in_contact * dt_s, "contact_steps": in_contact,
            "max_overlap_d": max(overlaps)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--e", type=float)
    ap.add_argument("--speed", type=float)
    ap.add_argument("--dt", type=float, default=DEFAULT_DT_S)
    ap.add_argument("--table", action="store_true", help="all e in 0.4..1.0 at 1 and 10 m/s")
    ap.add_argument("--out", help="write the table (with the input used) as JSON here")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.table:
        rows = [liggghts_collide(e, s, args.dt) for s in TABLE_V for e in TABLE_E]
        out = {"source": "LIGGGHTS 3.8 (Debian liggghts), tools/liggghts_collide.py --table",
               "input_template": TEMPLATE.read_text(), "rows": rows}
        if args.out:
            Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
        for r in rows:
            print(f"e {r['restitution']:.1f}  V {r['speed_m_s']:>4g} m/s  e_eff "
                  f"{r['e_eff']:.6f}  t_c {r['contact_time_s']:.4e} s  "
                  f"max overlap {r['max_overlap_d']:.4e} d")
        return 0
    if args.e is None or args.speed is None:
        ap.error("need --e and --speed, or --table")
    r = liggghts_collide(args.e, args.speed, args.dt)
    print(json.dumps(r) if args.json else
          f"e_eff {r['e_eff']:.6f}  contact_time_s {r['contact_time_s']:.4e}  "
          f"max_overlap_d {r['max_overlap_d']:.4e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
