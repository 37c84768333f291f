"""Two-way coupled steady gas in the shock-attached frame (beyond the paper's frozen gas).

The paper holds the gas at the pre-shock state upstream of x = 0 and at the multiphase
equilibrium state downstream (:mod:`taichi_shock.physics.shock`). Here the gas responds to the
particles: in a statistically steady state the MIXTURE's mass, momentum and energy fluxes are
the same through every plane x = const, so the gas state at a slab follows algebraically from
the particles' slab-averaged, time-averaged fluxes there.

Units (:mod:`taichi_shock.physics.units`): length d, velocity a0 (pre-shock gas sound speed),
density rho0, pressure rho0 a0^2, temperature T0 (pre-shock gas temperature), so that the ideal
gas reads T = gamma p / rho, its sound speed a = sqrt(T), its enthalpy h = T / (gamma - 1) (a0^2
per unit mass) and p0 = 1/gamma. Particle specific heat c = delta c_p, so the particles'
internal energy per unit mass is e_p = delta T_p / (gamma - 1). Fluxes are per unit area of the
plane: mass in rho0 a0, momentum in rho0 a0^2, energy in rho0 a0^3.

Balance laws
------------
phi is the particle volume fraction (counting, slab average), u, rho, p, T the gas velocity,
intrinsic density, pressure and temperature, v the particle velocity and < > the slab average
over particles. The gas fills 1 - phi of the plane; the pressure acts on the whole plane (on the
particles' volume too). Per unit area:

particles
    P = rho_p phi <v_x>                                          mass flux
    V = phi <v_x>                                                 volume flux
    M_p = rho_p phi <v_x^2> + sigma_c                             momentum flux
    E_p = rho_p phi <|v|^2 v_x>/2 + q_c + P e_p + p V             energy flux

with the kinetic parts split as
    rho_p phi <v_x^2>         = P u_p + rho_p phi <c_x^2>
    rho_p phi <|v|^2 v_x>/2   = P (u_p^2/2 + 3 T_g/2) + rho_p phi (u_p <c_x^2> + <|c|^2 c_x>/2)
(u_p = <v_x>, c = v - u_p e_x, T_g = <|c|^2>/3 the granular temperature); sigma_c is the
contact (collisional) stress xx, compressive positive, q_c the collisional energy flux (both
optional). ``p V`` is the flow work of the particles' volume: the gas pressure does work p V on
the particle phase as it crosses a plane. Dropping it moves the far-downstream state off the
paper's Table III by up to 10 % (case 3: ue/u0 = 0.360 instead of 0.3265).

gas
    G   = (1 - phi) rho u                                         mass flux
    M_g = (1 - phi) rho u^2 + p                                   momentum flux (p on the whole plane)
    E_g = G (h + u^2/2),  h = gamma/(gamma - 1) p/rho             energy flux

invariants (inflow at x = x_in: gas u0 = M_g0, rho0 = 1, p0 = 1/gamma; particles at u0,
phi0, T_p = T0 = 1, no fluctuations)
    G + P                   = (1 - phi0) u0 + rho_p phi0 u0
    M_g + M_p               = [(1 - phi0) + rho_p phi0] u0^2 + p0
    E_g + E_p               = (1 - phi0) u0 (h0 + u0^2/2) + rho_p phi0 u0 (e_p0 + u0^2/2) + p0 phi0 u0

Gas state at a slab
-------------------
Given (phi, P, V, M_p, E_p - p V) from the particles, the gas mass, momentum and energy fluxes
G, M_g and E'_g = E_g + p V are known. Eliminating p = M_g - G u and rho = G / ((1 - phi) u)
leaves one quadratic in u,

    A u^2 + B u + C = 0,   A = G (1/2 - k (1 - phi)),   B = k (1 - phi) M_g - V G,
                           C = V M_g - E'_g,            k = gamma / (gamma - 1),

solved in closed form (both roots positive). Downstream of the wave the gas takes the
SUBSONIC (smaller) root; upstream of a frozen shock, the root continuous with the inflow state.
The roots merge where the Jacobian of the flux map vanishes,
rho u^2 (1 - gamma phi) + (gamma - 1) rho u V = gamma p, i.e. u^2 = a^2 / (1 - phi) when the
particles move with the gas: the sonic point u = a for phi -> 0. At M_g0 = 1 and phi0 > 0 the
inflow state is the smaller root (the other lies at u ~ 1.094 u0 for phi0 = 0.1), so the
subsonic branch starts continuously at the inflow: the coupled wave is fully dispersed (no
frozen front) and nothing in the steady problem fixes its position (see the anchor below).
A negative discriminant (fluxes no gas state can carry: the gas would choke) is clipped to zero
(the branch point) and flagged in :attr:`GasProfile.choked`.

Particle temperature
--------------------
The particle code does not carry a particle temperature. For delta = 0 (case 3) the particles
hold no heat (c = 0): the mixture's gamma is the gas's and e_p = 0; T_p is irrelevant. For
delta > 0 the slab-mean particle temperature is integrated along the mean particle path (scipy
``solve_ivp``) coupled to the algebraic gas state:

    u_p dT_p/dx = (T - T_p) / tau_T + (dD/dx) / (P c),
    tau_T = Pr rho_p delta / (6 Nu rho nu_g)                       (d = 1, mu = rho nu_g)
    Nu = 2 + 0.6 Re^(1/2) Pr^(1/3)  (Ranz-Marshall),   Re = |u - u_p| / nu_g,

the heat m_p c dT_p/dt = Nu pi d k (T - T_p) with k = mu c_p / Pr, Pr = 0.72 by default, nu_g
the constant kinematic viscosity of the drag law. D (optional, per area per time) is the
cumulative energy dissipated by inelastic collisions up to x; it heats the particles. Without
D the dissipated energy goes straight to the gas (the measured kinetic energy flux has already
lost it and the invariants hand it to E_g), for delta = 0 always. Mixture energy is conserved
either way; D only moves heat between the phases. The far-downstream equilibrium (Table III,
eqs 1-6 of the paper) assumes T_p = T; delta = 0 there means particles without heat capacity,
not particles held at T0.

Far-downstream equilibrium (:func:`equilibrium`)
------------------------------------------------
v = u = ue, T_p = T, no fluctuations, phi_e = phi0 u0 / ue: the invariants reduce to a
quadratic in u with roots u0 and ue (found with ``brentq`` on f(u)/(u - u0)). It reproduces
:class:`~taichi_shock.physics.shock.MultiphaseShock` (Table III) to round-off, with the p V term.

Frozen gas shock for M_g0 > 1
-----------------------------
For M_g0 > 1 a gas-only normal shock of finite strength sits at x_s = 0. phi is continuous
across it and the particles receive only the pressure impulse (eq 19: their momentum flux drops
by phi (p1 - p0) and their kinetic energy flux by V (p1 - p0), which the flow work returns), so
the gas jump is the pure-gas Rankine-Hugoniot jump (:func:`normal_shock`), whatever phi0.
Downstream the relaxation zone follows from the invariants (subsonic root), upstream the gas is
the inflow state. At M_g0 = 1 the jump has zero strength and no frozen front exists.

Fixed point (:class:`CoupledGas`)
---------------------------------
The particle code runs in the current gas profile and returns slab fluxes F_new; ``update``
relaxes the stored fluxes F <- F + omega (F_new - F) (omega = 0.5 by default; the first update
takes F_new), solves the gas from F (so the stored gas conserves the stored fluxes exactly),
anchors the wave, and returns the residual r = max_j |u_j^new - u_j^old| / |u_j^old| over slab
centres (including the anchor shift). Converged when r < tol (1e-4 by default; a particle run
with statistical noise needs tol above its noise, e.g. 1e-3).

Anchor (M_g0 = 1 only, ``anchor="half_jump"``): the x where the gas has made half its velocity
jump, u = u0 + 0.5 (u_out - u0), is found by linear interpolation; gas and stored fluxes are
then shifted together by that distance (linear interpolation on the slab grid, inflow values
upstream, the last slab's values downstream), holding that point at x = 0. For M_g0 > 1 the
frozen shock fixes the position at x = 0 and nothing is shifted.

At M_g0 = 1 the anchor does real work: with the 1D two-fluid particle model
(:func:`relaxing_particle_fluxes`, tau = 10) each particle response moves the wave about 2 d
upstream, and the anchor moves it back; the SHAPE converges (r < 1e-3 with omega = 0.3) while
the shift per update stays at about -1.9 d. A gas slightly faster than the particles is driven
toward the branch point (particle drag acts on it like wall friction on a subsonic Fanno flow),
so small precursors ahead of the wave (u up to ~1.03 u0 in one slab) appear in that model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from taichi_shock.physics.shock import MultiphaseShock

RANZ_MARSHALL = "ranz-marshall"
DEFAULT_PRANDTL = 0.72
PARTICLE_VOLUME = math.pi / 6.0
"""Volume of a unit-diameter sphere (d = 1)."""


# ----------------------------------------------------------------------------- inflow
@dataclass(frozen=True)
class Inflow:
    """Pre-shock mixture and its conserved fluxes (engine units, see module docstring).

    ``rho_p`` is rho_p/rho0, ``delta`` = c/c_p, ``mach`` = M_g0 = u0/a0, ``nu_g`` the gas
    kinematic viscosity in d a0 (only the particle heat transfer uses it), ``prandtl`` Pr.
    """

    phi0: float
    delta: float
    rho_p: float = 100.0
    gamma: float = 1.4
    mach: float = 1.0
    nu_g: float = 5e-6 / (100e-6 * 343.11)
    prandtl: float = DEFAULT_PRANDTL

    @property
    def u0(self) -> float:
        return self.mach

    @property
    def rho0(self) -> float:
        return 1.0

    @property
    def p0(self) -> float:
        return 1.0 / self.gamma

    @property
    def T0(self) -> float:
        return 1.0

    @property
    def k(self) -> float:
        return self.gamma / (self.gamma - 1.0)

    @property
    def c_particle(self) -> float:
        """Particle specific heat c = delta c_p in a0^2 / T0 (c_p = 1/(gamma - 1))."""
        return self.delta / (self.gamma - 1.0)

    @property
    def gas_mass(self) -> float:
        return (1.0 - self.phi0) * self.u0

    @property
    def particle_mass(self) -> float:
        return self.rho_p * self.phi0 * self.u0

    @property
    def particle_volume(self) -> float:
        return self.phi0 * self.u0

    @property
    def mass(self) -> float:
        """Mixture mass flux."""
        return self.gas_mass + self.particle_mass

    @property
    def momentum(self) -> float:
        """Mixture momentum flux (pressure included)."""
        return self.mass * self.u0 + self.p0

    @property
    def energy(self) -> float:
        """Mixture energy flux (gas enthalpy, particle internal + kinetic energy, flow work)."""
        h0 = self.k * self.p0 / self.rho0
        return (self.gas_mass * (h0 + 0.5 * self.u0**2)
                + self.particle_mass * (self.c_particle * self.T0 + 0.5 * self.u0**2)
                + self.p0 * self.particle_volume)

    def multiphase_shock(self) -> MultiphaseShock:
        return MultiphaseShock.solve(self.phi0, self.delta, self.rho_p, self.gamma, self.mach)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_params(cls, params, prandtl: float = DEFAULT_PRANDTL) -> Inflow:
        """From :class:`~taichi_shock.physics.units.NondimParameters`."""
        s = params.shock
        return cls(phi0=s.phi0, delta=s.delta, rho_p=s.rho_ratio, gamma=s.gamma, mach=s.mach,
                   nu_g=params.nu_g, prandtl=prandtl)


# ----------------------------------------------------------------------------- particle fluxes
_FLUX_FIELDS = ("phi", "mass", "volume", "momentum", "kinetic_energy", "contact_stress",
                "contact_energy_flux", "dissipation")


@dataclass
class ParticleFluxes:
    """Slab-averaged, time-averaged particle fluxes on slab centres ``x`` (per unit area).

    phi: volume fraction (counting); mass: rho_p phi <v_x>; volume: phi <v_x>;
    momentum: rho_p phi <v_x^2> (kinetic; fluctuations included); kinetic_energy:
    rho_p phi <|v|^2 v_x>/2; contact_stress: sigma_c,xx (compressive +), added to the momentum
    flux; contact_energy_flux: q_c; dissipation: D, cumulative collisional loss (heats the
    particles when delta > 0); thermal_energy: P e_p if the particle code carries a particle
    temperature, else None (then it is integrated here for delta > 0).
    """

    x: np.ndarray
    phi: np.ndarray
    mass: np.ndarray
    volume: np.ndarray
    momentum: np.ndarray
    kinetic_energy: np.ndarray
    contact_stress: np.ndarray | None = None
    contact_energy_flux: np.ndarray | None = None
    dissipation: np.ndarray | None = None
    thermal_energy: np.ndarray | None = None

    def __post_init__(self):
        self.x = np.asarray(self.x, dtype=np.float64)
        n = self.x.shape[0]
        for name in _FLUX_FIELDS:
            val = getattr(self, name)
            val = np.zeros(n) if val is None else np.asarray(val, dtype=np.float64).copy()
            if val.shape != (n,):
                raise ValueError(f"{name} has shape {val.shape}, expected ({n},)")
            setattr(self, name, val)
        if self.thermal_energy is not None:
            self.thermal_energy = np.asarray(self.thermal_energy, dtype=np.float64).copy()

    # --- derived
    @property
    def u_p(self) -> np.ndarray:
        """Mean particle velocity phi<v_x>/phi (u0-independent; 0 in empty slabs)."""
        return np.divide(self.volume, self.phi, out=np.zeros_like(self.phi),
                         where=self.phi > 0)

    @property
    def momentum_total(self) -> np.ndarray:
        return self.momentum + self.contact_stress

    @property
    def mechanical_energy(self) -> np.ndarray:
        return self.kinetic_energy + self.contact_energy_flux

    # --- constructors
    @classmethod
    def uniform(cls, inflow: Inflow, x) -> ParticleFluxes:
        """Particles at the inflow state everywhere (no exchange with the gas)."""
        x = np.asarray(x, dtype=np.float64)
        one = np.ones_like(x)
        P, u0 = inflow.particle_mass, inflow.u0
        return cls(x, inflow.phi0 * one, P * one, inflow.particle_volume * one,
                   P * u0 * one, 0.5 * P * u0**2 * one)

    @classmethod
    def from_mean_profile(cls, inflow: Inflow, x, u_p, fluct_xx=0.0, granular_temperature=0.0,
                          contact_stress=None, dissipation=None) -> ParticleFluxes:
        """Fluxes of a particle phase with mean velocity ``u_p(x)``, phi from continuity
        (phi u_p = phi0 u0), streamwise variance <c_x^2> and granular temperature T_g (third
        moments zero)."""
        x = np.asarray(x, dtype=np.float64)
        u_p = np.broadcast_to(np.asarray(u_p, dtype=np.float64), x.shape)
        cxx = np.broadcast_to(np.asarray(fluct_xx, dtype=np.float64), x.shape)
        tg = np.broadcast_to(np.asarray(granular_temperature, dtype=np.float64), x.shape)
        phi = inflow.particle_volume / u_p
        P = inflow.rho_p * phi * u_p
        return cls(x, phi, P, phi * u_p, P * u_p + inflow.rho_p * phi * cxx,
                   P * (0.5 * u_p**2 + 1.5 * tg) + inflow.rho_p * phi * u_p * cxx,
                   contact_stress=contact_stress, dissipation=dissipation)

    @classmethod
    def mean(cls, samples: list[ParticleFluxes]) -> ParticleFluxes:
        """Time average of snapshots on the same slabs."""
        if not samples:
            raise ValueError("no samples")
        out = {name: np.mean([getattr(s, name) for s in samples], axis=0)
               for name in _FLUX_FIELDS}
        th = [s.thermal_energy for s in samples]
        thermal = None if any(t is None for t in th) else np.mean(th, axis=0)
        return cls(samples[0].x.copy(), thermal_energy=thermal, **out)

    # --- algebra used by the fixed point
    def blend(self, new: ParticleFluxes, omega: float) -> ParticleFluxes:
        """self + omega (new - self), field by field."""
        out = {name: getattr(self, name) + omega * (getattr(new, name) - getattr(self, name))
               for name in _FLUX_FIELDS}
        thermal = None
        if self.thermal_energy is not None and new.thermal_energy is not None:
            thermal = self.thermal_energy + omega * (new.thermal_energy - self.thermal_energy)
        return ParticleFluxes(self.x.copy(), thermal_energy=thermal, **out)

    def shifted(self, shift: float, inflow: Inflow) -> ParticleFluxes:
        """The profile moved by ``-shift`` (value at x is the old value at x + shift); inflow
        values upstream of the grid, the last slab's downstream."""
        up = ParticleFluxes.uniform(inflow, self.x[:1])
        out = {}
        for name in _FLUX_FIELDS:
            y = getattr(self, name)
            out[name] = np.interp(self.x + shift, self.x, y, left=getattr(up, name)[0],
                                  right=y[-1])
        thermal = None
        if self.thermal_energy is not None:
            left = inflow.particle_mass * inflow.c_particle * inflow.T0
            thermal = np.interp(self.x + shift, self.x, self.thermal_energy, left=left,
                                right=self.thermal_energy[-1])
        return ParticleFluxes(self.x.copy(), thermal_energy=thermal, **out)

    def to_dict(self) -> dict:
        d = {"x": self.x.tolist()}
        d.update({name: getattr(self, name).tolist() for name in _FLUX_FIELDS})
        d["thermal_energy"] = None if self.thermal_energy is None else self.thermal_energy.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ParticleFluxes:
        return cls(**{k: (None if v is None else np.asarray(v, dtype=np.float64))
                      for k, v in d.items()})


