"""Quasi-steady drag (paper eqs 11-13, 18; docs/model.md).

    Re   = |w| / nu_g                                     (d = 1)
    Phi  = (1 + 0.15 Re^0.687) (1 - phi)^-3.7   Re < 1000  (Rowe)
         = 0.01833 Re (1 - phi)^-3.7            Re >= 1000
    f_qs = (3/4)(1/rho_p) m |w| (24/Re) Phi = 18 (nu_g / rho_p) m Phi

The second form is the same expression with |w| (24/Re) = 24 nu_g cancelled, so there is no
division by |w| and the force goes smoothly to zero with the slip. In the Stokes limit
(Re -> 0, Phi -> (1 - phi)^-3.7) it is Stokes drag 3 pi mu d (u - v) / m_p times the Wen-Yu
factor. Phi jumps at Re = 1000 from 18.262 to 18.330, by +0.0680 (+0.37 %,
:data:`RE_SWITCH_JUMP`).

phi is the particle's own Voronoi volume fraction ``state.phi_v``. ``phi_v <= 0`` means "not
computed yet" (a particle inserted since the last Voronoi refresh); what it is replaced by is
the ``unset_phi_v`` mode, see :func:`effective_volume_fraction`. Every phi is capped at
:data:`PHI_CAP` so the Wen-Yu factor stays finite for overlapping soft spheres.
"""

import numpy as np
import taichi as ti

from taichi_shock.physics.forces.gas import (
    GasConstants,
    coupled_gas_state,
    momentum_slip,
    momentum_slip_np,
    surface_fraction,
    surface_slip,
    surface_slip_np,
)
from taichi_shock.physics.forces.rowe_power import rowe_power

RE_SWITCH = 1000.0
"""Reynolds number where Rowe's correction switches to the linear (Newton) branch."""
WEN_YU_EXPONENT = -3.7
PHI_CAP = 0.8
"""Largest volume fraction fed to the Wen-Yu factor ((1 - 0.8)^-3.7 = 387). Above the densest
Voronoi cell of hard spheres (phi_v <= 0.755, the dodecahedral cell), so it binds only for
overlapping soft spheres, and it keeps the explicit drag stable (dt / tau_p < 0.5 at the
engine dt, docs/model.md)."""

RE_SWITCH_JUMP = 0.01833 * RE_SWITCH - (1.0 + 0.15 * RE_SWITCH**0.687)
"""Phi(1000+) - Phi(1000-) at phi = 0: 18.330 - 18.262 = +0.0680 (relative +0.37 %)."""

UNSET_PHI_MODES = ("continuity", "phi0", "isolated")
"""How a particle with ``phi_v <= 0`` (Voronoi not computed yet) is treated:

- ``continuity``: the local mean from particle continuity, phi0 u0 / max(v_x, u1): phi0 for a
  particle still moving at u0 upstream, at most phie = phi0 u0 / u1 downstream (default);
- ``phi0``: the pre-shock value;
- ``isolated``: phi = 0, an isolated particle (the single-particle problem).
"""


# ----------------------------------------------------------------------------- Taichi
@ti.func
def rowe_factor(re):
    """Finite-Re correction (Rowe): 1 + 0.15 Re^0.687 below Re = 1000, 0.01833 Re above."""
    f = 0.01833 * re
    if re < RE_SWITCH:
        # re^0.687 from tables, a few ulp from pow; f64, so cast to the state's precision
        f = 1.0 + 0.15 * ti.cast(rowe_power(re), float)
    return f


@ti.func
def wen_yu_factor(phi):
    """Volume-fraction correction (Wen & Yu): (1 - phi)^-3.7."""
    return ti.pow(1.0 - phi, WEN_YU_EXPONENT)


@ti.func
def drag_correction(re, phi):
    """Phi(Re, phi) of eq (12)."""
    return rowe_factor(re) * wen_yu_factor(phi)


@ti.func
def effective_volume_fraction(phi_v, vx, phi0, u0, u1, mode: ti.template()):
    """phi_v when computed (> 0), else the ``unset_phi_v`` mode's value; capped at PHI_CAP."""
    phi = phi_v
    if phi_v <= 0.0:
        if ti.static(mode == 0):  # continuity
            phi = phi0 * u0 / ti.max(vx, u1)
        elif ti.static(mode == 1):  # phi0
            phi = phi0
        else:  # isolated
            phi = 0.0
    return ti.min(phi, PHI_CAP)


