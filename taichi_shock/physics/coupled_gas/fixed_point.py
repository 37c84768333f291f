"""The fixed point of the coupled gas with the DEM: under-relaxed updates, the wave's anchor."""

from __future__ import annotations

import numpy as np

from taichi_shock.physics.coupled_gas.fluxes import Inflow, ParticleFluxes
from taichi_shock.physics.coupled_gas.steady import THERMAL_METHODS, GasProfile, solve_profile


# ----------------------------------------------------------------------------- fixed point
def jump_point(x, u, u0: float, fraction: float) -> float | None:
    """x where the velocity profile ``u`` (on ``x``) has made ``fraction`` of its fall from
    ``u0`` to its last value: the first downward crossing, linear between the nodes; None
    when the profile does not fall or never crosses it (the fixed point's anchor)."""
    x, u = np.asarray(x), np.asarray(u)
    uo = u[-1]
    s = u - (u0 + fraction * (uo - u0))
    idx = np.nonzero((s[:-1] > 0.0) & (s[1:] <= 0.0))[0]
    if uo >= u0 or len(idx) == 0:
        return None
    j = idx[0]
    return float(x[j] + s[j] / (s[j] - s[j + 1]) * (x[j + 1] - x[j]))


class CoupledGas:
    """Fixed-point driver for the two-way coupled steady gas (module docstring).

    ``x``: slab centres. The profile starts as the paper's frozen step
    (:meth:`GasProfile.frozen`). ``coupled=False`` keeps that step for good (``update`` returns
    0 and changes nothing). ``anchor``: "half_jump" (default at M_g0 = 1) or None.
    ``mass_consistent`` (default): each update's fluxes are first rescaled to the inflow's
    particle mass flux (:meth:`ParticleFluxes.mass_consistent`); False takes them as measured.
    """

    def __init__(self, inflow: Inflow, x, omega: float = 0.5, tol: float = 1e-4,
                 coupled: bool = True, anchor: str | None = "half_jump",
                 anchor_fraction: float = 0.5, heat_transfer: bool = True,
                 thermal_method: str = "lsoda", mass_consistent: bool = True):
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
        self.mass_consistent = bool(mass_consistent)
        self.profile = GasProfile.frozen(inflow, self.x)
        self.fluxes: ParticleFluxes | None = None
        self.history: list[float] = []
        self.shifts: list[float] = []

    @property
    def converged(self) -> bool:
        return bool(self.history) and self.history[-1] < self.tol

    def _half_jump_x(self, prof: GasProfile) -> float | None:
        return jump_point(prof.x, prof.u, self.inflow.u0, self.anchor_fraction)

    def _anchored(self, fluxes: ParticleFluxes) -> tuple[ParticleFluxes, GasProfile, float]:
        """(fluxes, their gas, the anchor shift): solved, then shifted so that the anchor
        point is at x = 0 (at M_g0 = 1) and solved again."""
        prof = self._solve(fluxes)
        shift = 0.0
        if self.anchor == "half_jump":
            xh = self._half_jump_x(prof)
            if xh is not None and abs(xh) > 1e-12:
                shift = xh
                fluxes = fluxes.shifted(shift, self.inflow)
                prof = self._solve(fluxes)
        return fluxes, prof, shift

    def noise_floor(self, first: ParticleFluxes, second: ParticleFluxes) -> float:
        """The residual that the particles' sampling noise alone gives an update, from the
        two halves of one window's samples (``first``, ``second``).

        Each half's gas is solved and anchored as an update's; d = max_j |u_j^a - u_j^b| /
        |u_j^b| estimates the spread of a half window's gas, so a whole window's is about
        d / 2 and an update's residual at the fixed point about omega sqrt(2 / (2 - omega))
        d / 2 (the new window's noise against the stored fluxes', which average
        omega / (2 - omega) as many windows). A drift of the gas within the window adds to
        d as it adds to the residual."""
        if self.mass_consistent:
            first = first.mass_consistent(self.inflow)
            second = second.mass_consistent(self.inflow)
        ua, ub = self._anchored(first)[1].u, self._anchored(second)[1].u
        d = float(np.max(np.abs(ua - ub) / np.abs(ub)))
        w = self.omega
        return w * np.sqrt(2.0 / (2.0 - w)) * 0.5 * d

    def update(self, particle_fluxes: ParticleFluxes) -> float:
        """One under-relaxed step with the particles' slab fluxes; returns the residual."""
        if not self.coupled:
            self.history.append(0.0)
            self.shifts.append(0.0)
            return 0.0
        if not np.allclose(particle_fluxes.x, self.x):
            raise ValueError("particle fluxes are not on this profile's slab centres")
        if self.mass_consistent:
            particle_fluxes = particle_fluxes.mass_consistent(self.inflow)
        stored = (particle_fluxes if self.fluxes is None
                  else self.fluxes.blend(particle_fluxes, self.omega))
        stored, prof, shift = self._anchored(stored)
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
                "mass_consistent": self.mass_consistent,
                "profile": self.profile.to_dict(),
                "fluxes": None if self.fluxes is None else self.fluxes.to_dict(),
                "history": list(self.history), "shifts": list(self.shifts)}

    @classmethod
    def from_dict(cls, d: dict) -> CoupledGas:
        obj = cls(Inflow(**d["inflow"]), d["x"], omega=d["omega"], tol=d["tol"],
                  coupled=d["coupled"], anchor=d["anchor"],
                  anchor_fraction=d["anchor_fraction"], heat_transfer=d["heat_transfer"],
                  thermal_method=d.get("thermal_method", "lsoda"),
                  mass_consistent=d.get("mass_consistent", False))
        obj.profile = GasProfile.from_dict(d["profile"])
        obj.fluxes = None if d["fluxes"] is None else ParticleFluxes.from_dict(d["fluxes"])
        obj.history = list(d["history"])
        obj.shifts = list(d["shifts"])
        return obj
