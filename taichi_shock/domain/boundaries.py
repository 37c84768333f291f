"""Open boundaries of the shock-attached domain: inflow insertion, outflow deletion, ledger.

Geometry (engine units, d = 1): inflow plane ``x_in = -upstream_d``, outflow plane
``x_out = +downstream_d``, y and z periodic in [-W/2, W/2). Upstream of the shock every
particle moves rigidly at ``u0 e_x`` and none interacts, so the upstream structure is exactly
what the inserter makes.

* :class:`InflowInserter` keeps the material at the inflow plane an equilibrium hard-sphere
  fluid at phi0. Generated material extends upstream of ``x_in`` into a buffer; its upstream
  edge, the *frontier*, streams at u0 with the particles. Whenever the frontier passes
  ``x_in - margin`` the next batch (``batch_width`` long) is generated upstream of it, sampled
  conditioned on the particles within d of the frontier (read from the state), see
  :mod:`taichi_shock.domain.hard_spheres`. Particles therefore exist in ``[x_in - margin - batch_width,
  x_in)`` too (the buffer); only those in ``[x_in, x_out]`` belong to the statistics.
* :class:`OutflowRemover` marks particles past ``x_out`` inactive (one kernel launch over the
  slots per step); the caller compacts and invalidates neighbour lists.
* :class:`ParticleLedger` counts inserted and deleted particles and checks, at every step,
  that inserted - deleted equals the active particles in the state.

Per step, after the drift (docs/boundaries.md)::

    removed = outflow.apply(state)                 # marks x > x_out inactive, returns count
    pos, vel = inflow.advance(dt, state)           # reads only the slab at the frontier
    if removed: state.compact()
    if len(pos): state.add(pos, vel)
    if removed or len(pos): neighbour lists invalid
    ledger.record(inserted=len(pos), deleted=removed); ledger.check(state)
"""

import math
import time

import numpy as np
import taichi as ti

from taichi_shock.domain.hard_spheres import (
    MC_BACKENDS,
    SPHERE_VOLUME,
    cs_structure_factor_zero,
    sample_slab,
)
from taichi_shock.running.scene import MAX_INFLOW_PHI0

__all__ = ["InflowInserter", "OutflowRemover", "ParticleLedger", "LedgerError", "ForceFreeStream"]


# ---------------------------------------------------------------------------------------------
# kernels over state slots


@ti.kernel
def _gather_slab(pos: ti.template(), active: ti.template(), n: ti.i32, lo: ti.f64, hi: ti.f64,
                 out: ti.types.ndarray(), counter: ti.types.ndarray()):
    """Copy the positions of active particles with lo <= x <= hi into out (up to its rows);
    counter[0] receives how many there are."""
    for i in range(n):
        if active[i] == 1:
            x = ti.cast(pos[i][0], ti.f64)
            if x >= lo and x <= hi:
                k = ti.atomic_add(counter[0], 1)
                if k < out.shape[0]:
                    for c in ti.static(range(3)):
                        out[k, c] = pos[i][c]


@ti.kernel
def _mark_beyond(pos: ti.template(), active: ti.template(), n: ti.i32, x_cut: ti.f64) -> ti.i32:
    c = 0
    for i in range(n):
        if active[i] == 1 and ti.cast(pos[i][0], ti.f64) > x_cut:
            active[i] = 0
            c += 1
    return c


@ti.kernel
def _remove_beyond(pos: ti.template(), active: ti.template(), n: ti.i32, x_cut: ti.f64,
                   x_due: ti.f64) -> ti.i32:
    """If any active particle is beyond x_due, mark every one beyond x_cut inactive (as
    _mark_beyond); returns how many were marked. One launch: a parallel count, then (only
    when due, rarely) a serial marking pass."""
    due = 0
    for i in range(n):
        if active[i] == 1 and ti.cast(pos[i][0], ti.f64) > x_due:
            due += 1
    c = 0
    if due > 0:
        for i in range(n):
            if active[i] == 1 and ti.cast(pos[i][0], ti.f64) > x_cut:
                active[i] = 0
                c += 1
    return c


def gather_slab(state, lo: float, hi: float, capacity_hint: int = 256) -> np.ndarray:
    """Positions (k, 3) of the active particles with lo <= x <= hi, sorted (deterministic).

    Only this slab crosses to the host. The buffer grows (one retry) if the hint is short.
    """
    cap = max(16, int(capacity_hint))
    for _ in range(2):
        out = np.zeros((cap, 3), dtype=np.float64)
        counter = np.zeros(1, dtype=np.int32)
        if state.n:
            _gather_slab(state.position, state.active, state.n, float(lo), float(hi), out,
                         counter)
        k = int(counter[0])
        if k <= cap:
            p = out[:k]
            return p[np.lexsort((p[:, 2], p[:, 1], p[:, 0]))]
        cap = k
    raise RuntimeError("gather_slab: the slab changed between two passes")  # pragma: no cover