@ti.func
def quasi_steady_force_wy(v, psi, wen_yu, u0, u1, rho0, rho1, rho_p, nu_g):
    """f_qs for velocity ``v``, surface fraction ``psi`` and Wen-Yu factor ``wen_yu``."""
    w = surface_slip(v, psi, u0, u1)
    m = momentum_slip(v, psi, u0, u1, rho0, rho1)
    re = w.norm() / nu_g
    return (18.0 * nu_g / rho_p * (rowe_factor(re) * wen_yu)) * m


@ti.func
def quasi_steady_force(v, psi, phi, u0, u1, rho0, rho1, rho_p, nu_g):
    """f_qs (3-vector, engine units) for velocity ``v``, surface fraction ``psi``, phi."""
    return quasi_steady_force_wy(v, psi, wen_yu_factor(phi), u0, u1, rho0, rho1, rho_p, nu_g)


@ti.func
def cached_wen_yu_factor(state: ti.template(), i, phi):
    """(1 - phi)^-3.7 for particle ``i`` from its cache unless its phi changed (a Voronoi
    refresh, or an unset phi_v following v_x): one pow instead of two on most steps, the
    same value; the cache is updated when it did."""
    cache = state.wen_yu_cache[i]
    wy = cache[1]
    if cache[0] != phi:
        wy = wen_yu_factor(phi)
        state.wen_yu_cache[i] = ti.Vector([phi, wy])
    return wy


@ti.func
def add_quasi_steady(state: ti.template(), i, u0, u1, rho0, rho1, rho_p, nu_g, phi0,
                     mode: ti.template()):
    """Particle ``i``'s f_qs added to ``state.force`` (and written to ``f_qs``); the one
    per-particle body of both this module's kernel and the fused gas kernel."""
    v = state.velocity[i]
    psi = surface_fraction(state.position[i][0])
    phi = effective_volume_fraction(state.phi_v[i], v[0], phi0, u0, u1, mode)
    wy = cached_wen_yu_factor(state, i, phi)
    f = quasi_steady_force_wy(v, psi, wy, u0, u1, rho0, rho1, rho_p, nu_g)
    state.force[i] += f
    if ti.static(state.force_components):
        state.f_qs[i] = f


@ti.func
def add_quasi_steady_coupled(state: ti.template(), i, table: ti.template(), u0, u1, rho0,
                             rho_p, nu_g, phi0, mode: ti.template(), blend, post_u, post_rho):
    """As :func:`add_quasi_steady` in the coupled gas (:class:`~.gas.GasTable`): the local
    u(x_i), rho(x_i) replace (u1, rho1) on the particle's downstream side, and the psi blend
    with the inflow (u0, rho0) acts only across a frozen shock (``blend``); ``u1`` (the
    equilibrium velocity) only caps an unset phi_v."""
    v = state.velocity[i]
    psi, ud, rd, _ = coupled_gas_state(table, state.position[i][0], blend, post_u, post_rho)
    phi = effective_volume_fraction(state.phi_v[i], v[0], phi0, u0, u1, mode)
    wy = cached_wen_yu_factor(state, i, phi)
    f = quasi_steady_force_wy(v, psi, wy, u0, ud, rho0, rd, rho_p, nu_g)
    state.force[i] += f
    if ti.static(state.force_components):
        state.f_qs[i] = f


