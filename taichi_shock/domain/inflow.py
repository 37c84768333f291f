"""The inflow boundary: keeps an equilibrium hard-sphere fluid at phi0 streaming in at u0.

Geometry (engine units, d = 1): inflow plane ``x_in = -upstream_d``, y and z periodic in
[-W/2, W/2). Upstream of the shock every particle moves rigidly at ``u0 e_x`` and none
interacts, so the upstream structure is exactly what the inserter makes.

:class:`InflowInserter` keeps the material at the inflow plane an equilibrium hard-sphere
fluid at phi0. Generated material extends upstream of ``x_in`` into a buffer; its upstream
edge, the *frontier*, streams at u0 with the particles. Whenever the frontier passes
``x_in - margin`` the next batch (``batch_width`` long) is generated upstream of it, sampled
conditioned on the particles within d of the frontier (read from the state by
:func:`gather_slab`), see :mod:`taichi_shock.domain.hard_spheres`. Particles therefore exist
in ``[x_in - margin - batch_width, x_in)`` too (the buffer); only those in ``[x_in, x_out]``
belong to the statistics.

Per step, after the drift (docs/boundaries.md; the outflow and the ledger are
:mod:`taichi_shock.domain.outflow` and :mod:`taichi_shock.domain.ledger`)::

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
    cs_structure_factor_zero,
    sample_slab,
)
from taichi_shock.engine.geometry import SPHERE_VOLUME
from taichi_shock.running.scene import MAX_INFLOW_PHI0

__all__ = ["InflowInserter", "gather_slab"]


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
    than a batch. ``mc_backend``: ``"numpy"`` (any arch), ``"taichi"`` (one serial kernel,
    CPU runtime only; what :class:`~taichi_shock.running.simulation.Simulation` uses on the
    CPU) or ``"taichi-parallel"`` (the checkerboard on the device, any arch; what it uses
    on a GPU), see :func:`~taichi_shock.domain.hard_spheres.mc_sweeps`.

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

        ``state``: the :class:`~taichi_shock.engine.state.ParticleState` after the drift. Only
        when a batch is due, the active particles with x in [frontier - batch_width - 1,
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
