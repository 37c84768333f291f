#!/usr/bin/env python3
"""Sanity check of signs and scalings (physics-notes section 7), no DEM.

One representative particle behind the shock: it leaves the shock with the inviscid
impulse (pressure gradient + inviscid unsteady, closed forms of physics-notes section 3 for
a particle crossing at u0), then relaxes under quasi-steady drag with phi from continuity
(phi v = phi0 u0) and Wen-Yu (1 - phi)^-3.7. Prints the distance behind the shock at which
the slip v - u1 has fallen to 5 % and 1 % of its value after the inviscid phase.

    python tools/representative_particle.py [--json]

The paper reports relaxation lengths of about 50 d (case 1), 200 d (case 2), 400 d (case 3).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.integrate import solve_ivp

from taichi_shock.physics.shock import MultiphaseShock

CASES = {1: (0.10, 1.0), 2: (0.05, 1.0), 3: (0.10, 0.0)}
PHI_MAX = 0.63  # random close packing caps continuity's phi


def relaxation(phi0: float, delta: float, rho_p: float = 100.0,
               nu_si: float = 5e-6, d: float = 1e-4, a0: float = 343.11,
               x_max: float = 1500.0) -> dict:
    s = MultiphaseShock.solve(phi0, delta, rho_p)
    g = s.gas_states()
    nu = nu_si / (d * a0)
    dv = -(g.p1 - g.p0) / (rho_p * g.u0) + g.rho1 * (g.u1 - g.u0) / (2 * rho_p)
    v_start = g.u0 + dv

    def rhs(_x, y):
        v = y[0]
        phi = min(phi0 * g.u0 / v, PHI_MAX)
        re = abs(g.u1 - v) / nu
        corr = (1 - phi) ** -3.7
        big_phi = (1 + 0.15 * re**0.687) * corr if re < 1000 else 0.01833 * re * corr
        f = 18.0 * nu * g.rho1 / rho_p * (g.u1 - v) * big_phi  # eq 18 with psi = 1
        return [f / v]  # dv/dx = (dv/dt) / v

    x = np.linspace(0.0, x_max, 30001)
    sol = solve_ivp(rhs, (0.0, x_max), [v_start], t_eval=x, rtol=1e-9, max_step=0.5)
    r = (sol.y[0] - g.u1) / (v_start - g.u1)
    out = {"phi0": phi0, "delta": delta, "u1": g.u1, "v_after_inviscid": v_start}
    for frac in (0.05, 0.01):
        below = np.nonzero(r < frac)[0]
        out[f"x_{int(frac * 100)}pct_d"] = float(x[below[0]]) if len(below) else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = {c: relaxation(*CASES[c]) for c in CASES}
    if args.json:
        print(json.dumps(res))
        return
    print("case  v after inviscid   u1      x(5 % slip)  x(1 % slip)   [d]")
    for c, r in res.items():
        print(f"{c:>4}  {r['v_after_inviscid']:>16.4f}  {r['u1']:.4f}  {r['x_5pct_d']:>11.1f}"
              f"  {r['x_1pct_d']:>11.1f}")


if __name__ == "__main__":
    main()
