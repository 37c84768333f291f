"""Gas-particle forces of the point-particle model (paper section II D; docs/model.md).

One module per force, each a scalar law in plain arithmetic (``@ti.func``), its NumPy twin and a
kernel class that maps it over a :class:`~taichi_shock.engine.state.ParticleState`:

- :mod:`.quasi_steady`       :class:`QuasiSteadyDrag`        (eqs 11-13, 18)
- :mod:`.pressure_gradient`  :class:`PressureGradientForce`  (eqs 10, 19)
- :mod:`.inviscid_unsteady`  :class:`InviscidUnsteadyForce`  (eqs 15, 16, 20; recursive history)
- :mod:`.gas`                psi, surface-averaged slips shared by the three
- :mod:`.rowe_power`         Re^0.687 of Rowe's correction from tables (a third of ``pow``)

:class:`GasForces` is what the simulation builds (docs/architecture.md, "One step": the
simulation runs its laws inside the contact pass, ``GasForces.fused.particle``; ``apply`` is
the same laws as a launch of their own, the reference ``Simulation(fused=False)`` takes):

    gas = GasForces(state, params, scene.forces)     # params = nondimensionalize(scene)
    gas.prime()                                      # once, after the initial fill
    ...each step, after contact forces were written to state.force:
    gas.apply()                                      # force += f_qs + f_pg + f_iu

``apply()`` is ONE kernel launch (:mod:`.fused`) making one pass over the particles with the
same laws as the per-force kernels: equal to running them one after the other
(``apply_separate()``, kept for tests and diagnostics) to rounding, and bitwise with
``apply(single_pass=False)``; it returns the active count the simulation's ledger check uses.

The viscous-unsteady (Basset) force is neglected, as in the paper. See docs/model.md.
"""

from taichi_shock.physics.forces.fused import FusedGasForces
from taichi_shock.physics.forces.gas import GasConstants, GasTable
from taichi_shock.physics.forces.inviscid_unsteady import InviscidUnsteadyForce
from taichi_shock.physics.forces.pressure_gradient import PressureGradientForce
from taichi_shock.physics.forces.quasi_steady import UNSET_PHI_MODES, QuasiSteadyDrag
from taichi_shock.running.scene import ForcesConfig


class GasForces:
    """The enabled gas forces of a scene, applied to one ParticleState.

    ``apply()`` ADDS the forces to ``state.force`` (engine units: force = acceleration) for the
    active slots of [0, state.n), fills ``f_qs``/``f_pg``/``f_iu`` when
    ``state.force_components`` (disabled forces leave theirs at 0) and advances each particle's
    inviscid-unsteady history (``iu_history``, ``iu_psi``) by one step of ``params.dt``.

    It reads ``position`` (x only), ``velocity`` (the half-step velocity of velocity Verlet when
    called between the drift and the second half-kick), ``phi_v`` and ``active``. Call it exactly
    once per step; the history assumes consecutive calls are ``params.dt`` apart.

    ``unset_phi_v`` says what a particle whose ``phi_v`` is 0 (Voronoi not computed yet) is
    given: see :data:`~taichi_shock.physics.forces.quasi_steady.UNSET_PHI_MODES` (default
    ``continuity``: phi0 upstream, phi0 u0 / v_x downstream, capped at phie).

    ``table``: a :class:`~taichi_shock.physics.forces.gas.GasTable` for the two-way coupled
    gas (``gas.model = "coupled"``; the kernels read the local gas state from it, see
    docs/model.md); None (the default) is the paper's frozen gas, compiled as without it.
    """

    def __init__(self, state, params, config: ForcesConfig | None = None, *,
                 unset_phi_v: str = "continuity", table: GasTable | None = None):
        config = ForcesConfig() if config is None else config
        if unset_phi_v not in UNSET_PHI_MODES:
            raise ValueError(f"unset_phi_v must be one of {UNSET_PHI_MODES}, got {unset_phi_v!r}")
        self.state = state
        self.params = params
        self.config = config
        self.constants = GasConstants.from_params(params)
        self.dt = float(params.dt)
        self.table = table
        self.quasi_steady = (QuasiSteadyDrag(self.constants, unset_phi_v, table=table)
                             if config.quasi_steady else None)
        self.pressure_gradient = (PressureGradientForce(self.constants, table=table)
                                  if config.pressure_gradient else None)
        self.inviscid_unsteady = (InviscidUnsteadyForce(self.constants, self.dt, table=table)
                                  if config.inviscid_unsteady else None)
        self.fused = FusedGasForces(
            self.constants, self.dt, quasi_steady=config.quasi_steady,
            pressure_gradient=config.pressure_gradient,
            inviscid_unsteady=config.inviscid_unsteady, unset_phi_v=unset_phi_v, table=table)
        if state.force_components:
            # Components of disabled forces stay zero (enabled ones are rewritten every step).
            for f in (state.f_qs, state.f_pg, state.f_iu):
                f.fill(0.0)

    @property
    def forces(self) -> list:
        """The enabled force objects, in the order they are applied."""
        return [f for f in (self.quasi_steady, self.pressure_gradient, self.inviscid_unsteady)
                if f is not None]

    def apply(self, single_pass: bool = True) -> int:
        """Add the enabled gas forces to ``state.force``; advance the iu history one step.

        One kernel launch for all enabled forces, one pass over the particles (equal to the
        per-force kernels to rounding; ``single_pass=False``: one loop per force in the
        launch, bitwise equal to them). Returns the number of active slots in
        ``[0, state.n)``, counted from the ``active`` flags by that same kernel (the
        simulation's per-step ledger check uses it; no extra launch)."""
        return self.fused.apply(self.state, single_pass)

    def apply_separate(self) -> None:
        """As :meth:`apply` with one kernel per force (the reference the fused kernel is
        tested against, bitwise)."""
        for f in self.forces:
            f.add_to(self.state)

    def prime(self, start: int = 0, stop: int | None = None) -> None:
        """Start the iu history of slots [start, stop) at the current positions (J = 0).

        Call after placing particles anywhere but upstream of the shock (the initial fill);
        inserted upstream particles need nothing."""
        if self.inviscid_unsteady is not None:
            self.inviscid_unsteady.prime(self.state, start, stop)


__all__ = ["GasForces", "FusedGasForces", "GasConstants", "GasTable", "QuasiSteadyDrag",
           "PressureGradientForce", "InviscidUnsteadyForce", "UNSET_PHI_MODES"]