@ti.data_oriented
class QuasiSteadyDrag:
    """Maps :func:`quasi_steady_force` over a ParticleState (adds to ``force``, writes
    ``f_qs`` when the state keeps force components)."""

    def __init__(self, gas: GasConstants, unset_phi_v: str = "continuity", table=None):
        if unset_phi_v not in UNSET_PHI_MODES:
            raise ValueError(f"unset_phi_v must be one of {UNSET_PHI_MODES}, got {unset_phi_v!r}")
        self.gas = gas
        self.unset_phi_v = unset_phi_v
        self._mode = UNSET_PHI_MODES.index(unset_phi_v)
        self.table = table  # a GasTable: the coupled gas; None: the paper's frozen gas

    def add_to(self, state) -> None:
        if state.n == 0:
            return
        g = self.gas
        if self.table is None:
            self._add(state, state.n, g.u0, g.u1, g.rho0, g.rho1, g.rho_p, g.nu_g, g.phi0,
                      self._mode)
        else:
            t = self.table
            self._add_coupled(state, state.n, t, g.u0, g.u1, g.rho0, g.rho_p, g.nu_g, g.phi0,
                              self._mode, t.blend, t.post[0], t.post[1])

    @ti.kernel
    def _add_coupled(self, state: ti.template(), n: ti.i32, table: ti.template(), u0: float,
                     u1: float, rho0: float, rho_p: float, nu_g: float, phi0: float,
                     mode: ti.template(), blend: ti.i32, post_u: float, post_rho: float):
        for i in range(n):
            if state.active[i] == 1:
                add_quasi_steady_coupled(state, i, table, u0, u1, rho0, rho_p, nu_g, phi0,
                                         mode, blend, post_u, post_rho)

    @ti.kernel
    def _add(self, state: ti.template(), n: ti.i32, u0: float, u1: float, rho0: float,
             rho1: float, rho_p: float, nu_g: float, phi0: float, mode: ti.template()):
        for i in range(n):
            if state.active[i] == 1:
                add_quasi_steady(state, i, u0, u1, rho0, rho1, rho_p, nu_g, phi0, mode)


# ----------------------------------------------------------------------------- NumPy twins
def rowe_factor_np(re):
    re = np.asarray(re, dtype=np.float64)
    return np.where(re < RE_SWITCH, 1.0 + 0.15 * re**0.687, 0.01833 * re)


def wen_yu_factor_np(phi):
    return (1.0 - np.asarray(phi, dtype=np.float64)) ** WEN_YU_EXPONENT


def drag_correction_np(re, phi):
    return rowe_factor_np(re) * wen_yu_factor_np(phi)


def effective_volume_fraction_np(phi_v, vx, phi0, u0, u1, mode: str = "continuity"):
    phi_v = np.asarray(phi_v, dtype=np.float64)
    unset = {"continuity": phi0 * u0 / np.maximum(vx, u1), "phi0": phi0 + 0 * phi_v,
             "isolated": 0 * phi_v}[mode]
    return np.minimum(np.where(phi_v > 0.0, phi_v, unset), PHI_CAP)


def quasi_steady_force_np(v, psi, phi, u0, u1, rho0, rho1, rho_p, nu_g):
    """NumPy twin of :func:`quasi_steady_force`; ``v`` (..., 3), ``psi``, ``phi`` (...)."""
    w = surface_slip_np(v, psi, u0, u1)
    m = momentum_slip_np(v, psi, u0, u1, rho0, rho1)
    re = np.linalg.norm(w, axis=-1) / nu_g
    return (18.0 * nu_g / rho_p * drag_correction_np(re, phi))[..., None] * m


def quasi_steady_textbook_np(v, psi, phi, u0, u1, rho0, rho1, rho_p, nu_g):
    """Eq (18) literally, (3/4)(1/rho_p) m |w| (24/Re) Phi (undefined at w = 0); for tests."""
    w = surface_slip_np(v, psi, u0, u1)
    m = momentum_slip_np(v, psi, u0, u1, rho0, rho1)
    wn = np.linalg.norm(w, axis=-1)
    re = wn / nu_g
    return (0.75 / rho_p * wn * 24.0 / re * drag_correction_np(re, phi))[..., None] * m


def stokes_relaxation_time(rho_p: float, rho_g: float, nu_g: float, phi: float = 0.0) -> float:
    """Particle response time at Re -> 0: rho_p / (18 rho_g nu_g) (1 - phi)^3.7 (engine units)."""
    return rho_p / (18.0 * rho_g * nu_g) * (1.0 - phi) ** (-WEN_YU_EXPONENT)


__all__ = ["QuasiSteadyDrag", "add_quasi_steady_coupled",
           "quasi_steady_force", "quasi_steady_force_np", "drag_correction",
           "drag_correction_np", "rowe_factor", "rowe_factor_np", "wen_yu_factor",
           "wen_yu_factor_np", "effective_volume_fraction", "effective_volume_fraction_np",
           "RE_SWITCH", "RE_SWITCH_JUMP", "PHI_CAP", "UNSET_PHI_MODES",
           "stokes_relaxation_time"]
