"""The undisturbed gas seen by one particle: shock surface fraction and surface averages.

Shock-attached frame, shock plane at x = x_s = 0, pre-shock gas (0) upstream (x < 0), post-shock
gas (1) downstream, both flowing along +x (docs/model.md). Engine units
(:mod:`taichi_shock.physics.units`): length d, velocity a0, density rho0, pressure rho0 a0^2.

- ``psi = clamp(x - x_s + 1/2, 0, 1)``: the fraction of the particle's SURFACE downstream of the
  shock (a spherical cap's area is linear in its height). 0 while the shock has not reached the
  particle's front, 1 once it has left its back.
- ``w = (u1 - v) psi + (u0 - v)(1 - psi)``: surface-averaged slip velocity (3-vector; the gas
  velocities are along x, so a transverse particle velocity enters ``w`` and ``|w|``).
- ``m = rho1 (u1 - v) psi + rho0 (u0 - v)(1 - psi)``: surface-averaged momentum slip.

Each law is a ``@ti.func`` in plain arithmetic (called by the kernels) with a NumPy twin of the
same formula (``*_np``, used by the tests as the reference).
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

SHOCK_X = 0.0
"""Shock plane position x_s in the shock-attached frame (engine units)."""


@dataclass(frozen=True)
class GasConstants:
    """The numbers every gas-force kernel needs, non-dimensional (from NondimParameters)."""

    u0: float
    u1: float
    rho0: float
    rho1: float
    p0: float
    p1: float
    rho_p: float  # rho_p / rho0
    nu_g: float  # nu_g / (d a0)
    kernel_rate: float  # lambda = a / R in a0 / d
    phi0: float  # pre-shock volume fraction

    @classmethod
    def from_params(cls, params) -> "GasConstants":
        g = params.gas
        return cls(u0=g.u0, u1=g.u1, rho0=g.rho0, rho1=g.rho1, p0=g.p0, p1=g.p1,
                   rho_p=params.rho_p, nu_g=params.nu_g, kernel_rate=params.kernel_rate,
                   phi0=params.phi0)


# ----------------------------------------------------------------------------- Taichi
@ti.func
def surface_fraction(x):
    """psi = clamp(x - x_s + 1/2, 0, 1) for a unit-diameter particle centred at x."""
    return ti.min(ti.max(x - SHOCK_X + 0.5, 0.0), 1.0)


@ti.func
def surface_slip(v, psi, u0, u1):
    """w = (u1 - v) psi + (u0 - v)(1 - psi); ``v`` a 3-vector, gas velocities along x."""
    d1 = -v
    d1[0] += u1  # u1 - v
    d0 = -v
    d0[0] += u0  # u0 - v
    return d1 * psi + d0 * (1.0 - psi)


@ti.func
def momentum_slip(v, psi, u0, u1, rho0, rho1):
    """m = rho1 (u1 - v) psi + rho0 (u0 - v)(1 - psi)."""
    d1 = -v
    d1[0] += u1
    d0 = -v
    d0[0] += u0
    return (rho1 * psi) * d1 + (rho0 * (1.0 - psi)) * d0


# ----------------------------------------------------------------------------- NumPy twins
def surface_fraction_np(x):
    return np.clip(np.asarray(x, dtype=np.float64) - SHOCK_X + 0.5, 0.0, 1.0)


def surface_slip_np(v, psi, u0, u1):
    v = np.asarray(v, dtype=np.float64)
    psi = np.asarray(psi, dtype=np.float64)
    d1, d0 = -v.copy(), -v.copy()
    d1[..., 0] += u1
    d0[..., 0] += u0
    return d1 * psi[..., None] + d0 * (1.0 - psi)[..., None]


def momentum_slip_np(v, psi, u0, u1, rho0, rho1):
    v = np.asarray(v, dtype=np.float64)
    psi = np.asarray(psi, dtype=np.float64)
    d1, d0 = -v.copy(), -v.copy()
    d1[..., 0] += u1
    d0[..., 0] += u0
    return (rho1 * psi)[..., None] * d1 + (rho0 * (1.0 - psi))[..., None] * d0
