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
    M_g = (1 - phi) rho u^2 + p                       momentum flux (p on the whole plane)
    E_g = G (h + u^2/2),  h = gamma/(gamma - 1) p/rho             energy flux

invariants (inflow at x = x_in: gas u0 = M_g0, rho0 = 1, p0 = 1/gamma; particles at u0,
phi0, T_p = T0 = 1, no fluctuations)
    G + P                   = (1 - phi0) u0 + rho_p phi0 u0
    M_g + M_p               = [(1 - phi0) + rho_p phi0] u0^2 + p0
    E_g + E_p               = (1 - phi0) u0 (h0 + u0^2/2)
                              + rho_p phi0 u0 (e_p0 + u0^2/2) + p0 phi0 u0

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
with statistical noise needs tol above its noise, e.g. 1e-3). ``noise_floor`` gives the
residual that sampling noise alone sets, from two independent halves of a window's fluxes.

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

from taichi_shock.physics.coupled_gas.fixed_point import CoupledGas
from taichi_shock.physics.coupled_gas.fluxes import (
    DEFAULT_PRANDTL,
    RANZ_MARSHALL,
    Inflow,
    ParticleFluxes,
    particle_slab_fluxes,
    slab_contact_fluxes,
    slab_edges,
)
from taichi_shock.physics.coupled_gas.steady import (
    THERMAL_METHODS,
    Equilibrium,
    GasProfile,
    equilibrium,
    gas_roots,
    gas_state,
    mixture_fluxes,
    normal_shock,
    ranz_marshall,
    solve_profile,
    thermal_rate,
)
from taichi_shock.physics.coupled_gas.toy_model import relaxing_particle_fluxes

__all__ = ["CoupledGas", "Equilibrium", "GasProfile", "Inflow", "ParticleFluxes",
           "equilibrium", "gas_roots", "gas_state", "mixture_fluxes", "normal_shock",
           "particle_slab_fluxes", "ranz_marshall", "relaxing_particle_fluxes",
           "slab_contact_fluxes", "slab_edges",
           "solve_profile", "thermal_rate", "THERMAL_METHODS", "DEFAULT_PRANDTL",
           "RANZ_MARSHALL"]