# ---------------------------------------------------------------------------------------------
# inflow


class InflowInserter:
    """Equilibrium hard-sphere fluid at phi0 streaming in at u0 through the inflow plane.

    Parameters (engine units): ``x_in`` inflow plane, ``width`` transverse period W,
    ``phi0`` volume fraction (0 < phi0 <= MAX_INFLOW_PHI0), ``u0`` inflow velocity (> 0),
    ``batch_width`` length of each generated batch, ``mc_sweeps`` Monte Carlo sweeps per
    batch, ``rng`` a ``numpy.random.Generator`` (or a seed). ``margin``: generated material
    always reaches at least this far upstream of ``x_in`` (so Voronoi cells at the inflow
    plane see their upstream neighbours). ``count_fluctuations``: batch counts fluctuate as in
    the equilibrium fluid (Var N = <N> S(0), Carnahan-Starling); False gives the mean count
    exactly (fractional remainder carried), which suppresses density fluctuations longer
    than a batch. ``mc_backend``: ``"numpy"`` (any arch) or ``"taichi"`` (one serial kernel,
    CPU runtime only; what :class:`~taichi_shock.running.simulation.Simulation` uses on the CPU), see
    :func:`~taichi_shock.domain.hard_spheres.mc_sweeps`.

    Particles the inserter has generated lie in ``[lowest_x, ...)`` with
    ``lowest_x = x_in - margin - batch_width`` (and ``frontier`` >= ``lowest_x`` is the
    current upstream edge of the material).
    """

    def __init__(self, x_in: float, width: float, phi0: float, u0: float,
                 batch_width: float = 5.0, mc_sweeps: int = 30, rng=None, *,
                 margin: float = 2.0, count_fluctuations: bool = True,
                 mc_backend: str = "numpy"):
        problems = []
        if not (0.0 < phi0 <= MAX_INFLOW_PHI0):
            problems.append(
                f"phi0 = {phi0} is outside (0, {MAX_INFLOW_PHI0}]: the inflow inserter makes "
                f"equilibrium hard-sphere fluids up to phi0 = {MAX_INFLOW_PHI0} (the sampling "
                "slows and the fluid approaches freezing beyond)")
        if not width >= 2.0 + 1e-5:
            problems.append(f"width = {width} d: the inflow inserter needs at least 2 d")
        if not u0 > 0.0:
            problems.append(f"u0 = {u0}: the inflow velocity must be positive")
        if not batch_width >= 1.0:
            problems.append(f"batch_width = {batch_width} d: at least 1 d")
        if mc_sweeps < 0:
            problems.append(f"mc_sweeps = {mc_sweeps}: must be >= 0")
        if not margin >= 0.0:
            problems.append(f"margin = {margin}: must be >= 0")
        if mc_backend not in MC_BACKENDS:
            problems.append(f"mc_backend = {mc_backend!r}: one of {MC_BACKENDS}")
        if problems:
            raise ValueError("InflowInserter: " + "; ".join(problems))
        self.x_in = float(x_in)
        self.width = float(width)
        self.phi0 = float(phi0)
        self.u0 = float(u0)
        self.batch_width = float(batch_width)
        self.mc_sweeps = int(mc_sweeps)
        self.margin = float(margin)
        self.count_fluctuations = bool(count_fluctuations)
        self.mc_backend = mc_backend
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.s0 = float(cs_structure_factor_zero(self.phi0))
        # mutable state (state_dict)
        self.frontier = self.x_in - self.margin  # upstream edge of the generated material
        self.has_material = False
        self.carry = 0.0  # fractional remainder of the particle count
        self.mc_step = 0.3  # tuned trial displacement (half-width), carried between batches
        self.batches = 0
        self.generated = 0
        self.seconds = 0.0
        self._layer = np.zeros((0, 3))  # last batch's upstream 1 d, x relative to the frontier

    # ------------------------------------------------------------------ geometry
    @property
    def lowest_x(self) -> float:
        """No generated particle is ever upstream of this plane."""
        return self.x_in - self.margin - self.batch_width

    @property
    def number_density(self) -> float:
        return self.phi0 / SPHERE_VOLUME

    def mean_count(self, length: float) -> float:
        """Mean number of particles in a slab of this length (full cross-section)."""
        return self.number_density * length * self.width**2

    # ------------------------------------------------------------------ batches
    def _draw_count(self, length: float) -> int:
        target = self.mean_count(length)
        if self.count_fluctuations:
            target += math.sqrt(target * self.s0) * self.rng.standard_normal()
        n = int(math.floor(self.carry + target))
        n = max(n, 0)
        self.carry = self.carry + target - n
        return n

    def _batch(self, x_hi: float, length: float, layer: np.ndarray | None,
               obstacles: np.ndarray | None) -> np.ndarray:
        """Generate one batch in [x_hi - length, x_hi); layer None = periodic (first batch)."""
        n = self._draw_count(length)
        pos, self.mc_step = sample_slab(
            n, x_hi - length, x_hi, self.width, layer, self.rng, self.mc_sweeps,
            step=self.mc_step, obstacles=obstacles, periodic=layer is None,
            backend=self.mc_backend)
        self.batches += 1
        self.generated += n
        x_lo = x_hi - length
        self._layer = pos[pos[:, 0] < x_lo + 1.0].copy()
        self._layer[:, 0] -= x_lo
        self.has_material = True
        return pos

    def _first_batch_width(self, total: float) -> tuple[float, int]:
        """Split ``total`` into a first (periodic) batch >= max(batch_width, 2 d) and whole
        batches: returns (first width, number of further batches)."""
        b = self.batch_width
        k = max(0, int(math.floor(total / b)) - 1)
        first = total - k * b
        while first < 2.0 + 1e-5 and k > 0:
            k -= 1
            first += b
        if first < 2.0 + 1e-5:
            raise ValueError(f"cannot fill a range of {total:g} d (at least 2 d)")
        return first, k

    def initial_fill(self, x_lo: float, x_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Equilibrium fluid at phi0 over ``[min(x_lo, x_in - margin), x_hi)``, moving at u0.

        Generated as the stream itself is, batch after batch from ``x_hi`` upstream (the
        first, at ``x_hi``, periodic in x), so later batches join it seamlessly; the frontier
        ends at the lower edge. Call once, before any :meth:`advance`.
        """
        if self.has_material:
            raise RuntimeError("initial_fill: material already exists (call it once, first)")
        lo = min(float(x_lo), self.x_in - self.margin)
        if not x_hi > lo:
            raise ValueError(f"initial_fill: x_hi = {x_hi} must exceed {lo}")
        t0 = time.perf_counter()
        first, k = self._first_batch_width(float(x_hi) - lo)
        out = [self._batch(float(x_hi), first, None, None)]
        top = float(x_hi) - first
        for _ in range(k):
            layer = self._layer.copy()
            layer[:, 0] += top
            out.append(self._batch(top, self.batch_width, layer, None))
            top -= self.batch_width
        self.frontier = top
        self.seconds += time.perf_counter() - t0
        pos = np.concatenate(out)
        return pos, self._velocities(len(pos))

    def advance(self, dt: float, state=None) -> tuple[np.ndarray, np.ndarray]:
        """Stream the frontier by u0 dt; generate the batches that keep it upstream of
        ``x_in - margin``. Returns (positions (k, 3), velocities (k, 3)) to append, k >= 0.

        ``state``: the :class:`~taichi_shock.engine.state.ParticleState` after the drift. Only when a
        batch is due, the active particles with x in [frontier - batch_width - 1,
        frontier + 1] are read from it (one small kernel; the particles at the frontier are
        the fixed seam layer, anything further upstream an obstacle). ``None``: the inserter's
        own copy of its last batch's upstream layer is used (host-only driving; exact when
        the upstream particles move rigidly at u0, as they do).
        """
        self.frontier += self.u0 * float(dt)
        threshold = self.x_in - self.margin
        if self.frontier <= threshold:
            return np.zeros((0, 3)), np.zeros((0, 3))
        t0 = time.perf_counter()
        out = []
        if not self.has_material:
            out.append(self._batch(self.frontier, max(self.batch_width, 2.0 + 1e-5), None,
                                   None))
            self.frontier -= max(self.batch_width, 2.0 + 1e-5)
        while self.frontier > threshold:
            f = self.frontier
            if state is not None and not out:
                near = gather_slab(state, f - self.batch_width - 1.0, f + 1.0 + 1e-6,
                                   capacity_hint=2 * len(self._layer) + 64)
                seam = near[:, 0] >= f - 1e-9
                layer, obstacles = near[seam], near[~seam]
            else:
                layer = self._layer.copy()
                layer[:, 0] += f
                obstacles = None
            out.append(self._batch(f, self.batch_width, layer, obstacles))
            self.frontier = f - self.batch_width
        self.seconds += time.perf_counter() - t0
        pos = np.concatenate(out)
        return pos, self._velocities(len(pos))

    def _velocities(self, k: int) -> np.ndarray:
        v = np.zeros((k, 3))
        v[:, 0] = self.u0
        return v

    # ------------------------------------------------------------------ bookkeeping
    def timings(self) -> dict:
        return {"batches": self.batches, "particles": self.generated,
                "seconds": self.seconds,
                "seconds_per_batch": self.seconds / self.batches if self.batches else 0.0}

    def state_dict(self) -> dict:
        """JSON-able state (with the shared rng's state, enough to continue bit for bit)."""
        return {"frontier": self.frontier, "has_material": self.has_material,
                "carry": self.carry, "mc_step": self.mc_step, "batches": self.batches,
                "generated": self.generated, "seconds": self.seconds,
                "layer": self._layer.tolist()}

    def load_state_dict(self, d: dict) -> None:
        self.frontier = float(d["frontier"])
        self.has_material = bool(d["has_material"])
        self.carry = float(d["carry"])
        self.mc_step = float(d["mc_step"])
        self.batches = int(d["batches"])
        self.generated = int(d["generated"])
        self.seconds = float(d.get("seconds", 0.0))
        self._layer = np.asarray(d.get("layer", []), dtype=float).reshape(-1, 3)


# ---------------------------------------------------------------------------------------------
# outflow


class OutflowRemover:
    """Deletes (marks inactive) the particles with x > x_out.

    ``slack`` >= 0 batches deletions: nothing is marked until some particle is beyond
    ``x_out + slack``; then every particle beyond ``x_out`` is. 0 (default) deletes at every
    step. ``check_every`` >= 1: look only on steps that are multiples of it (``apply(state,
    step)``; the others return 0 without a launch, and the step number, not a call count,
    decides, so a resumed run checks on the same steps); with a slack, a particle then gets
    at most ``check_every`` steps of motion past ``x_out + slack`` before it goes. The caller
    compacts the state and invalidates neighbour lists when the count > 0.
    """

    def __init__(self, x_out: float, slack: float = 0.0, check_every: int = 1):
        if slack < 0:
            raise ValueError(f"slack must be >= 0, got {slack}")
        if int(check_every) < 1:
            raise ValueError(f"check_every must be >= 1, got {check_every}")
        self.x_out = float(x_out)
        self.slack = float(slack)
        self.check_every = int(check_every)

    def apply(self, state, step: int | None = None) -> int:
        """Mark the particles past the outflow plane inactive; returns how many. ``step``:
        the step number (checked only when a multiple of ``check_every``; None: always)."""
        if state.n == 0 or (step is not None and step % self.check_every):
            return 0
        if self.slack > 0:  # count beyond x_out + slack and mark beyond x_out: one launch
            return int(_remove_beyond(state.position, state.active, state.n, self.x_out,
                                      self.x_out + self.slack))
        return int(_mark_beyond(state.position, state.active, state.n, self.x_out))


# ---------------------------------------------------------------------------------------------
# ledger


class LedgerError(RuntimeError):
    """inserted - deleted differs from the active particles: particles were lost or made."""


class ParticleLedger:
    """inserted, deleted and active particles, counted every step, checked against the state."""

    def __init__(self):
        self.inserted = 0
        self.deleted = 0
        self.active = 0  # last checked
        self.steps = 0  # record() calls
        self.checks = 0

    @property
    def expected_active(self) -> int:
        return self.inserted - self.deleted

    def record_inserted(self, k: int) -> None:
        if k < 0:
            raise ValueError(f"cannot insert {k} particles")
        self.inserted += int(k)

    def record_deleted(self, k: int) -> None:
        if k < 0:
            raise ValueError(f"cannot delete {k} particles")
        self.deleted += int(k)

    def record(self, inserted: int = 0, deleted: int = 0) -> None:
        """One step's insertions and deletions."""
        self.record_inserted(inserted)
        self.record_deleted(deleted)
        self.steps += 1

    def check(self, state, active: int | None = None) -> int:
        """Assert inserted - deleted == state.n_active (the kernel count, not ``state.n``);
        returns the active count or raises :class:`LedgerError`.

        ``active``: that count when a kernel that ran anyway this step already made it from
        the ``active`` flags of ``[0, state.n)`` after every slot change of the step (the
        simulation passes what ``GasForces.apply`` returns); None counts with
        ``state.n_active`` (one more launch)."""
        active = int(state.n_active if active is None else active)
        if active != self.expected_active:
            raise LedgerError(
                f"particle ledger broken after {self.steps} steps: inserted {self.inserted} - "
                f"deleted {self.deleted} = {self.expected_active}, but the state holds "
                f"{active} active particles ({active - self.expected_active:+d})")
        self.active = active
        self.checks += 1
        return active

    def as_dict(self) -> dict:
        return {"inserted": self.inserted, "deleted": self.deleted, "active": self.active,
                "steps": self.steps, "checks": self.checks}

    def load_dict(self, d: dict) -> None:
        self.inserted = int(d["inserted"])
        self.deleted = int(d["deleted"])
        self.active = int(d.get("active", self.inserted - self.deleted))
        self.steps = int(d.get("steps", 0))
        self.checks = int(d.get("checks", 0))


# ---------------------------------------------------------------------------------------------
# the upstream region on its own (validation driver for tests and tools/upstream_structure.py)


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
