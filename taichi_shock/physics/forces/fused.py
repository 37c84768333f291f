"""All enabled gas forces in ONE kernel launch per step (what :meth:`GasForces.apply` runs).

Two forms of the same launch, both calling the per-particle ``@ti.func`` bodies of the
per-force kernels (``add_quasi_steady``, ``add_pressure_gradient``, ``add_inviscid_unsteady``,
in that order, so ``force`` ends up as ``((f_contact + f_qs) + f_pg) + f_iu``):

- **single pass** (the default): one loop over the particles doing the three
  laws for each. The pass is bound by memory traffic, and the three loops below stream
  position, velocity and force three times. Under Taichi's fast math the compiler may share
  and reassociate subexpressions across the laws, so this equals the separate kernels to
  rounding (1-ulp differences), not bitwise; tests/test_fused_forces.py checks both forms.
- **one loop per law** (``single_pass=False``): each loop is its own offloaded
  task, compiled as in its own kernel, so the result is bitwise that of the three separate
  launches.

The coupled gas (:class:`~taichi_shock.physics.forces.gas.GasTable`, ``table``) is a
compile-time switch too: without a table the kernel compiles exactly the frozen gas's code;
with one each law reads the local gas state from the table (``add_*_coupled``; the
inviscid-unsteady law only takes the jump state, :func:`.inviscid_unsteady.jump_state`).

Disabled forces are compiled out (``ti.static``). Either way the kernel also counts the active
slots of ``[0, n)`` and returns that count: the simulation's ledger check uses it instead of a
separate counting launch (the count is still made from the ``active`` flags, at every step).
"""

import taichi as ti

from taichi_shock.physics.forces.gas import GasConstants
from taichi_shock.physics.forces.inviscid_unsteady import (
    PREFACTOR,
    add_inviscid_unsteady,
    jump_state,
    kernel_step_factors,
)
from taichi_shock.physics.forces.pressure_gradient import (
    add_pressure_gradient,
    add_pressure_gradient_coupled,
)
from taichi_shock.physics.forces.quasi_steady import (
    UNSET_PHI_MODES,
    add_quasi_steady,
    add_quasi_steady_coupled,
)


