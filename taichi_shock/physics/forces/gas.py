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

import math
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


# ----------------------------------------------------------------------------- coupled gas
TABLE_DX = 0.25
"""Grid spacing (d) of the coupled gas table the kernels read."""


@ti.data_oriented
class GasTable:
    """The coupled gas (:mod:`taichi_shock.physics.coupled_gas`) as the kernels read it: 1D
    fields ``u``, ``rho``, ``dpdx`` on the uniform grid x0 + j dx, j = 0..n-1 (x0 a multiple
    of dx, so x = 0 is a node), and the scalars of the frozen shock (M_g0 > 1, and the
    paper's step the coupled run starts from): ``blend`` (1: the psi blend of eq 18 across
    x = 0, inflow upstream, ``post`` at 0+; 0: a continuous profile, psi = 1), ``post`` =
    (u, rho) at 0+ and the jump ``dp`` = p(0+) - p0 of eq 19. The table's dp/dx is the
    profile's piecewise-constant gradient sampled on the grid and interpolated like the rest
    (so it is smoothed over the 0.25 d before each slab centre).

    A particle at x reads index j = floor((x - x0)/dx) (clamped to the grid) and interpolates
    linearly. With ``blend`` its downstream side (weight psi) is the table's downstream
    branch, which is ``post`` for x < 0, and its upstream side (weight 1 - psi) the inflow
    state. :meth:`upload` takes a :class:`~taichi_shock.physics.coupled_gas.GasProfile`.
    """

    def __init__(self, x_lo: float, x_hi: float, dx: float = TABLE_DX, dtype=ti.f64):
        self.dx = float(dx)
        self.x0 = math.floor(x_lo / self.dx) * self.dx
        self.n = int(math.ceil((x_hi - self.x0) / self.dx)) + 1
        self.x_hi = self.x0 + (self.n - 1) * self.dx
        self.inv_dx = 1.0 / self.dx
        self.u = ti.field(dtype, self.n)
        self.rho = ti.field(dtype, self.n)
        self.dpdx = ti.field(dtype, self.n)
        self.blend = 1
        self.post = (0.0, 0.0)
        self.dp = 0.0
        self.uploads = 0
        self.host: dict[str, np.ndarray] = {}

    def upload(self, profile) -> None:
        """Sample ``profile`` on the grid (:meth:`GasProfile.table`) and copy it to the
        fields; the frozen-shock scalars from ``profile.shock_x``, ``post`` and ``jump()``."""
        tab = profile.table(self.x0, self.x_hi, self.dx)
        for name in ("u", "rho", "dpdx"):
            a = np.ascontiguousarray(tab[name][: self.n], dtype=np.float64)
            if a.shape != (self.n,):
                raise ValueError(f"gas table {name} has {a.shape}, expected ({self.n},)")
            getattr(self, name).from_numpy(a)
            self.host[name] = a
        self.host["x"] = self.x0 + self.dx * np.arange(self.n)
        if profile.shock_x is None:
            inf = profile.inflow
            self.blend, self.post, self.dp = 0, (inf.u0, inf.rho0), 0.0
        else:
            self.blend = 1
            self.post = (float(profile.post[0]), float(profile.post[1]))
            self.dp = float(profile.jump()[0])
        self.uploads += 1

    def lookup_np(self, x, which: str) -> np.ndarray:
        """NumPy twin of :func:`table_value` (the host copy of the last upload)."""
        x = np.asarray(x, dtype=np.float64)
        a = self.host[which]
        s = (x - self.x0) * self.inv_dx
        j = np.clip(np.floor(s).astype(np.int64), 0, self.n - 2)
        t = np.clip(s - j, 0.0, 1.0)
        return a[j] + t * (a[j + 1] - a[j])


@ti.func
def table_value(a: ti.template(), x, x0, inv_dx, n: ti.template()):
    """Linear interpolation of the table field ``a`` at x (clamped to its grid)."""
    s = (x - x0) * inv_dx
    j = ti.min(ti.max(ti.cast(ti.floor(s), ti.i32), 0), n - 2)
    t = ti.min(ti.max(s - j, 0.0), 1.0)
    return a[j] + t * (a[j + 1] - a[j])


@ti.func
def coupled_gas_state(table: ti.template(), x, blend, post_u, post_rho):
    """(psi, u, rho, dp/dx) a particle centred at x sees in the coupled gas: psi the shock
    surface fraction with ``blend`` (1 with psi = 1 without), u and rho the downstream side
    (``post`` upstream of a frozen shock at x = 0), dp/dx the smooth part of the gradient."""
    psi = 1.0
    ud = table_value(table.u, x, table.x0, table.inv_dx, table.n)
    rd = table_value(table.rho, x, table.x0, table.inv_dx, table.n)
    dpdx = table_value(table.dpdx, x, table.x0, table.inv_dx, table.n)
    if blend == 1:
        psi = surface_fraction(x)
        if x < SHOCK_X:  # upstream of the frozen shock: its downstream side, no gradient
            ud = post_u
            rd = post_rho
            dpdx = 0.0
    return psi, ud, rd, dpdx


def coupled_gas_state_np(table: GasTable, x):
    """NumPy twin of :func:`coupled_gas_state` (the last upload's host copy)."""
    x = np.asarray(x, dtype=np.float64)
    ud, rd, dpdx = (table.lookup_np(x, w) for w in ("u", "rho", "dpdx"))
    if table.blend:
        up = x < SHOCK_X
        return (surface_fraction_np(x), np.where(up, table.post[0], ud),
                np.where(up, table.post[1], rd), np.where(up, 0.0, dpdx))
    return np.ones_like(x), ud, rd, dpdx
