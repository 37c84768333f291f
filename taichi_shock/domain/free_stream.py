"""The open boundaries driven without forces: a validation driver for the inflow's material.

Every particle drifts at its velocity (u0), then the boundary step of ``Simulation.step``
(removal, insertion, compaction, ledger check) runs exactly as in the simulation: a pure
advection of the inserted material through ``[x_in, x_out]`` (tests,
tools/upstream_structure.py).
"""

import numpy as np
import taichi as ti

from taichi_shock.domain.inflow import InflowInserter
from taichi_shock.domain.ledger import ParticleLedger
from taichi_shock.domain.outflow import OutflowRemover

__all__ = ["ForceFreeStream"]


@ti.kernel
def _drift(pos: ti.template(), vel: ti.template(), active: ti.template(), n: ti.i32,
           dt: ti.f64):
    for i in range(n):
        if active[i] == 1:
            pos[i] += ti.cast(dt * vel[i], pos.dtype)


@ti.kernel
def _count_between(pos: ti.template(), active: ti.template(), n: ti.i32, lo: ti.f64,
                   hi: ti.f64) -> ti.i32:
    c = 0
    for i in range(n):
        x = ti.cast(pos[i][0], ti.f64)
        if active[i] == 1 and x >= lo and x <= hi:
            c += 1
    return c


class ForceFreeStream:
    """The open boundaries driven without forces: every particle drifts at its velocity (u0),
    then step 2 of ``Simulation.step`` (removal, insertion, compaction, ledger check) runs
    exactly as in the simulation. A pure advection of the inserted material through
    ``[x_in, x_out]``, for validating the inflow (tests, tools/upstream_structure.py)."""

    def __init__(self, state, inserter: InflowInserter, remover: OutflowRemover,
                 ledger: ParticleLedger | None = None):
        self.state, self.inflow, self.outflow = state, inserter, remover
        self.ledger = ledger or ParticleLedger()
        self.time = 0.0
        self.steps = 0

    def fill(self, x_hi: float | None = None) -> np.ndarray:
        """Initial fill over [x_in, x_hi] (default x_out); returns the positions."""
        x_hi = self.outflow.x_out if x_hi is None else x_hi
        pos, vel = self.inflow.initial_fill(self.inflow.x_in, x_hi)
        self.state.add(pos, vel)
        self.ledger.record_inserted(len(pos))
        self.ledger.check(self.state)
        return pos

    def step(self, dt: float) -> tuple[int, np.ndarray]:
        """One step; returns (deleted, inserted positions)."""
        s = self.state
        if s.n:
            _drift(s.position, s.velocity, s.active, s.n, float(dt))
        removed = self.outflow.apply(s)
        pos, vel = self.inflow.advance(dt, s)
        if removed:
            s.compact()
        if len(pos):
            s.add(pos, vel)
        self.ledger.record(inserted=len(pos), deleted=removed)
        self.ledger.check(s)
        self.time += dt
        self.steps += 1
        return removed, pos

    def count_in(self, lo: float, hi: float) -> int:
        """Active particles with lo <= x <= hi (a kernel, no transfer)."""
        s = self.state
        return int(_count_between(s.position, s.active, s.n, float(lo), float(hi))) if s.n else 0

    def positions(self) -> np.ndarray:
        """Active positions (host copy)."""
        s = self.state
        p = s.position.to_numpy()[: s.n]
        return p[s.active.to_numpy()[: s.n] == 1]
