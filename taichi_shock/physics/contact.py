"""Frictionless Hertz spring-dashpot normal contact (LIGGGHTS ``gran model hertz``).

Identical spheres (docs/contact.md):

    Y* = Y / (2 (1 - nu^2)),  R* = R/2,  m* = m/2,  beta = ln e / sqrt(ln^2 e + pi^2)
    k_n = (4/3) Y* sqrt(R* delta),  gamma_n = -2 sqrt(5/6) beta sqrt(2 Y* sqrt(R* delta) m*)
    f = (k_n delta - gamma_n v_n) n

The elastic part and the damping part are separate functions; :func:`hertz_normal_force`
combines them. Plain-Python helpers here (contact time, Rayleigh time) need no Taichi.
"""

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
                    poisson_ratio: float, restitution: float) -> "HertzContact":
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


def hertz_elastic_energy(delta: float, kn_coefficient: float) -> float:
    """Hertz elastic energy U(delta) = (2/5) kn_coefficient delta^(5/2) (dU/ddelta = f_el)."""
    return 0.4 * kn_coefficient * max(delta, 0.0) ** 2.5


# ---------------------------------------------------------------------------- Taichi laws
# Scalar laws in plain arithmetic; kernels (and the test kernel below) call exactly these.
import numpy as np  # noqa: E402
import taichi as ti  # noqa: E402


@ti.func
def hertz_elastic_force(delta, kn_coefficient):
    """Elastic normal force k_n delta = kn_coefficient delta^(3/2) (delta >= 0)."""
    return kn_coefficient * delta * ti.sqrt(delta)


@ti.func
def hertz_damping_force(delta, vn, gn_coefficient):
    """Damping normal force -gamma_n v_n, gamma_n = gn_coefficient delta^(1/4).

    ``vn`` is the normal relative velocity (v_i - v_j) . n with n pointing from j to i, so
    vn < 0 while approaching and the damping then pushes the pair apart. No limiter: the
    sum with the elastic part may turn attractive at the end of a contact (LIGGGHTS default).
    """
    return -gn_coefficient * ti.sqrt(ti.sqrt(delta)) * vn


@ti.func
def no_damping_force(delta, vn, gn_coefficient):
    return 0.0 * delta


ELASTIC_LAWS = {"hertz": hertz_elastic_force}
DAMPING_LAWS = {"hertz": hertz_damping_force, "none": no_damping_force}


def normal_force_law(elastic: str = "hertz", damping: str = "hertz"):
    """The combined normal law f(delta, vn, kn_coefficient, gn_coefficient) as a ti.func.

    The combination is checked here, once, when the engine is built.
    """
    if elastic not in ELASTIC_LAWS:
        raise ValueError(f"unknown elastic law {elastic!r}; known: {sorted(ELASTIC_LAWS)}")
    if damping not in DAMPING_LAWS:
        raise ValueError(f"unknown damping law {damping!r}; known: {sorted(DAMPING_LAWS)}")
    el, dp = ELASTIC_LAWS[elastic], DAMPING_LAWS[damping]

    @ti.func
    def law(delta, vn, kn_coefficient, gn_coefficient):
        return el(delta, kn_coefficient) + dp(delta, vn, gn_coefficient)

    return law


hertz_normal_force = normal_force_law("hertz", "hertz")
"""f = (k_n delta - gamma_n v_n): the law above, as a ti.func."""


@ti.func
def pair_contact_force(rij, vij, contact_distance, kn_coefficient, gn_coefficient):
    """Force on i from j (a 3-vector, zero without overlap) and the overlap delta.

    ``rij = x_i - x_j`` (minimum image), ``vij = v_i - v_j``.
    """
    r2 = rij.dot(rij)
    f = rij * 0.0
    delta = 0.0 * r2
    if r2 < contact_distance * contact_distance:
        r = ti.sqrt(r2)
        n = rij / r
        delta = contact_distance - r
        f = hertz_normal_force(delta, vij.dot(n), kn_coefficient, gn_coefficient) * n
    return f, delta


@ti.kernel
def _evaluate_normal_force(delta: ti.types.ndarray(), vn: ti.types.ndarray(),
                           out_el: ti.types.ndarray(), out_total: ti.types.ndarray(),
                           kn: ti.f64, gn: ti.f64):
    for i in range(delta.shape[0]):
        d = ti.cast(delta[i], ti.f64)
        out_el[i] = hertz_elastic_force(d, kn)
        out_total[i] = hertz_normal_force(d, ti.cast(vn[i], ti.f64), kn, gn)


def evaluate_normal_force(contact: HertzContact, delta, vn) -> tuple[np.ndarray, np.ndarray]:
    """Run the kernels' own normal-force law on arrays (Taichi must be initialised).

    Returns (elastic force, total normal force) for each (delta, vn).
    """
    delta = np.ascontiguousarray(delta, dtype=np.float64).ravel()
    vn = np.ascontiguousarray(np.broadcast_to(vn, delta.shape), dtype=np.float64)
    el = np.zeros_like(delta)
    tot = np.zeros_like(delta)
    _evaluate_normal_force(delta, vn, el, tot, contact.kn_coefficient, contact.gn_coefficient)
    return el, tot
