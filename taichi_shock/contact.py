"""Frictionless Hertz spring-dashpot normal contact (LIGGGHTS ``gran model hertz``).

physics-notes section 4, identical spheres:

    Y* = Y / (2 (1 - nu^2)),  R* = R/2,  m* = m/2,  beta = ln e / sqrt(ln^2 e + pi^2)
    k_n = (4/3) Y* sqrt(R* delta),  gamma_n = -2 sqrt(5/6) beta sqrt(2 Y* sqrt(R* delta) m*)
    f = (k_n delta - gamma_n v_n) n

The elastic part and the damping part are separate functions; :func:`hertz_normal_force`
combines them. Plain-Python helpers here (contact time, Rayleigh time) need no Taichi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def effective_modulus(youngs_modulus: float, poisson_ratio: float) -> float:
    """Y* for two identical spheres."""
    return youngs_modulus / (2.0 * (1.0 - poisson_ratio**2))


def damping_beta(restitution: float) -> float:
    """beta = ln e / sqrt(ln^2 e + pi^2) (0 for e = 1)."""
    if restitution >= 1.0:
        return 0.0
    le = math.log(restitution)
    return le / math.sqrt(le * le + math.pi**2)


@dataclass(frozen=True)
class HertzContact:
    """Hertz contact coefficients for identical spheres, in any consistent units.

    With ``radius`` R, ``mass`` m: R* = R/2, m* = m/2. The engine builds it in
    non-dimensional units (d = 1, m_p = 1, a0 = 1).
    """

    y_eff: float
    r_eff: float
    m_eff: float
    beta: float

    @classmethod
    def for_spheres(cls, radius: float, mass: float, youngs_modulus: float,
                    poisson_ratio: float, restitution: float) -> HertzContact:
        return cls(effective_modulus(youngs_modulus, poisson_ratio), radius / 2.0, mass / 2.0,
                   damping_beta(restitution))

    @property
    def kn_coefficient(self) -> float:
        """k_n = kn_coefficient * sqrt(delta)."""
        return 4.0 / 3.0 * self.y_eff * math.sqrt(self.r_eff)

    @property
    def gn_coefficient(self) -> float:
        """gamma_n = gn_coefficient * delta^(1/4)."""
        return -2.0 * math.sqrt(5.0 / 6.0) * self.beta * math.sqrt(
            2.0 * self.y_eff * math.sqrt(self.r_eff) * self.m_eff)

    def contact_time(self, impact_speed: float) -> float:
        """Hertz contact time t_c = 2.87 (m*^2 / (R* Y*^2 v))^(1/5) (elastic)."""
        return 2.87 * (self.m_eff**2 / (self.r_eff * self.y_eff**2 * impact_speed)) ** 0.2


def hertz_contact_time_s(diameter_m: float, youngs_modulus_pa: float, poisson_ratio: float,
                         density_kg_m3: float, impact_speed_m_s: float) -> float:
    """Hertz contact time in seconds for two identical spheres meeting at ``impact_speed_m_s``."""
    r = diameter_m / 2.0
    m = density_kg_m3 * math.pi / 6.0 * diameter_m**3
    c = HertzContact.for_spheres(r, m, youngs_modulus_pa, poisson_ratio, 1.0)
    return c.contact_time(impact_speed_m_s)


def rayleigh_time_s(diameter_m: float, youngs_modulus_pa: float, poisson_ratio: float,
                    density_kg_m3: float) -> float:
    """Rayleigh time pi R sqrt(rho/G) / (0.1631 nu + 0.8766), G = Y / (2 (1 + nu))."""
    g = youngs_modulus_pa / (2.0 * (1.0 + poisson_ratio))
    return math.pi * diameter_m / 2.0 * math.sqrt(density_kg_m3 / g) / (
        0.1631 * poisson_ratio + 0.8766)
