"""Inviscid-unsteady (added-mass) force (paper eqs 15, 16, 20, A1; docs/model.md).

With S = the surface average of rho (u - v).n n_x, c = 1 - 2 psi, A = rho1 (u1 - v_x) and
B = rho0 (u0 - v_x), the shock moving over the particle changes S at the rate
dS/dt = 4 (A - B)(psi - 1/2)^2 dpsi/dt, and the force is the convolution

    f_iu(t) = (12 / rho_p) Int_0^inf K(zeta) g(t - zeta / lambda) dzeta,
    g = (A - B)(psi - 1/2)^2 dpsi/dt,   K(zeta) = exp(-zeta) cos(zeta),   lambda = a / R

(lambda in a0/d: 2 for a = a0). Only the change of S caused by the shock is a source; the
particle's own acceleration is not (as the paper). A - B < 0 behind the shock, so f_iu
decelerates. The force is along x.

Recursive form (one complex number J per particle, ``state.iu_history`` = (Re J, Im J)):
K = Re(exp((-1 + i) zeta)), so with J(t) = lambda Int_{-inf}^t exp((-1+i) lambda (t - xi)) g(xi) dxi
and f_iu = (12/rho_p) Re J, over one step of length dt

    J <- J E + G (1 - E) / (1 - i),   E = exp((-1 + i) lambda dt),

exact when g equals its step mean G. The step mean is taken from the EXACT integral of the
source over the step, G = (A - B) [(psi_new - 1/2)^3 - (psi_old - 1/2)^3] / (3 dt), with psi_old
the surface fraction stored at the previous step (``state.iu_psi``) and psi_new that at the
current position. So the shock's arrival or departure part-way through a step, and the clamp of
psi, are integrated exactly, the total source Int g dt = (A - B)/12 of a crossing is exact for
any dt, and the only error left is the position of the source inside each step: second order,
(lambda dt)^2 / 12 relative. A - B uses the velocity the step sees (the half-step velocity of
velocity Verlet, the one that moved the particle from psi_old to psi_new).

Impulse of a frozen particle (v = u0, any lambda): Int f_iu dt = (A - B) / (2 rho_p),
A - B = rho1 (u1 - u0).
"""

import cmath
import math

import numpy as np
import taichi as ti

from taichi_shock.physics.forces.gas import GasConstants, surface_fraction

PREFACTOR = 12.0
"""f_iu = (PREFACTOR / rho_p) Re J."""


def kernel_step_factors(rate: float, dt: float) -> tuple[float, float, float, float]:
    """(Re E, Im E, Re C, Im C) for E = exp((-1+i) rate dt) and C = (1 - E) / (1 - i).

    1 - E is formed without cancellation for small rate * dt (expm1 and 2 sin^2(x/2))."""
    x = rate * dt
    decay = math.exp(-x)
    er, ei = decay * math.cos(x), decay * math.sin(x)
    one_minus_er = -math.expm1(-x) * math.cos(x) + 2.0 * math.sin(0.5 * x) ** 2
    one_minus_ei = -ei
    # (a + i b)(1 + i)/2 = ((a - b) + i (a + b))/2
    cr = 0.5 * (one_minus_er - one_minus_ei)
    ci = 0.5 * (one_minus_er + one_minus_ei)
    return er, ei, cr, ci


def jump_state(gas: GasConstants, table=None) -> tuple[float, float]:
    """(u, rho) at x = 0+ that A = rho (u - v_x) takes: the frozen gas's (u1, rho1); in the
    coupled gas (``table``, a GasTable) the post-shock state of a frozen shock, or the
    inflow state at M_g0 = 1 (no jump: no source)."""
    if table is None:
        return gas.u1, gas.rho1
    if table.blend:
        return tuple(table.post)
    return gas.u0, gas.rho0


# ----------------------------------------------------------------------------- Taichi
@ti.func
def shock_source_increment(psi_old, psi_new):
    """Int (psi - 1/2)^2 dpsi from psi_old to psi_new (exact)."""
    a = psi_old - 0.5
    b = psi_new - 0.5
    return (b * b * b - a * a * a) / 3.0


@ti.func
def density_slip_jump(vx, u0, u1, rho0, rho1):
    """A - B = rho1 (u1 - v_x) - rho0 (u0 - v_x)."""
    return rho1 * (u1 - vx) - rho0 * (u0 - vx)


@ti.func
def advance_history(j, g, er, ei, cr, ci):
    """J E + g C for J = (re, im) a 2-vector, g real."""
    return ti.Vector([j[0] * er - j[1] * ei + g * cr, j[0] * ei + j[1] * er + g * ci])


@ti.func
def add_inviscid_unsteady(state: ti.template(), i, u0, u1, rho0, rho1, pref, inv_dt, er, ei,
                          cr, ci):
    """Advance particle ``i``'s history one step and add its f_iu to ``state.force`` (and
    ``f_iu``); shared by this module's kernel and the fused gas kernel."""
    psi_new = surface_fraction(state.position[i][0])
    dq = shock_source_increment(state.iu_psi[i], psi_new)
    g = density_slip_jump(state.velocity[i][0], u0, u1, rho0, rho1) * dq * inv_dt
    j = advance_history(state.iu_history[i], g, er, ei, cr, ci)
    state.iu_history[i] = j
    state.iu_psi[i] = psi_new
    fx = pref * j[0]
    state.force[i][0] += fx
    if ti.static(state.force_components):
        state.f_iu[i] = ti.Vector([fx, 0.0, 0.0])