def slab_edges(x_in: float, x_out: float, width: float = 5.0) -> np.ndarray:
    """Slab edges from the inflow to the outflow plane, ``width`` apart (5 d, as the paper);
    with x_in and x_out multiples of ``width``, x = 0 is an edge."""
    n = int(round((x_out - x_in) / width))
    return x_in + width * np.arange(n + 1)


def particle_slab_fluxes(positions, velocities, edges, area: float, rho_p: float,
                         diameter: float = 1.0) -> ParticleFluxes:
    """Instantaneous slab fluxes of unit-mass spheres of diameter ``diameter`` (NumPy).

    ``positions`` (N, 3) or (N,) streamwise positions, ``velocities`` (N, 3), ``edges`` the slab
    edges along x, ``area`` the transverse area of the domain (width_y width_z), ``rho_p`` =
    rho_p/rho0. Each particle counts in the slab holding its centre. Sums are raw moments
    (Sigma v_x, Sigma v_x^2, Sigma |v|^2 v_x / 2), so the fluctuations about the slab mean are
    included exactly; average snapshots with :meth:`ParticleFluxes.mean`.
    """
    pos = np.asarray(positions, dtype=np.float64)
    x = pos[:, 0] if pos.ndim == 2 else pos
    v = np.asarray(velocities, dtype=np.float64).reshape(-1, 3)
    edges = np.asarray(edges, dtype=np.float64)
    vol_slab = np.diff(edges) * area
    vp = math.pi / 6.0 * diameter**3
    idx = np.searchsorted(edges, x, side="right") - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    idx, v = idx[ok], v[ok]
    nb = len(edges) - 1
    vx = v[:, 0]
    ke = 0.5 * np.einsum("ij,ij->i", v, v) * vx
    count = np.bincount(idx, minlength=nb)
    s1 = np.bincount(idx, weights=vx, minlength=nb)
    s2 = np.bincount(idx, weights=vx * vx, minlength=nb)
    s3 = np.bincount(idx, weights=ke, minlength=nb)
    f = vp / vol_slab
    return ParticleFluxes(0.5 * (edges[:-1] + edges[1:]), phi=count * f, mass=rho_p * f * s1,
                          volume=f * s1, momentum=rho_p * f * s2, kinetic_energy=rho_p * f * s3)