@ti.data_oriented
class FusedGasForces:
    """One launch: f_qs, f_pg, f_iu (those enabled) added to ``state.force``, components
    written when ``state.force_components``, iu history advanced by one step of ``dt``."""

    def __init__(self, gas: GasConstants, dt: float, *, quasi_steady: bool = True,
                 pressure_gradient: bool = True, inviscid_unsteady: bool = True,
                 unset_phi_v: str = "continuity", table=None):
        if unset_phi_v not in UNSET_PHI_MODES:
            raise ValueError(f"unset_phi_v must be one of {UNSET_PHI_MODES}, got {unset_phi_v!r}")
        self.gas = gas
        self.dt = float(dt)
        self.enabled = (bool(quasi_steady), bool(pressure_gradient), bool(inviscid_unsteady))
        self._mode = UNSET_PHI_MODES.index(unset_phi_v)
        self.factors = kernel_step_factors(gas.kernel_rate, self.dt)
        self.table = table  # a GasTable: the coupled gas; None: the paper's frozen gas
        self._args = None  # the in-pass form's arguments (a field), made by in_pass()
        self._frozen = table is None
        self._args_for = -1  # the table uploads the field holds (-1: not written yet)

    # ------------------------------------------------------------ in another kernel's pass
    ARGS = ("u0", "u1", "rho0", "rho1", "p0", "p1", "rho_p", "nu_g", "phi0", "pref",
            "inv_dt", "er", "ei", "cr", "ci", "ju", "jr", "blend", "post_u", "post_rho", "dp")
    """The runtime arguments of :meth:`particle`, in the order of its argument field."""

    def in_pass(self, dtype) -> "FusedGasForces":
        """Make the argument field :meth:`particle` reads (the scalars :meth:`apply` passes
        as kernel arguments); returns self. Another kernel (the contact pass,
        :class:`~taichi_shock.engine.contacts.ContactForces`) then calls :meth:`particle`
        for each slot after storing its contact force, and :meth:`sync` before each launch."""
        if self._args is None:
            self._args = ti.field(dtype, len(self.ARGS))
            self._np_dtype = "float64" if dtype == ti.f64 else "float32"
        self.sync()
        return self

    def _arg_values(self) -> list[float]:
        g = self.gas
        er, ei, cr, ci = self.factors
        ju, jr = jump_state(g, self.table)
        t = self.table
        blend, post, dp = (1, (g.u1, g.rho1), 0.0) if t is None else (t.blend, t.post, t.dp)
        return [g.u0, g.u1, g.rho0, g.rho1, g.p0, g.p1, g.rho_p, g.nu_g, g.phi0,
                PREFACTOR / g.rho_p, 1.0 / self.dt, er, ei, cr, ci, ju, jr, float(blend),
                post[0], post[1], dp]

    def sync(self) -> None:
        """Copy the arguments to the field when they changed (a coupled gas table upload);
        a no-op otherwise (no device transfer on most steps)."""
        uploads = 0 if self.table is None else self.table.uploads
        if self._args is None or self._args_for == uploads:
            return
        import numpy as np

        self._args.from_numpy(np.array(self._arg_values(), dtype=self._np_dtype))
        self._args_for = uploads

    @ti.func
    def particle(self, state: ti.template(), i):
        """:meth:`laws` for active slot ``i`` (its contact force already in
        ``state.force[i]``), its scalars read from the argument field."""
        a = ti.static(self._args)  # the order of ARGS
        self.laws(state, i, a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10],
                  a[11], a[12], a[13], a[14], a[15], a[16], ti.cast(a[17], ti.i32), a[18],
                  a[19], a[20])

    @ti.func
    def laws(self, state: ti.template(), i, u0, u1, rho0, rho1, p0, p1, rho_p, nu_g, phi0,
             pref, inv_dt, er, ei, cr, ci, ju, jr, blend, post_u, post_rho, dp):
        """The enabled laws for active slot ``i``, in the order f_qs, f_pg, f_iu: the frozen
        gas's (which leave the coupled scalars ju ... dp unused) or, with a table, the
        coupled ones (which leave rho1, p0, p1 unused). The one per-particle body of the
        single pass of :meth:`_apply` and :meth:`_apply_coupled` and of :meth:`particle`."""
        qs, pg, iu = ti.static(self.enabled)
        mode = ti.static(self._mode)
        if ti.static(self._frozen):
            if ti.static(qs):
                add_quasi_steady(state, i, u0, u1, rho0, rho1, rho_p, nu_g, phi0, mode)
            if ti.static(pg):
                add_pressure_gradient(state, i, p0, p1, rho_p)
            if ti.static(iu):
                add_inviscid_unsteady(state, i, u0, u1, rho0, rho1, pref, inv_dt, er, ei, cr,
                                      ci)
        else:
            if ti.static(qs):
                add_quasi_steady_coupled(state, i, self.table, u0, u1, rho0, rho_p, nu_g,
                                         phi0, mode, blend, post_u, post_rho)
            if ti.static(pg):
                add_pressure_gradient_coupled(state, i, self.table, rho_p, blend, dp)
            if ti.static(iu):
                add_inviscid_unsteady(state, i, u0, ju, rho0, jr, pref, inv_dt, er, ei, cr,
                                      ci)

    def apply(self, state, single_pass: bool = True) -> int:
        """Add the enabled forces; returns the number of active slots in [0, state.n).
        ``single_pass``: the three laws in one loop over the particles (default); False:
        one loop per law, bitwise the per-force kernels."""
        if state.n == 0:
            return 0
        g = self.gas
        er, ei, cr, ci = self.factors
        qs, pg, iu = self.enabled
        if self.table is None:
            return int(self._apply(state, state.n, g.u0, g.u1, g.rho0, g.rho1, g.p0, g.p1,
                                   g.rho_p, g.nu_g, g.phi0, PREFACTOR / g.rho_p, 1.0 / self.dt,
                                   er, ei, cr, ci, qs, pg, iu, self._mode, bool(single_pass)))
        t = self.table
        ju, jr = jump_state(g, t)  # the inviscid-unsteady law's
        return int(self._apply_coupled(state, t, state.n, g.u0, g.u1, g.rho0, ju, jr,
                                       g.rho_p, g.nu_g, g.phi0, PREFACTOR / g.rho_p,
                                       1.0 / self.dt, er, ei, cr, ci, t.blend, t.post[0],
                                       t.post[1], t.dp, qs, pg, iu, self._mode,
                                       bool(single_pass)))

    @ti.kernel
    def _apply_coupled(self, state: ti.template(), table: ti.template(), n: ti.i32, u0: float,
                       u1: float, rho0: float, ju: float, jr: float, rho_p: float,
                       nu_g: float, phi0: float, pref: float, inv_dt: float, er: float,
                       ei: float, cr: float, ci: float, blend: ti.i32, post_u: float,
                       post_rho: float, dp: float, qs: ti.template(), pg: ti.template(),
                       iu: ti.template(), mode: ti.template(), single: ti.template()) -> ti.i32:
        """:meth:`_apply` in the coupled gas (same structure, the ``*_coupled`` laws)."""
        count = 0
        if ti.static(single):
            for i in range(n):
                if state.active[i] == 1:
                    count += 1
                    self.laws(state, i, u0, u1, rho0, 0.0, 0.0, 0.0, rho_p, nu_g, phi0, pref,
                              inv_dt, er, ei, cr, ci, ju, jr, blend, post_u, post_rho, dp)
        if ti.static(not single and qs):
            for i in range(n):
                if state.active[i] == 1:
                    count += 1
                    add_quasi_steady_coupled(state, i, table, u0, u1, rho0, rho_p, nu_g, phi0,
                                             mode, blend, post_u, post_rho)
        if ti.static(not single and pg):
            for i in range(n):
                if state.active[i] == 1:
                    if ti.static(not qs):
                        count += 1
                    add_pressure_gradient_coupled(state, i, table, rho_p, blend, dp)
        if ti.static(not single and iu):
            for i in range(n):
                if state.active[i] == 1:
                    if ti.static(not (qs or pg)):
                        count += 1
                    add_inviscid_unsteady(state, i, u0, ju, rho0, jr, pref, inv_dt, er, ei,
                                          cr, ci)
        if ti.static(not single and not (qs or pg or iu)):
            for i in range(n):
                count += state.active[i]
        return count

    @ti.kernel
    def _apply(self, state: ti.template(), n: ti.i32, u0: float, u1: float, rho0: float,
               rho1: float, p0: float, p1: float, rho_p: float, nu_g: float, phi0: float,
               pref: float, inv_dt: float, er: float, ei: float, cr: float, ci: float,
               qs: ti.template(), pg: ti.template(), iu: ti.template(),
               mode: ti.template(), single: ti.template()) -> ti.i32:
        count = 0  # active slots, counted in the first loop (no extra task)
        if ti.static(single):
            # One pass: each particle's state is read once for the three laws (the loops
            # below stream position, velocity and force three times; the pass is bound by
            # memory traffic). Same laws, same order of the additions to ``force``; the
            # compiler may share subexpressions across them (fast math), so the result
            # equals the per-force kernels to rounding, not bitwise.
            for i in range(n):
                if state.active[i] == 1:
                    count += 1
                    self.laws(state, i, u0, u1, rho0, rho1, p0, p1, rho_p, nu_g, phi0, pref,
                              inv_dt, er, ei, cr, ci, u1, rho1, 1, 0.0, 0.0, 0.0)
        # Otherwise one top-level loop per force: each is its own offloaded task (compiled on
        # its own, exactly as the per-force kernel's loop), all in one launch: bitwise the
        # separate kernels (seen with the single pass: 1-ulp differences in f_pg, f_iu and
        # the iu history).
        if ti.static(not single and qs):  # the loop of QuasiSteadyDrag._add
            for i in range(n):
                if state.active[i] == 1:
                    count += 1
                    add_quasi_steady(state, i, u0, u1, rho0, rho1, rho_p, nu_g, phi0, mode)
        if ti.static(not single and pg):  # the loop of PressureGradientForce._add
            for i in range(n):
                if state.active[i] == 1:
                    if ti.static(not qs):
                        count += 1
                    add_pressure_gradient(state, i, p0, p1, rho_p)
        if ti.static(not single and iu):  # the loop of InviscidUnsteadyForce._add
            for i in range(n):
                if state.active[i] == 1:
                    if ti.static(not (qs or pg)):
                        count += 1
                    add_inviscid_unsteady(state, i, u0, u1, rho0, rho1, pref, inv_dt, er, ei,
                                          cr, ci)
        if ti.static(not single and not (qs or pg or iu)):
            for i in range(n):
                count += state.active[i]
        return count


__all__ = ["FusedGasForces"]
