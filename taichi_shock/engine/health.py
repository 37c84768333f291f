"""The run's health check: a cheap device-side test that the particle state is still sane.

Every few steps (:class:`~taichi_shock.running.simulation.Simulation` evaluates it every
``HealthCheck.EVERY`` steps and on every step an observer runs, so nothing is ever
sampled, snapshotted or checkpointed from a state that fails it) one kernel reduces over
the active particles:

* the lowest slot whose position or velocity is not finite (tested on the bits of the
  exponent, which fast math cannot optimise away, unlike ``x != x``);
* the largest speed among the finite particles (for the diagnosis);
* the largest contact overlap met in any force evaluation since the last check: the
  contact pass's own running maximum (``ContactForces(track_overlap=True)``), read and
  reset in the same launch.

The host reads the three numbers once per check (one synchronisation every few steps, no
per-step sync). A state fails when a position or velocity is not finite, or when the
overlap exceeds the scene's ``numerics.max_overlap_d`` (default
:data:`DEFAULT_MAX_OVERLAP_D`): a contact that deep was under-resolved by the time step
(the step was chosen for the Hertz contact time at ``numerics.impact_speed_m_s``, and the
impacts met are faster), or the particles are too soft for the soft-sphere model.

Overlaps normal runs reach (f64, largest seen by the check): the default scene 0.033 d over
its whole run; the reduced paper scenes over their first 6000 steps (the shock forms and
the bed compacts): case 1 e = 0.4 0.024 d and e = 1.0 0.063 d, case 2 e = 0.4 0.011 d and
e = 1.0 0.016 d, case 3 e = 0.4 0.015 d. The Hertz peak overlap of a head-on impact at the
design speed u0 - u1 (282 m/s for the paper's particles) is 0.093 d. The limit, 0.2 d, is
3x the largest seen and takes a head-on impact at 2.6x the design speed (overlap ~ v^0.8,
above 2 a0: faster than any two particles of these flows meet); a time step 50x too large
passes it at the first check (overlaps of 0.7 d and more, then non-finite values).

Cost: one launch returning three numbers per check; on the small default scene (~1200
particles, where launches dominate a step) the check and the overlap tracking together
made the mean step 0.5-3 % slower (interleaved steps of two identical simulations, one
and two threads), less on larger scenes.
"""


import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

DEFAULT_MAX_OVERLAP_D = 0.2
"""Largest contact overlap (in d) a healthy run may reach (see the module docstring)."""

STEPS_PER_CONTACT_MIN = 5.0
"""A Hertz contact resolved by fewer time steps than this is called under-resolved in the
diagnosis (the scene validation allows dt up to 0.2 t_c: five steps a contact)."""


class SimulationHealthError(RuntimeError):
    """The particle state failed the health check; nothing was written from it.

    ``step``: the step whose state failed; ``pid``: the particle named (-1 when none could
    be named); ``kind``: ``"non-finite"`` or ``"overlap"``; ``value``: the overlap in d
    (overlap) or NaN; ``cause``: the likely cause, in words."""

    def __init__(self, step: int, pid: int, kind: str, value: float, detail: str, cause: str):
        self.step = int(step)
        self.pid = int(pid)
        self.kind = kind
        self.value = float(value)
        self.detail = detail
        self.cause = cause
        who = f"particle id {self.pid}" if self.pid >= 0 else "a particle"
        super().__init__(f"step {self.step}: {who}: {detail}; likely cause: {cause}")

    def as_dict(self) -> dict:
        return {"step": self.step, "pid": self.pid, "kind": self.kind,
                "value": None if math.isnan(self.value) else self.value,
                "detail": self.detail, "cause": self.cause}


@dataclass
class HealthReport:
    """What one check measured."""

    step: int
    bad_slot: int  # lowest slot with a non-finite position or velocity; -1: none
    max_overlap: float  # largest overlap met since the previous check (d)
    max_speed: float  # largest speed of a finite particle now