@ti.data_oriented
class InviscidUnsteadyForce:
    """Advances each particle's history J over one step of ``dt`` and adds f_iu to ``force``
    (writes ``f_iu`` when the state keeps force components). Call once per step, after the
    positions of the step are final."""

    def __init__(self, gas: GasConstants, dt: float, table=None):
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        self.gas = gas
        self.dt = float(dt)
        self.factors = kernel_step_factors(gas.kernel_rate, self.dt)
        self.table = table  # a GasTable: the coupled gas; None: the paper's frozen gas

    def jump_state(self) -> tuple[float, float]:
        """:func:`jump_state` of this force's gas."""
        return jump_state(self.gas, self.table)

    def add_to(self, state) -> None:
        if state.n == 0:
            return
        g = self.gas
        er, ei, cr, ci = self.factors
        u1, rho1 = self.jump_state()
        self._add(state, state.n, g.u0, u1, g.rho0, rho1, PREFACTOR / g.rho_p,
                  1.0 / self.dt, er, ei, cr, ci)

    def prime(self, state, start: int = 0, stop: int | None = None) -> None:
        """Start the history of slots [start, stop) now: J = 0, stored psi = current psi.

        Needed for particles PLACED at x > -1/2 (an initial fill behind the shock);
        ``ParticleState.add`` leaves psi = 0, right for particles inserted upstream."""
        stop = state.n if stop is None else stop
        if stop > start:
            self._prime(state, start, stop)

    @ti.kernel
    def _prime(self, state: ti.template(), start: ti.i32, stop: ti.i32):
        for i in range(start, stop):
            state.iu_history[i] = ti.Vector([0.0, 0.0])
            state.iu_psi[i] = surface_fraction(state.position[i][0])

    @ti.kernel
    def _add(self, state: ti.template(), n: ti.i32, u0: float, u1: float, rho0: float,
             rho1: float, pref: float, inv_dt: float, er: float, ei: float, cr: float,
             ci: float):
        for i in range(n):
            if state.active[i] == 1:
                add_inviscid_unsteady(state, i, u0, u1, rho0, rho1, pref, inv_dt, er, ei, cr, ci)


# ----------------------------------------------------------------------------- NumPy twins
def shock_source_increment_np(psi_old, psi_new):
    a = np.asarray(psi_old, dtype=np.float64) - 0.5
    b = np.asarray(psi_new, dtype=np.float64) - 0.5
    return (b**3 - a**3) / 3.0


def density_slip_jump_np(vx, u0, u1, rho0, rho1):
    return rho1 * (u1 - np.asarray(vx, dtype=np.float64)) - rho0 * (u0 - np.asarray(vx))


def advance_history_np(j: complex, g: float, rate: float, dt: float) -> complex:
    """J E + g (1 - E)/(1 - i) with complex arithmetic (the reference of the 2-vector form)."""
    e = cmath.exp(complex(-1.0, 1.0) * rate * dt)
    return j * e + g * (1.0 - e) / complex(1.0, -1.0)


def inviscid_unsteady_impulse(gas: GasConstants) -> float:
    """Closed-form impulse on a particle frozen at v = u0: rho1 (u1 - u0) / (2 rho_p)."""
    return gas.rho1 * (gas.u1 - gas.u0) / (2.0 * gas.rho_p)


def convolution_quadrature(t: float, source, rate: float, rho_p: float, t_start: float,
                           breakpoints=(), epsabs: float = 1e-14) -> float:
    """f_iu(t) = (12/rho_p) lambda Int_{t_start}^t K(lambda (t - xi)) g(xi) dxi by scipy quad.

    ``source(xi)`` is g, zero before ``t_start``; ``breakpoints`` are where g has kinks or
    jumps (the shock reaching the particle's front and leaving its back)."""
    from scipy.integrate import quad

    if t <= t_start:
        return 0.0
    pts = sorted(p for p in breakpoints if t_start < p < t)
    edges = [t_start, *pts, t]
    total = 0.0
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        if hi - lo <= 1e-13 * max(1.0, abs(hi)):
            continue  # a rounding-size sliver: its contribution is below rounding too
        val, _ = quad(lambda xi: math.exp(-rate * (t - xi)) * math.cos(rate * (t - xi))
                      * source(xi), lo, hi, epsabs=epsabs, epsrel=1e-12, limit=200)
        total += val
    return PREFACTOR / rho_p * rate * total


__all__ = ["InviscidUnsteadyForce", "jump_state", "advance_history", "advance_history_np",
           "convolution_quadrature", "density_slip_jump", "density_slip_jump_np",
           "inviscid_unsteady_impulse", "kernel_step_factors", "shock_source_increment",
           "shock_source_increment_np", "PREFACTOR"]