# ----------------------------------------------------------------------------- gas algebra
def normal_shock(gamma: float, mach: float) -> tuple[float, float, float]:
    """Pure-gas Rankine-Hugoniot jump (u1/u0, rho1/rho0, p1/p0) for upstream Mach ``mach``."""
    m2 = mach * mach
    u_ratio = ((gamma - 1.0) * m2 + 2.0) / ((gamma + 1.0) * m2)
    return u_ratio, 1.0 / u_ratio, 1.0 + 2.0 * gamma / (gamma + 1.0) * (m2 - 1.0)


def gas_roots(G, Mg, Eg_w, phi, V, gamma):
    """Both roots (smaller, larger) of the gas quadratic and the clipped-discriminant mask.

    ``Eg_w`` is the gas energy flux plus the particles' flow work, E_g + p V (module docstring).
    """
    G, Mg, Eg_w, phi, V = (np.asarray(a, dtype=np.float64) for a in (G, Mg, Eg_w, phi, V))
    k = gamma / (gamma - 1.0)
    a = G * (0.5 - k * (1.0 - phi))
    b = k * (1.0 - phi) * Mg - V * G
    c = V * Mg - Eg_w
    disc = b * b - 4.0 * a * c
    choked = disc < 0.0
    sq = np.sqrt(np.maximum(disc, 0.0))
    q = -0.5 * (b + np.copysign(sq, b))
    r1 = q / a
    r2 = np.divide(c, q, out=np.array(r1, dtype=np.float64, copy=True), where=q != 0.0)
    return np.minimum(r1, r2), np.maximum(r1, r2), choked