@ti.data_oriented
class HealthCheck:
    """One reduction kernel over the active slots of ``state``; ``overlap_seen`` is the
    contact pass's running maximum overlap (a 0-d field, reset by each check), or None."""

    EVERY = 16
    """Steps between checks (besides those on which an observer runs)."""

    def __init__(self, state, overlap_seen=None):
        self.state = state
        self.overlap_seen = overlap_seen
        self.tracks_overlap = overlap_seen is not None
        self.bad = ti.field(ti.i32, ())
        self.values = ti.field(state.dtype, 2)  # (overlap seen, largest speed)
        self.checks = 0
        self.last: HealthReport | None = None

    @ti.func
    def _finite(self, v):
        ok = True
        for c in ti.static(range(3)):
            if ti.static(self.state.dtype == ti.f64):
                b = ti.bit_cast(v[c], ti.u64)
                if (b >> ti.u64(52)) & ti.u64(0x7FF) == ti.u64(0x7FF):
                    ok = False
            else:
                b = ti.bit_cast(v[c], ti.u32)
                if (b >> ti.u32(23)) & ti.u32(0xFF) == ti.u32(0xFF):
                    ok = False
        return ok

    @ti.kernel
    def _scan(self, n: ti.i32) -> ti.types.vector(3, ti.f64):
        """(lowest bad slot or n, overlap seen, largest speed): one launch, one sync."""
        self.bad[None] = n
        self.values[1] = 0.0
        if ti.static(self.tracks_overlap):
            self.values[0] = self.overlap_seen[None]
            self.overlap_seen[None] = 0.0
        for i in range(n):
            if self.state.active[i] == 1:
                x = self.state.position[i]
                v = self.state.velocity[i]
                if self._finite(x) and self._finite(v):
                    ti.atomic_max(self.values[1], v.norm())
                else:
                    ti.atomic_min(self.bad[None], i)
        return ti.Vector([ti.cast(self.bad[None], ti.f64), ti.cast(self.values[0], ti.f64),
                          ti.cast(self.values[1], ti.f64)])

    def check(self, step: int) -> HealthReport:
        """Measure the state now (see the module docstring)."""
        n = self.state.n
        bad, overlap, speed = (int(round(c)) if k == 0 else float(c)
                               for k, c in enumerate(self._scan(n))) if n > 0 else (0, 0.0, 0.0)
        self.checks += 1
        return HealthReport(step=int(step), bad_slot=bad if bad < n else -1,
                            max_overlap=overlap if self.tracks_overlap else 0.0,
                            max_speed=speed)


def hertz_impact_speed(overlap: float, contact) -> float:
    """The head-on impact speed whose elastic Hertz peak overlap is ``overlap``:
    m* v^2 / 2 = (8/15) Y* sqrt(R*) delta^(5/2) (``contact``: a HertzContact)."""
    if not overlap > 0 or not math.isfinite(overlap):
        return float("nan")
    return math.sqrt(16.0 * contact.y_eff * math.sqrt(contact.r_eff) * overlap**2.5
                     / (15.0 * contact.m_eff))


def worst_overlap_pair(position: np.ndarray, pid: np.ndarray, width: float,
                       contact_distance: float = 1.0) -> tuple[int, float]:
    """(pid, overlap) of a particle in the deepest contact now (host-side, for the
    diagnosis only; y and z periodic with period ``width``); (-1, 0) without contacts."""
    from scipy.spatial import cKDTree

    pos = np.asarray(position, dtype=np.float64)
    ok = np.isfinite(pos).all(axis=1)
    pos, pid = pos[ok], np.asarray(pid)[ok]
    if len(pos) < 2:
        return -1, 0.0
    q = pos.copy()
    q[:, 0] -= q[:, 0].min()
    span = float(q[:, 0].max()) + 2.0 * contact_distance + 1.0
    q[:, 1:] = np.mod(q[:, 1:] + width / 2.0, width)
    q[:, 1:] = np.where(q[:, 1:] >= width, 0.0, q[:, 1:])
    try:
        tree = cKDTree(q, boxsize=[span, width, width])
    except ValueError:  # positions too far out for a periodic tree
        return -1, 0.0
    pairs = tree.query_pairs(contact_distance, output_type="ndarray")
    if len(pairs) == 0:
        return -1, 0.0
    d = q[pairs[:, 0]] - q[pairs[:, 1]]
    d[:, 1:] -= width * np.round(d[:, 1:] / width)
    overlap = contact_distance - np.linalg.norm(d, axis=1)
    k = int(np.argmax(overlap))
    return int(pid[pairs[k, 0]]), float(overlap[k])
