"""A 1D two-fluid particle phase in a given gas profile: the coupled gas's reference model."""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from taichi_shock.physics.coupled_gas.fluxes import ParticleFluxes
from taichi_shock.physics.coupled_gas.steady import GasProfile


# ----------------------------------------------------------------------------- toy particles
def relaxing_particle_fluxes(profile: GasProfile, tau: float, pressure_force: bool = True,
                             x0: float | None = None, max_step: float = 1.0) -> ParticleFluxes:
    """A 1D two-fluid particle phase in the gas ``profile`` (reference and test model):

        u_p du_p/dx = (u - u_p)/tau - (1/rho_p) dp/dx,     phi u_p = phi0 u0,

    from u_p = u0 at ``x0`` (default: the first slab centre), no fluctuations; the frozen
    shock's pressure impulse u_p -> sqrt(u_p^2 - 2 (p1 - p0)/rho_p) is applied at shock_x.
    ``tau`` = inf switches the drag off."""
    inf = profile.inflow
    x = profile.x
    start = x[0] if x0 is None else x0
    drag = 0.0 if not np.isfinite(tau) else 1.0 / tau
    xu, yu = profile._nodes("u")
    xp, yp = profile._nodes("p")
    slope = np.diff(yp) / np.diff(xp)
    u_up = inf.u0

    def rhs(xq, y):
        up = y[0]
        if profile.shock_x is not None and xq < profile.shock_x:
            ug, dp = u_up, 0.0
        else:
            ug = np.interp(xq, xu, yu, left=u_up if profile.shock_x is None else yu[0])
            j = np.searchsorted(xp, xq, side="right") - 1
            dp = slope[j] if (pressure_force and 0 <= j < len(slope)) else 0.0
        return [(drag * (ug - up) - dp / inf.rho_p) / up]

    up_x = np.empty_like(x)
    pieces = [(start, x[-1])]
    if profile.shock_x is not None and start < profile.shock_x < x[-1]:
        pieces = [(start, profile.shock_x), (profile.shock_x, x[-1])]
    u_cur = inf.u0
    for i, (a, b) in enumerate(pieces):
        if i == 1 and pressure_force:
            u_cur = math.sqrt(u_cur**2 - 2.0 * profile.jump()[0] / inf.rho_p)
        sel = (x >= a) & (x <= b) if i == len(pieces) - 1 else (x >= a) & (x < b)
        sol = solve_ivp(rhs, (a, b), [u_cur], method="RK45", rtol=1e-8, atol=1e-11,
                        max_step=max_step, dense_output=True)
        if not sol.success:
            raise RuntimeError(sol.message)
        up_x[sel] = sol.sol(x[sel])[0]
        u_cur = float(sol.sol(b)[0])
    return ParticleFluxes.from_mean_profile(inf, x, up_x)
