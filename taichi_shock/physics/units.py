"""Non-dimensional scalings (docs/model.md, units), applied once when a scene is loaded.

Engine units: length d (particle diameter), velocity a0 (pre-shock gas sound speed),
time d/a0, mass m_p (so every particle has mass 1), gas density rho0, pressure rho0 a0^2,
force m_p a0^2 / d. The gas-force laws (eqs 18-20) give force in m_p a0^2/d directly
from gas quantities in rho0 units, which is why mass m_p and density rho0 can both be units.
Everything the kernels see is built here, from a validated
:class:`~taichi_shock.running.scene.Scene`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from taichi_shock.physics.contact import HertzContact
from taichi_shock.physics.shock import GasStates, MultiphaseShock
from taichi_shock.running.scene import Scene


@dataclass(frozen=True)
class Scales:
    """SI size of each engine unit."""

    length_m: float
    velocity_m_s: float
    mass_kg: float
    gas_density_kg_m3: float

    @property
    def time_s(self) -> float:
        return self.length_m / self.velocity_m_s

    @property
    def force_n(self) -> float:
        return self.mass_kg * self.velocity_m_s**2 / self.length_m

    @property
    def pressure_pa(self) -> float:
        return self.gas_density_kg_m3 * self.velocity_m_s**2

    @property
    def stress_pa(self) -> float:
        """Unit of Young's modulus in the contact law: force / length^2 = m_p a0^2 / d^3."""
        return self.force_n / self.length_m**2

    @classmethod
    def from_scene(cls, scene: Scene) -> Scales:
        p, g = scene.particles, scene.gas
        d = p.diameter_m
        m_p = p.density_kg_m3 * math.pi / 6.0 * d**3
        return cls(d, g.sound_speed_m_s, m_p, p.density_kg_m3 / g.density_ratio)


@dataclass(frozen=True)
class NondimParameters:
    """Every number the engine needs, non-dimensional (see module docstring)."""

    scales: Scales
    shock: MultiphaseShock
    gas: GasStates
    rho_p: float  # rho_p / rho0
    nu_g: float  # nu_g / (d a0)
    kernel_rate: float  # lambda = a / R in units of a0/d
    contact: HertzContact
    dt: float
    x_in: float
    x_out: float
    width: float
    phi0: float
    impact_speed: float

    @property
    def flow_through_time(self) -> float:
        """Time from inflow to outflow plane: upstream at u0, downstream at the equilibrium u1."""
        return -self.x_in / self.gas.u0 + self.x_out / self.gas.u1

    @property
    def dt_s(self) -> float:
        return self.dt * self.scales.time_s


def nondimensionalize(scene: Scene) -> NondimParameters:
    """Convert a validated scene to engine units. Called once per simulation."""
    sc = Scales.from_scene(scene)
    g, p, n = scene.gas, scene.particles, scene.numerics
    shock = MultiphaseShock.solve(g.phi0, g.delta, g.density_ratio, g.gamma, g.mach)
    gas = shock.gas_states()
    contact = HertzContact.for_spheres(
        radius=0.5, mass=1.0, youngs_modulus=p.youngs_modulus_pa / sc.stress_pa,
        poisson_ratio=p.poisson_ratio, restitution=p.restitution)
    impact = (n.impact_speed_m_s / sc.velocity_m_s) if n.impact_speed_m_s else gas.u0 - gas.u1
    if n.dt_s is not None:
        dt = n.dt_s / sc.time_s
    else:
        dt = n.dt_contact_fraction * contact.contact_time(impact)
    return NondimParameters(
        scales=sc,
        shock=shock,
        gas=gas,
        rho_p=g.density_ratio,
        nu_g=g.kinematic_viscosity_m2_s / (sc.length_m * sc.velocity_m_s),
        kernel_rate=scene.forces.kernel_sound_speed_ratio / 0.5,
        contact=contact,
        dt=dt,
        x_in=scene.domain.x_in,
        x_out=scene.domain.x_out,
        width=scene.domain.width_d,
        phi0=g.phi0,
        impact_speed=impact,
    )