def gas_state(G, Mg, Eg_w, phi, V, gamma, branch="subsonic", u_ref=None):
    """Gas (u, rho, p, T, choked) from its fluxes; ``branch`` "subsonic" (smaller root) or
    "nearest" (the root closest to ``u_ref``)."""
    lo, hi, choked = gas_roots(G, Mg, Eg_w, phi, V, gamma)
    if branch == "subsonic":
        u = lo
    elif branch == "nearest":
        u = np.where(np.abs(lo - u_ref) <= np.abs(hi - u_ref), lo, hi)
    else:
        raise ValueError(f"unknown branch {branch!r}")
    p = np.asarray(Mg) - np.asarray(G) * u
    rho = np.asarray(G) / ((1.0 - np.asarray(phi)) * u)
    return u, rho, p, gamma * p / rho, choked


def ranz_marshall(re, prandtl):
    """Nu = 2 + 0.6 Re^(1/2) Pr^(1/3)."""
    return 2.0 + 0.6 * np.sqrt(re) * prandtl ** (1.0 / 3.0)


def thermal_rate(inflow: Inflow, rho, slip):
    """1/tau_T = 6 Nu rho nu_g / (Pr rho_p delta) in a0/d (Ranz-Marshall Nu, Re = |slip|/nu_g)."""
    nu = ranz_marshall(np.abs(slip) / inflow.nu_g, inflow.prandtl)
    return 6.0 * nu * rho * inflow.nu_g / (inflow.prandtl * inflow.rho_p * inflow.delta)


