"""Pressure-gradient (undisturbed-flow) force (paper eqs 10, 19; docs/model.md).

    f_pg = -(6 / rho_p) psi (1 - psi) (p1 - p0) e_x

The volume average of the pressure gradient over the particle is the pressure jump times the
particle's cross-section at the shock plane, pi d^2 psi (1 - psi), over the particle volume;
the higher downstream pressure pushes the particle UPSTREAM (-x), so in the shock-attached frame
it decelerates. Its impulse on a particle crossing at constant speed v is
-(p1 - p0) / (rho_p v) (the integral of psi (1 - psi) over psi in [0, 1] is 1/6).

The force is evaluated at the step's position x_{n+1} (a point value, like every force of the
velocity-Verlet step); summed over the steps of a crossing at speed v it reproduces the exact
impulse to O((v dt)^2) relative (the trapezoid rule over a piecewise quadratic in time).
"""

import numpy as np
import taichi as ti

from taichi_shock.physics.forces.gas import (
    GasConstants,
    coupled_gas_state,
    surface_fraction,
    surface_fraction_np,
)


@ti.func
def pressure_gradient_force(psi, p0, p1, rho_p):
    """x component of f_pg for surface fraction ``psi`` (the other components are 0)."""
    return -6.0 / rho_p * psi * (1.0 - psi) * (p1 - p0)


@ti.func
def add_pressure_gradient(state: ti.template(), i, p0, p1, rho_p):
    """Particle ``i``'s f_pg added to ``state.force`` (and written to ``f_pg``); shared by this
    module's kernel and the fused gas kernel."""
    psi = surface_fraction(state.position[i][0])
    fx = pressure_gradient_force(psi, p0, p1, rho_p)
    state.force[i][0] += fx
    if ti.static(state.force_components):
        state.f_pg[i] = ti.Vector([fx, 0.0, 0.0])


@ti.func
def add_pressure_gradient_coupled(state: ti.template(), i, table: ti.template(), rho_p, blend,
                                  dp):
    """As :func:`add_pressure_gradient` in the coupled gas: -(dp/dx)(x_i) / rho_p of the
    smooth profile, plus the eq-19 term of a frozen shock's jump ``dp`` (``blend``)."""
    x = state.position[i][0]
    psi, _, _, dpdx = coupled_gas_state(table, x, blend, 0.0, 0.0)
    fx = -dpdx / rho_p
    if blend == 1:
        fx += pressure_gradient_force(psi, 0.0, dp, rho_p)
    state.force[i][0] += fx
    if ti.static(state.force_components):
        state.f_pg[i] = ti.Vector([fx, 0.0, 0.0])


@ti.data_oriented
class PressureGradientForce:
    """Maps :func:`pressure_gradient_force` over a ParticleState (adds to ``force``, writes
    ``f_pg`` when the state keeps force components)."""

    def __init__(self, gas: GasConstants, table=None):
        self.gas = gas
        self.table = table  # a GasTable: the coupled gas; None: the paper's frozen gas

    def add_to(self, state) -> None:
        if state.n == 0:
            return
        if self.table is None:
            self._add(state, state.n, self.gas.p0, self.gas.p1, self.gas.rho_p)
        else:
            t = self.table
            self._add_coupled(state, state.n, t, self.gas.rho_p, t.blend, t.dp)

    @ti.kernel
    def _add_coupled(self, state: ti.template(), n: ti.i32, table: ti.template(),
                     rho_p: float, blend: ti.i32, dp: float):
        for i in range(n):
            if state.active[i] == 1:
                add_pressure_gradient_coupled(state, i, table, rho_p, blend, dp)

    @ti.kernel
    def _add(self, state: ti.template(), n: ti.i32, p0: float, p1: float, rho_p: float):
        for i in range(n):
            if state.active[i] == 1:
                add_pressure_gradient(state, i, p0, p1, rho_p)


def pressure_gradient_force_np(psi, p0, p1, rho_p):
    psi = np.asarray(psi, dtype=np.float64)
    return -6.0 / rho_p * psi * (1.0 - psi) * (p1 - p0)


def pressure_gradient_impulse(gas: GasConstants, speed: float | None = None) -> float:
    """Closed-form impulse of a crossing at constant ``speed`` (default u0): -(p1-p0)/(rho_p v)."""
    v = gas.u0 if speed is None else speed
    return -(gas.p1 - gas.p0) / (gas.rho_p * v)


__all__ = ["PressureGradientForce", "add_pressure_gradient_coupled",
           "pressure_gradient_force", "pressure_gradient_force_np",
           "pressure_gradient_impulse", "surface_fraction_np"]
