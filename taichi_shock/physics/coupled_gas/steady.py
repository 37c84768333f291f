"""The steady coupled gas: its state at each slab from the flux invariants, the equilibrium."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from taichi_shock.physics.coupled_gas.fluxes import Inflow, ParticleFluxes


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
    g, u0 = inflow.gamma, inflow.u0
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
        post = dict(zip(("u", "rho", "p"), self.post, strict=True))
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
                for o, r in zip(out, res[:4], strict=False):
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
    res = [local(xi, ti) for xi, ti in zip(x, tp, strict=True)]
    u = np.array([r[1] for r in res])
    rho = np.array([r[2] for r in res])
    p = np.array([r[3] for r in res])
    T = np.array([r[4] for r in res])
    choked = np.array([r[5] for r in res])
    return u, rho, p, T, tp, choked
