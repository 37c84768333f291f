"""Multiphase shock relations (paper section II B, with the corrections of docs/model.md).

Pure functions of the pre-shock state. Every quantity here is a ratio, so it is the
same in SI and in the engine's non-dimensional units; :meth:`MultiphaseShock.gas_states`
gives the gas states in the non-dimensional units of :mod:`taichi_shock.physics.units`
(velocity a0, density rho0, pressure rho0 a0^2).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


class ShockError(ValueError):
    """A pre-shock state outside the relations' domain, or one with no physical solution."""


@dataclass(frozen=True)
class GasStates:
    """Pre- (0) and post-shock (1) gas in the shock-attached frame, non-dimensional."""

    u0: float
    u1: float
    rho0: float
    rho1: float
    p0: float
    p1: float


@dataclass(frozen=True)
class MultiphaseShock:
    """Equilibrium jump of a particle-laden ideal gas across a planar shock."""

    phi0: float
    delta: float
    rho_ratio: float
    gamma: float
    mach: float
    eta0: float
    gamma_mix: float
    Ms: float
    ue_u0: float
    phie: float
    rhoe_rho0: float
    pe_p0: float

    @classmethod
    def solve(
        cls,
        phi0: float,
        delta: float,
        rho_ratio: float = 100.0,
        gamma: float = 1.4,
        mach: float = 1.0,
    ) -> MultiphaseShock:
        """Solve the jump for pre-shock volume fraction ``phi0``.

        ``delta`` is c/c_p (particle over gas specific heat), ``rho_ratio`` is rho_p/rho0,
        ``mach`` is the pure-gas Mach number M_g0 = u0/a0 of the incoming flow.
        """
        _check_open("phi0", phi0, 0.0, 1.0)
        _check_min("delta", delta, 0.0)
        _check_positive("rho_ratio", rho_ratio)
        if not (gamma > 1.0 and math.isfinite(gamma)):
            raise ShockError(f"gamma must be > 1, got {gamma!r}")
        _check_positive("mach", mach)

        eta0 = rho_ratio * phi0 / (1.0 - phi0)
        gamma_mix = gamma * (1.0 + delta * eta0) / (1.0 + gamma * delta * eta0)
        ms2 = mach**2 * gamma * (1.0 + eta0) * (1.0 - phi0) ** 2 / gamma_mix
        if ms2 <= 1.0:
            raise ShockError(
                f"mixture Mach number Ms = {math.sqrt(ms2):.4g} <= 1: no shock forms "
                f"(raise mach, phi0 or rho_ratio)"
            )
        ue_u0 = ((gamma_mix - 1.0) * ms2 + 2.0 + 2.0 * phi0 * (ms2 - 1.0)) / (
            (gamma_mix + 1.0) * ms2
        )
        if not 0.0 < ue_u0 < 1.0:
            raise ShockError(f"ue/u0 = {ue_u0:.4g} is not in (0, 1): no compressive shock")
        phie = phi0 / ue_u0
        if phie >= 1.0:
            raise ShockError(
                f"post-shock volume fraction phie = {phie:.4g} >= 1: no physical solution"
            )
        rhoe_rho0 = (1.0 - phi0) / (1.0 - phie) / ue_u0
        pe_p0 = 1.0 + (1.0 - phi0) * gamma * (1.0 + eta0) * (1.0 - ue_u0) * mach**2
        return cls(
            phi0=phi0,
            delta=delta,
            rho_ratio=rho_ratio,
            gamma=gamma,
            mach=mach,
            eta0=eta0,
            gamma_mix=gamma_mix,
            Ms=math.sqrt(ms2),
            ue_u0=ue_u0,
            phie=phie,
            rhoe_rho0=rhoe_rho0,
            pe_p0=pe_p0,
        )

    @property
    def rho_p_rhoe(self) -> float:
        """Particle-to-gas density ratio behind the shock."""
        return self.rho_ratio / self.rhoe_rho0

    def gas_states(self) -> GasStates:
        """Gas states in units of a0, rho0 and rho0 a0^2 (ideal gas: p0 = 1/gamma)."""
        p0 = 1.0 / self.gamma
        return GasStates(
            u0=self.mach,
            u1=self.mach * self.ue_u0,
            rho0=1.0,
            rho1=self.rhoe_rho0,
            p0=p0,
            p1=p0 * self.pe_p0,
        )

    def to_dict(self) -> dict[str, float]:
        d = asdict(self)
        d["rho_p_rhoe"] = self.rho_p_rhoe
        d.update({f"gas_{k}": v for k, v in asdict(self.gas_states()).items()})
        return d


def _check_open(name: str, value: float, lo: float, hi: float) -> None:
    if not (math.isfinite(value) and lo < value < hi):
        raise ShockError(f"{name} must be in ({lo:g}, {hi:g}), got {value!r}")


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ShockError(f"{name} must be > 0, got {value!r}")


def _check_min(name: str, value: float, lo: float) -> None:
    if not (math.isfinite(value) and value >= lo):
        raise ShockError(f"{name} must be >= {lo:g}, got {value!r}")