# ----------------------------------------------------------------------------- equilibrium
@dataclass(frozen=True)
class Equilibrium:
    """Far-downstream coupled state: gas and particles at one velocity and temperature."""

    u: float
    rho: float
    p: float
    T: float
    phi: float
    u_u0: float
    rho_rho0: float
    p_p0: float


def equilibrium(inflow: Inflow) -> Equilibrium:
    """Solve the invariants for v = u, T_p = T, no fluctuations (module docstring)."""
    g, u0, phi0 = inflow.gamma, inflow.u0, inflow.phi0
    G, P, V = inflow.gas_mass, inflow.particle_mass, inflow.particle_volume
    M0, E0, k, c = inflow.momentum, inflow.energy, inflow.k, inflow.c_particle

    def f(u):
        p = M0 - (G + P) * u
        rho = G / (u - V)  # (1 - phi) u = u - phi0 u0
        T = g * p / rho
        return G * (k * p / rho + 0.5 * u * u) + P * (c * T + 0.5 * u * u) + V * p - E0

    lo, hi = V * (1.0 + 1e-12) + 1e-300, u0 * (1.0 - 1e-9)
    ue = brentq(lambda u: f(u) / (u - u0), lo, hi, xtol=1e-15, rtol=1e-14)
    p = M0 - (G + P) * ue
    rho = G / (ue - V)
    return Equilibrium(u=ue, rho=rho, p=p, T=g * p / rho, phi=V / ue, u_u0=ue / u0,
                       rho_rho0=rho / inflow.rho0, p_p0=p / inflow.p0)


