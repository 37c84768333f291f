"""The inflow's mixture invariants and the particles' slab fluxes of the coupled gas."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from taichi_shock.physics.shock import MultiphaseShock

RANZ_MARSHALL = "ranz-marshall"
DEFAULT_PRANDTL = 0.72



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

    CARRIED = ("phi", "mass", "volume", "momentum", "kinetic_energy", "dissipation")
    """The fields carried by the particles themselves (a count of particles in a slab scales
    them all alike; the contact stress and energy flux are the pairs')."""

    def mass_consistent(self, inflow: Inflow) -> ParticleFluxes:
        """The fluxes rescaled slab by slab to the inflow's particle mass flux: every field
        the particles carry (:attr:`CARRIED`, and the thermal energy) times P_in / mass.

        In a steady state the particle mass flux is the inflow's at every x, so this keeps
        each slab's per-unit-mass averages (its mean velocity, its fluctuations) and drops
        the noise of its particle count. It matters: the gas mass flux is what the mixture
        leaves to the gas, and at a mass loading P/G ~ 11 a 3 % count excess in a slab would
        take a third off the gas mass flux there. Slabs without particles are left as they
        are."""
        p_in = inflow.particle_mass
        scale = np.divide(p_in, self.mass, out=np.ones_like(self.mass), where=self.mass > 0)
        out = {name: getattr(self, name) * (scale if name in self.CARRIED else 1.0)
               for name in _FLUX_FIELDS}
        thermal = None if self.thermal_energy is None else self.thermal_energy * scale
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


def slab_contact_fluxes(x, virial, edges, area: float, rho_p: float,
                        diameter: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(contact_stress, contact_energy_flux) per slab from each particle's half of its
    contacts' virial and power (``virial`` (N, 2), :meth:`DEMEngine.contact_virial
    <taichi_shock.engine.dem.DEMEngine.contact_virial>`; engine units: force = acceleration
    of a unit-mass sphere), each particle counting in the slab holding its centre:

        sigma_c,xx = rho_p V_p / V_slab * sum_i 1/2 sum_j f_ij,x r_ij,x     (compressive +)
        q_c        = rho_p V_p / V_slab * sum_i 1/2 sum_j r_ij,x f_ij . (v_i + v_j)/2

    the units of :func:`particle_slab_fluxes`' momentum and energy fluxes."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    virial = np.asarray(virial, dtype=np.float64).reshape(-1, 2)
    edges = np.asarray(edges, dtype=np.float64)
    nb = len(edges) - 1
    idx = np.searchsorted(edges, x, side="right") - 1
    ok = (idx >= 0) & (idx < nb)
    f = rho_p * math.pi / 6.0 * diameter**3 / (np.diff(edges) * area)
    stress = np.bincount(idx[ok], weights=virial[ok, 0], minlength=nb)
    power = np.bincount(idx[ok], weights=virial[ok, 1], minlength=nb)
    return f * stress, f * power