# ----------------------------------------------------------------------------- profile
@dataclass
class GasProfile:
    """Steady gas on slab centres ``x``: u, rho, p, T, gas volume fraction 1 - phi, particle
    temperature Tp; ``shock_x`` the frozen shock (None at M_g0 = 1) with the post-shock state
    ``post`` = (u, rho, p) at shock_x+; ``choked`` where the discriminant was clipped."""

    inflow: Inflow
    x: np.ndarray
    u: np.ndarray
    rho: np.ndarray
    p: np.ndarray
    T: np.ndarray
    phi: np.ndarray
    Tp: np.ndarray
    shock_x: float | None = None
    post: tuple[float, float, float] | None = None
    choked: np.ndarray = field(default=None)

    def __post_init__(self):
        for name in ("x", "u", "rho", "p", "T", "phi", "Tp"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        if self.choked is None:
            self.choked = np.zeros(self.x.shape, dtype=bool)
        self.choked = np.asarray(self.choked, dtype=bool)

    @property
    def gas_fraction(self) -> np.ndarray:
        return 1.0 - self.phi

    # --- evaluation at arbitrary x (force kernels)
    def _nodes(self, which: str):
        """Interpolation nodes for the downstream (or whole, at M_g0 = 1) branch."""
        y = getattr(self, which)
        if self.shock_x is None:
            return self.x, y
        m = self.x > self.shock_x
        post = dict(zip(("u", "rho", "p"), self.post))
        g = self.inflow.gamma
        post["T"] = g * post["p"] / post["rho"]
        post_val = post.get(which, y[m][0] if m.any() else y[-1])
        return np.concatenate([[self.shock_x], self.x[m]]), np.concatenate([[post_val], y[m]])

    def _inflow_value(self, which: str) -> float:
        inf = self.inflow
        return {"u": inf.u0, "rho": inf.rho0, "p": inf.p0, "T": inf.T0, "Tp": inf.T0,
                "phi": inf.phi0}[which]

    def at(self, xq, which: str = "u") -> np.ndarray:
        """Gas field ``which`` ("u", "rho", "p", "T", "Tp") at positions ``xq``: piecewise
        linear between slab centres (and the post-shock node at shock_x+), inflow values
        upstream of the first node (and everywhere upstream of a frozen shock), the last
        slab's value downstream of the last centre."""
        xq = np.asarray(xq, dtype=np.float64)
        xn, yn = self._nodes(which)
        up = self._inflow_value(which)
        out = np.interp(xq, xn, yn, left=up, right=yn[-1])
        if self.shock_x is None:
            return out
        return np.where(xq < self.shock_x, up, out)

    def state_at(self, xq) -> dict[str, np.ndarray]:
        return {w: self.at(xq, w) for w in ("u", "rho", "p", "T")}

    def pressure_gradient(self, xq) -> np.ndarray:
        """dp/dx of the piecewise-linear profile (the frozen jump excluded: the kernels' psi
        treats it, with p0 and :attr:`post`)."""
        xq = np.asarray(xq, dtype=np.float64)
        xn, yn = self._nodes("p")
        slope = np.diff(yn) / np.diff(xn)
        j = np.clip(np.searchsorted(xn, xq, side="right") - 1, 0, len(slope) - 1)
        inside = (xq >= xn[0]) & (xq <= xn[-1])
        return np.where(inside, slope[j], 0.0)

    def jump(self) -> tuple[float, float]:
        """(p(shock_x+) - p0, u(shock_x+) - u0) of the frozen shock, zeros at M_g0 = 1."""
        if self.shock_x is None:
            return 0.0, 0.0
        return self.post[2] - self.inflow.p0, self.post[0] - self.inflow.u0

    def table(self, x_lo: float, x_hi: float, dx: float = 0.25) -> dict[str, np.ndarray]:
        """Uniform lookup table for the kernels: x0, dx and u, rho, p, T, dpdx on
        x0 + i dx (i = 0..n-1); a kernel reads index floor((x - x0)/dx) and interpolates."""
        xs = np.arange(x_lo, x_hi + 0.5 * dx, dx)
        out = {"x0": float(x_lo), "dx": float(dx), "x": xs}
        out.update(self.state_at(xs))
        out["dpdx"] = self.pressure_gradient(xs)
        return out

    def outflow_state(self) -> dict[str, float]:
        """u/u0, rho/rho0, p/p0 (and T/T0, Tp/T0) at the last slab centre."""
        inf = self.inflow
        return {"u_u0": float(self.u[-1] / inf.u0), "rho_rho0": float(self.rho[-1] / inf.rho0),
                "p_p0": float(self.p[-1] / inf.p0), "T_T0": float(self.T[-1] / inf.T0),
                "Tp_T0": float(self.Tp[-1] / inf.T0), "x": float(self.x[-1])}

    def to_dict(self) -> dict:
        return {"inflow": self.inflow.to_dict(), "x": self.x.tolist(), "u": self.u.tolist(),
                "rho": self.rho.tolist(), "p": self.p.tolist(), "T": self.T.tolist(),
                "phi": self.phi.tolist(), "Tp": self.Tp.tolist(), "shock_x": self.shock_x,
                "post": None if self.post is None else list(self.post),
                "choked": self.choked.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> GasProfile:
        d = dict(d)
        d["inflow"] = Inflow(**d["inflow"])
        if d.get("post") is not None:
            d["post"] = tuple(d["post"])
        return cls(**d)

    @classmethod
    def frozen(cls, inflow: Inflow, x) -> GasProfile:
        """The paper's gas: inflow state for x < 0, MultiphaseShock's post-shock state for
        x >= 0 (every slab centre is off x = 0 on the 5 d grid)."""
        x = np.asarray(x, dtype=np.float64)
        gs = inflow.multiphase_shock().gas_states()
        down = x >= 0.0
        u = np.where(down, gs.u1, gs.u0)
        rho = np.where(down, gs.rho1, gs.rho0)
        p = np.where(down, gs.p1, gs.p0)
        eq = equilibrium(inflow)
        phi = np.where(down, eq.phi, inflow.phi0)
        T = inflow.gamma * p / rho
        return cls(inflow, x, u, rho, p, T, phi, np.where(down, T, 1.0), shock_x=0.0,
                   post=(gs.u1, gs.rho1, gs.p1))


def mixture_fluxes(profile: GasProfile, fluxes: ParticleFluxes) -> dict[str, np.ndarray]:
    """Mixture mass, momentum and energy fluxes at each slab centre (for conservation checks).

    The particle thermal energy uses fluxes.thermal_energy when given, else P c Tp of the
    profile."""
    inf = profile.inflow
    G = (1.0 - profile.phi) * profile.rho * profile.u
    thermal = (fluxes.thermal_energy if fluxes.thermal_energy is not None
               else fluxes.mass * inf.c_particle * profile.Tp)
    h = inf.k * profile.p / profile.rho
    return {
        "mass": G + fluxes.mass,
        "momentum": G * profile.u + profile.p + fluxes.momentum_total,
        "energy": (G * (h + 0.5 * profile.u**2) + fluxes.mechanical_energy + thermal
                   + profile.p * fluxes.volume),
    }


def _side_interp(x_nodes, y, split):
    """Piecewise-linear interpolant of y over nodes, evaluated separately on each side of
    ``split`` (constant extrapolation to it), so the frozen shock is not smeared."""
    if split is None:
        return lambda xq: np.interp(xq, x_nodes, y)
    m = x_nodes > split
    xu, yu, xd, yd = x_nodes[~m], y[~m], x_nodes[m], y[m]

    def f(xq):
        if xq > split and len(xd):
            return np.interp(xq, xd, yd)
        if len(xu):
            return np.interp(xq, xu, yu)
        return np.interp(xq, xd, yd)
    return f


THERMAL_METHODS = ("lsoda", "exponential")
"""How T_p is integrated along x: ``lsoda`` (scipy solve_ivp, adaptive: smooth fluxes) or
``exponential`` (fixed substeps of :data:`THERMAL_SUBSTEPS` per slab, each the exact
relaxation toward the gas temperature at its start: unconditionally stable, first order in
the substep, and a bounded cost on the noisy fluxes of a particle run)."""
THERMAL_SUBSTEPS = 8


def solve_profile(inflow: Inflow, fluxes: ParticleFluxes, heat_transfer: bool = True,
                  rtol: float = 1e-8, thermal_method: str = "lsoda") -> GasProfile:
    """Steady gas on the fluxes' slab centres (module docstring: invariants, roots, T_p).

    The frozen shock (M_g0 > 1) sits at x = 0: slabs upstream take the root continuous with the
    inflow, slabs downstream the subsonic root; at M_g0 = 1 every slab takes the subsonic root.
    ``heat_transfer=False`` freezes T_p at T0 (delta > 0 only); ``thermal_method`` one of
    :data:`THERMAL_METHODS`.
    """
    if thermal_method not in THERMAL_METHODS:
        raise ValueError(f"thermal_method must be one of {THERMAL_METHODS}, got "
                         f"{thermal_method!r}")
    g = inflow.gamma
    x = fluxes.x
    shock_x = 0.0 if inflow.mach > 1.0 else None
    G = inflow.mass - fluxes.mass
    Mg = inflow.momentum - fluxes.momentum_total
    Emech = fluxes.mechanical_energy
    upstream = np.zeros(x.shape, dtype=bool) if shock_x is None else x < shock_x

    def state(Gv, Mgv, Egw, phiv, Vv, up):
        return gas_state(Gv, Mgv, Egw, phiv, Vv, g,
                         branch="nearest" if up else "subsonic", u_ref=inflow.u0)

    if fluxes.thermal_energy is not None or inflow.delta == 0.0 or not heat_transfer:
        if fluxes.thermal_energy is not None:
            thermal = fluxes.thermal_energy
        else:
            thermal = fluxes.mass * inflow.c_particle * inflow.T0
        Egw = inflow.energy - Emech - thermal
        out = [np.empty_like(x) for _ in range(4)]
        choked = np.zeros(x.shape, dtype=bool)
        for m, up in ((upstream, True), (~upstream, False)):
            if m.any():
                res = state(G[m], Mg[m], Egw[m], fluxes.phi[m], fluxes.volume[m], up)
                for o, r in zip(out, res[:4]):
                    o[m] = r
                choked[m] = res[4]
        u, rho, p, T = out
        denom = fluxes.mass * inflow.c_particle
        Tp = np.divide(thermal, denom, out=np.full_like(x, inflow.T0), where=denom > 0)
    else:
        u, rho, p, T, Tp, choked = _integrate_particle_temperature(inflow, fluxes, G, Mg, Emech,
                                                                    shock_x, rtol,
                                                                    thermal_method)
    post = None
    if shock_x is not None:
        ur, rr, pr = normal_shock(g, inflow.mach)
        post = (inflow.u0 * ur, inflow.rho0 * rr, inflow.p0 * pr)
    return GasProfile(inflow, x.copy(), u, rho, p, T, fluxes.phi.copy(), Tp, shock_x=shock_x,
                      post=post, choked=choked)


def _integrate_particle_temperature(inflow, fluxes, G, Mg, Emech, shock_x, rtol,
                                    method="lsoda"):
    g, c = inflow.gamma, inflow.c_particle
    x = fluxes.x
    arrays = {"G": G, "Mg": Mg, "Emech": Emech, "phi": fluxes.phi, "V": fluxes.volume,
              "P": fluxes.mass, "D": fluxes.dissipation}
    interp = {k: _side_interp(x, v, shock_x) for k, v in arrays.items()}
    dD = np.gradient(fluxes.dissipation, x) if len(x) > 1 else np.zeros_like(x)
    interp["dD"] = _side_interp(x, dD, shock_x)

    def local(xq, tp):
        vals = {k: float(f(xq)) for k, f in interp.items()}
        up = shock_x is not None and xq < shock_x
        egw = inflow.energy - vals["Emech"] - vals["P"] * c * tp
        u, rho, p, T, ch = gas_state(vals["G"], vals["Mg"], egw, vals["phi"], vals["V"], g,
                                     branch="nearest" if up else "subsonic", u_ref=inflow.u0)
        return vals, float(u), float(rho), float(p), float(T), bool(ch)

    def rhs(xq, y):
        tp = y[0]
        vals, u, rho, p, T, _ = local(xq, tp)
        if vals["phi"] <= 0.0 or vals["V"] <= 0.0:
            return [0.0]
        up_vel = vals["V"] / vals["phi"]
        rate = float(thermal_rate(inflow, rho, u - up_vel))
        src = vals["dD"] / (vals["P"] * c) if vals["P"] > 0 else 0.0
        return [(rate * (T - tp) + src * up_vel) / up_vel]

    def exponential():
        out = np.empty_like(x)
        tp = inflow.T0
        out[0] = tp
        for j in range(len(x) - 1):
            h = (x[j + 1] - x[j]) / THERMAL_SUBSTEPS
            for k in range(THERMAL_SUBSTEPS):
                vals, u, rho, p, T, _ = local(x[j] + k * h, tp)
                if vals["phi"] <= 0.0 or vals["V"] <= 0.0:
                    continue
                up_vel = vals["V"] / vals["phi"]
                rate = float(thermal_rate(inflow, rho, u - up_vel))
                src = vals["dD"] / (vals["P"] * c) if vals["P"] > 0 else 0.0
                tp = T + (tp - T) * math.exp(-rate * h / up_vel) + src * h
            out[j + 1] = tp
        return out

    if len(x) == 1:
        tp = np.array([inflow.T0])
    elif method == "exponential":
        tp = exponential()
    else:
        dx = float(np.min(np.diff(x)))
        sol = solve_ivp(rhs, (x[0], x[-1]), [inflow.T0], t_eval=x, method="LSODA", rtol=rtol,
                        atol=1e-10, max_step=0.5 * dx)
        if not sol.success:
            raise RuntimeError(f"particle temperature integration failed: {sol.message}")
        tp = sol.y[0]
    res = [local(xi, ti) for xi, ti in zip(x, tp)]
    u = np.array([r[1] for r in res])
    rho = np.array([r[2] for r in res])
    p = np.array([r[3] for r in res])
    T = np.array([r[4] for r in res])
    choked = np.array([r[5] for r in res])
    return u, rho, p, T, tp, choked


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


# ----------------------------------------------------------------------------- fixed point
class CoupledGas:
    """Fixed-point driver for the two-way coupled steady gas (module docstring).

    ``x``: slab centres. The profile starts as the paper's frozen step
    (:meth:`GasProfile.frozen`). ``coupled=False`` keeps that step for good (``update`` returns
    0 and changes nothing). ``anchor``: "half_jump" (default at M_g0 = 1) or None.
    """

    def __init__(self, inflow: Inflow, x, omega: float = 0.5, tol: float = 1e-4,
                 coupled: bool = True, anchor: str | None = "half_jump",
                 anchor_fraction: float = 0.5, heat_transfer: bool = True,
                 thermal_method: str = "lsoda"):
        if not 0.0 < omega <= 1.0:
            raise ValueError(f"omega must be in (0, 1], got {omega!r}")
        if anchor not in (None, "half_jump"):
            raise ValueError(f"unknown anchor {anchor!r}")
        self.inflow = inflow
        self.x = np.asarray(x, dtype=np.float64)
        self.omega = float(omega)
        self.tol = float(tol)
        self.coupled = bool(coupled)
        self.anchor = anchor if inflow.mach <= 1.0 else None
        self.anchor_fraction = float(anchor_fraction)
        self.heat_transfer = bool(heat_transfer)
        if thermal_method not in THERMAL_METHODS:
            raise ValueError(f"thermal_method must be one of {THERMAL_METHODS}, got "
                             f"{thermal_method!r}")
        self.thermal_method = thermal_method
        self.profile = GasProfile.frozen(inflow, self.x)
        self.fluxes: ParticleFluxes | None = None
        self.history: list[float] = []
        self.shifts: list[float] = []

    @property
    def converged(self) -> bool:
        return bool(self.history) and self.history[-1] < self.tol

    def _half_jump_x(self, prof: GasProfile) -> float | None:
        u0, uo = self.inflow.u0, prof.u[-1]
        target = u0 + self.anchor_fraction * (uo - u0)
        s = prof.u - target
        idx = np.nonzero((s[:-1] > 0.0) & (s[1:] <= 0.0))[0]
        if uo >= u0 or len(idx) == 0:
            return None
        j = idx[0]
        return float(prof.x[j] + s[j] / (s[j] - s[j + 1]) * (prof.x[j + 1] - prof.x[j]))

    def update(self, particle_fluxes: ParticleFluxes) -> float:
        """One under-relaxed step with the particles' slab fluxes; returns the residual."""
        if not self.coupled:
            self.history.append(0.0)
            self.shifts.append(0.0)
            return 0.0
        if not np.allclose(particle_fluxes.x, self.x):
            raise ValueError("particle fluxes are not on this profile's slab centres")
        stored = (particle_fluxes if self.fluxes is None
                  else self.fluxes.blend(particle_fluxes, self.omega))
        prof = self._solve(stored)
        shift = 0.0
        if self.anchor == "half_jump":
            xh = self._half_jump_x(prof)
            if xh is not None and abs(xh) > 1e-12:
                shift = xh
                stored = stored.shifted(shift, self.inflow)
                prof = self._solve(stored)
        old = self.profile.u
        r = float(np.max(np.abs(prof.u - old) / np.abs(old)))
        self.fluxes, self.profile = stored, prof
        self.history.append(r)
        self.shifts.append(shift)
        return r

    def _solve(self, fluxes: ParticleFluxes) -> GasProfile:
        return solve_profile(self.inflow, fluxes, heat_transfer=self.heat_transfer,
                             thermal_method=self.thermal_method)

    # --- queries for the force kernels
    def state_at(self, xq) -> dict[str, np.ndarray]:
        return self.profile.state_at(xq)

    def at(self, xq, which: str = "u"):
        return self.profile.at(xq, which)

    def pressure_gradient(self, xq):
        return self.profile.pressure_gradient(xq)

    def table(self, x_lo: float, x_hi: float, dx: float = 0.25):
        return self.profile.table(x_lo, x_hi, dx)

    def outflow_state(self) -> dict[str, float]:
        return self.profile.outflow_state()

    # --- checkpoints
    def to_dict(self) -> dict:
        return {"inflow": self.inflow.to_dict(), "x": self.x.tolist(), "omega": self.omega,
                "tol": self.tol, "coupled": self.coupled, "anchor": self.anchor,
                "anchor_fraction": self.anchor_fraction, "heat_transfer": self.heat_transfer,
                "thermal_method": self.thermal_method,
                "profile": self.profile.to_dict(),
                "fluxes": None if self.fluxes is None else self.fluxes.to_dict(),
                "history": list(self.history), "shifts": list(self.shifts)}

    @classmethod
    def from_dict(cls, d: dict) -> CoupledGas:
        obj = cls(Inflow(**d["inflow"]), d["x"], omega=d["omega"], tol=d["tol"],
                  coupled=d["coupled"], anchor=d["anchor"],
                  anchor_fraction=d["anchor_fraction"], heat_transfer=d["heat_transfer"],
                  thermal_method=d.get("thermal_method", "lsoda"))
        obj.profile = GasProfile.from_dict(d["profile"])
        obj.fluxes = None if d["fluxes"] is None else ParticleFluxes.from_dict(d["fluxes"])
        obj.history = list(d["history"])
        obj.shifts = list(d["shifts"])
        return obj


__all__ = ["CoupledGas", "Equilibrium", "GasProfile", "Inflow", "ParticleFluxes",
           "equilibrium", "gas_roots", "gas_state", "mixture_fluxes", "normal_shock",
           "particle_slab_fluxes", "ranz_marshall", "relaxing_particle_fluxes", "slab_edges",
           "solve_profile", "thermal_rate", "THERMAL_METHODS"]
