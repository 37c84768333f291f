"""The phi_v refresh policy: keeps ParticleState.phi_v up to date, in full or by stale slabs.

:class:`VoronoiVolumeFraction` is the observer that refreshes ``ParticleState.phi_v`` every
N steps through a backend (:mod:`taichi_shock.domain.voronoi.backends`) and keeps its own
timing; the adaptive policy rebuilds only the x slabs whose cells have gone stale.
"""

import math
import time

import numpy as np
import taichi as ti

from taichi_shock.domain.voronoi.backends import Bounds, VoronoiBackend, volume_fraction
from taichi_shock.engine.backend import runtime_on_cpu
from taichi_shock.engine.geometry import SPHERE_VOLUME
from taichi_shock.engine.state import VCHECK_UNSET

REFRESH_POLICIES = ("adaptive", "full")


def _window_sum(a: np.ndarray, k: int) -> np.ndarray:
    """out[s] = sum of a[s - k .. s + k] (clipped at the ends), along the first axis."""
    c = np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)])
    n = len(a)
    hi = np.minimum(np.arange(n) + k + 1, n)
    lo = np.maximum(np.arange(n) - k, 0)
    return c[hi] - c[lo]


FIXED_SCALE = 2.0**32
"""Units per d of the parallel form's fixed-point sums (a resolution of 2.3e-10 d; 2^63 units
hold more than 10^5 particles' squares of a 15 d displacement)."""


@ti.kernel
def _slab_moments(pos: ti.template(), prev: ti.template(), active: ti.template(), n: ti.i32,
                  x_lo: ti.f64, x_hi: ti.f64, slab: ti.f64, width: ti.f64,
                  mom: ti.types.ndarray(dtype=ti.f64, ndim=2),
                  fixed: ti.types.ndarray(dtype=ti.i64, ndim=2),
                  event: ti.types.ndarray(dtype=ti.i32, ndim=1), serial: ti.template()):
    """Per x slab (of the current position) of the active particles inside the walls now and
    at the previous refresh: count, sum of the displacement since then (3, minimum image in
    y and z) and of its square; event[s] = 1 where a particle entered or left (slab of its
    position inside). ``serial`` (the CPU): into mom[s, 0:5], in slot order, so the sums are
    NumPy's bincount's bit for bit; else (a GPU) parallel, into fixed[s, 0:5] as integers of
    :data:`FIXED_SCALE` units per d (the count as itself), whose atomic adds give the same
    sums in any order, so a GPU run decides the same way every time it is run or resumed.
    No copy of the state to the host either way."""
    if ti.static(serial):
        ti.loop_config(serialize=True)
    for i in range(n):
        if active[i] == 1:
            x = ti.cast(pos[i][0], ti.f64)
            px = ti.cast(prev[i][0], ti.f64)
            inside = x >= x_lo and x <= x_hi
            was = px >= x_lo and px <= x_hi
            if inside and was:
                s = ti.min(ti.max(ti.cast(ti.floor((x - x_lo) / slab), ti.i32), 0),
                           mom.shape[0] - 1)
                d = ti.Vector([x - px, 0.0, 0.0], dt=ti.f64)
                for a in ti.static(range(1, 3)):
                    da = ti.cast(pos[i][a], ti.f64) - ti.cast(prev[i][a], ti.f64)
                    d[a] = da - width * ti.round(da / width)
                if ti.static(serial):
                    mom[s, 0] += 1.0
                    for a in ti.static(range(3)):
                        mom[s, 1 + a] += d[a]
                    mom[s, 4] += d.dot(d)
                else:
                    ti.atomic_add(fixed[s, 0], ti.cast(1, ti.i64))
                    for a in ti.static(range(3)):
                        ti.atomic_add(fixed[s, 1 + a],
                                      ti.cast(ti.round(d[a] * FIXED_SCALE), ti.i64))
                    ti.atomic_add(fixed[s, 4], ti.cast(ti.round(d.dot(d) * FIXED_SCALE),
                                                       ti.i64))
            elif inside != was:
                xs = x if inside else px
                s = ti.min(ti.max(ti.cast(ti.floor((xs - x_lo) / slab), ti.i32), 0),
                           event.shape[0] - 1)
                event[s] = 1


def slab_moments(state, x_range, slab: float, width: float, nslab: int,
                 serial: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(moments (nslab, 5): count, displacement sums, sum of squares; events (nslab,)) of
    :func:`_slab_moments`; ``serial`` defaults to the CPU's form on the CPU."""
    serial = runtime_on_cpu() if serial is None else bool(serial)
    mom = np.zeros((nslab, 5))
    fixed = np.zeros((nslab if not serial else 1, 5), dtype=np.int64)
    event = np.zeros(nslab, dtype=np.int32)
    _slab_moments(state.position, state.x_vcheck, state.active, state.n, float(x_range[0]),
                  float(x_range[1]), float(slab), float(width), mom, fixed, event, serial)
    if not serial:
        mom[:, 0] = fixed[:, 0]
        mom[:, 1:] = fixed[:, 1:] / FIXED_SCALE
    return mom, event


@ti.kernel
def _mark_refreshed(pos: ti.template(), prev: ti.template(), active: ti.template(),
                    n: ti.i32):
    """x_vcheck = position (active slots) or VCHECK_UNSET (holes)."""
    for i in range(n):
        if active[i] == 1:
            prev[i] = pos[i]
        else:
            prev[i] = ti.Vector([VCHECK_UNSET, VCHECK_UNSET, VCHECK_UNSET])


class VoronoiVolumeFraction:
    """Refreshes each particle's Voronoi volume fraction in a :class:`ParticleState`.

    Particles between the walls ``x_in <= x <= x_out`` are tessellated; any outside
    (being inserted upstream, or past the outflow before deletion) get ``outside_value``.

    Policies (scene key ``voronoi.refresh``, docs/refresh_interval.md):

    * ``full``: every refresh rebuilds every cell.
    * ``adaptive``: the domain is cut into x slabs of width ``slab_d``. At each refresh the
      displacement of every particle since the previous refresh is taken, and for each window
      of slabs ``s - k .. s + k`` (k slabs = ``reach_d``) its spread: the root-mean-square
      deviation from the window's mean, the typical displacement of a particle relative to its
      neighbours (it includes the mean-flow compression across the window). A common
      translation has no spread. Near a wall, which never moves, the window's mean x
      displacement is added. Slab s sums these over the refreshes since its cells were last
      built, and is rebuilt once the sum exceeds ``tolerance_d``, or when a particle entered or
      left the tessellated region within its window. A kept cell's faces have then moved by
      about ``tolerance_d / 2`` or less, typically, which changes its volume by about (area /
      volume) * that, or 3 * tolerance_d relative for a cell of one diameter. Behind the shock
      the sum passes the tolerance within a refresh or two; upstream (rigid) and far downstream
      (cold) it takes many. Every ``full_every``-th refresh since the last full one (asked
      for or periodic) rebuilds all cells, and one whose volumes do not sum to the domain
      volume within 3 * tolerance_d is redone in full.
      Samples and snapshots ask for ``full=True``: statistics of phi_v use exact volumes.
    """

    def __init__(self, backend: VoronoiBackend, x_in: float, x_out: float, width: float,
                 outside_value: float = 0.0, policy: str = "full", tolerance_d: float = 0.02,
                 slab_d: float = 2.0, reach_d: float = 2.0, full_every: int = 100):
        if policy not in REFRESH_POLICIES:
            raise ValueError(f"voronoi refresh policy must be one of {REFRESH_POLICIES}, "
                             f"got {policy!r}")
        self.backend = backend
        half = width / 2.0
        self.width = float(width)
        self.bounds: Bounds = ((x_in, x_out), (-half, half), (-half, half))
        self.periodic = (False, True, True)
        self.outside_value = outside_value
        self.policy = policy
        self.tolerance = float(tolerance_d)
        self.slab = float(slab_d)
        self.nslab = max(1, int(math.ceil((x_out - x_in) / self.slab)))
        self.reach = max(1, int(math.ceil(reach_d / self.slab)))
        self.full_every = max(1, int(full_every))
        self.calls = 0
        self.seconds = 0.0
        self.cells_built = 0  # cells built over all calls (adaptive: a fraction of them)
        self.cells_seen = 0  # cells that a full refresh would have built
        self.full_refreshes = 0
        self.guard_refreshes = 0
        self.cells_retried = 0  # cells the Taichi backend redid with larger storage
        self.cells_from_host = 0  # cells it left to the host backend (Voro++)
        self.reset()

    def reset(self) -> None:
        """Forget the accumulated spreads: the next refresh rebuilds every cell."""
        self.accumulated = np.full(self.nslab, np.inf)
        self._since_full = 0

    def compute(self, positions: np.ndarray) -> np.ndarray:
        """phi_v for every position (outside_value for those outside the walls), all cells."""
        t0 = time.perf_counter()
        inside = self._inside(positions)
        phi = np.full(len(positions), self.outside_value)
        if inside.any():
            phi[inside] = volume_fraction(self._volumes(positions[inside]))
        self.calls += 1
        self.cells_built += int(inside.sum())
        self.cells_seen += int(inside.sum())
        self.seconds += time.perf_counter() - t0
        return phi

    def _volumes(self, positions: np.ndarray, subset=None) -> np.ndarray:
        """The backend's volumes, counting the cells it retried or took from the host."""
        vol = self.backend.volumes(positions, self.bounds, self.periodic, subset=subset)
        st = getattr(self.backend, "stats", None) or {}
        self.cells_retried += int(st.get("retried", 0))
        self.cells_from_host += int(st.get("host", 0))
        return vol

    def _inside(self, positions: np.ndarray) -> np.ndarray:
        x = positions[:, 0]
        return (x >= self.bounds[0][0]) & (x <= self.bounds[0][1])

    def refresh(self, state, full: bool = False) -> None:
        """Recompute phi_v for the used slots of ``state``: the stale slabs, or every cell
        with ``full`` (samples of phi_v statistics use exact volumes)."""
        n = state.n
        if n == 0:
            return
        t0 = time.perf_counter()
        pos = state.read_slots("position").astype(np.float64, copy=False)
        active = state.read_slots("active") == 1
        if self.policy == "full":
            phi = np.full(n, self.outside_value)
            if active.any():
                phi[active] = self.compute(pos[active])
            state.write_slots("phi_v", phi)
            return
        phi = state.read_slots("phi_v").astype(np.float64)
        inside = active & self._inside(pos)
        if full:
            self.full_refreshes += 1
            self._since_full = 0  # every cell is new: the next periodic full one can wait
            stale_slab = np.ones(self.nslab, dtype=bool)
        else:
            stale_slab = self._stale_slabs(state)
        slab = self._slab_of(pos[:, 0])
        todo = inside & stale_slab[slab]
        idx_in = np.flatnonzero(inside)
        if todo.any():
            sub = np.flatnonzero(todo[idx_in])
            vol = self._volumes(pos[idx_in], subset=sub)
            phi[idx_in[sub]] = volume_fraction(vol)
        phi[~inside] = self.outside_value
        if not stale_slab.all() and not self._sum_ok(phi[idx_in]):
            self.guard_refreshes += 1
            phi[idx_in] = volume_fraction(self._volumes(pos[idx_in]))
            todo = inside.copy()
            stale_slab[:] = True
        self.accumulated[stale_slab] = 0.0
        state.write_slots("phi_v", phi)
        _mark_refreshed(state.position, state.x_vcheck, state.active, n)
        self.calls += 1
        self.cells_built += int(todo.sum())
        self.cells_seen += int(inside.sum())
        self.seconds += time.perf_counter() - t0

    # -- adaptive policy --------------------------------------------------------------------
    def _slab_of(self, x: np.ndarray) -> np.ndarray:
        s = np.floor((x - self.bounds[0][0]) / self.slab).astype(np.int64)
        return np.clip(s, 0, self.nslab - 1)

    def _stale_slabs(self, state) -> np.ndarray:
        """Add this interval's relative displacement to each slab's sum; True where stale."""
        self._since_full += 1
        if self._since_full >= self.full_every or not np.isfinite(self.accumulated).all():
            self._since_full = 0
            self.full_refreshes += 1
            return np.ones(self.nslab, dtype=bool)
        k, ns = self.reach, self.nslab
        # per slab: count, displacement sums and squares of the particles inside now and at
        # the previous refresh (minimum image across y and z); entries and exits
        mom, event = slab_moments(state, self.bounds[0], self.slab, self.width, ns)
        cnt, mom1, mom2 = mom[:, 0], mom[:, 1:4], mom[:, 4]
        # window sums over slabs s - k .. s + k (prefix sums)
        c = _window_sum(cnt, k)
        m1 = _window_sum(mom1, k)
        m2 = _window_sum(mom2, k)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = m1 / c[:, None]
            var = np.maximum(m2 / c - (mean * mean).sum(axis=1), 0.0)
        rms = np.sqrt(np.where(c > 0, var, 0.0))  # typical relative displacement, window
        # the walls do not move: slabs within reach of one also see the mean x displacement
        wall = np.zeros(ns)
        near = min(k + 1, ns)
        wall[:near] = np.abs(np.nan_to_num(mean[:near, 0]))
        wall[ns - near:] = np.maximum(wall[ns - near:], np.abs(np.nan_to_num(mean[ns - near:, 0])))
        self.accumulated += rms + wall
        # entries and exits (through the walls) change the set of generators
        return (_window_sum(event, k) > 0) | (self.accumulated > self.tolerance)

    def _sum_ok(self, phi_inside: np.ndarray) -> bool:
        """The volumes sum to the domain volume within the policy's bound (plus rounding)."""
        total = float(np.prod([hi - lo for lo, hi in self.bounds]))
        got = float((SPHERE_VOLUME / phi_inside).sum())
        return abs(got - total) <= (3.0 * self.tolerance + 1e-9) * total

    COUNTERS = ("calls", "seconds", "cells_built", "cells_seen", "full_refreshes",
                "guard_refreshes", "cells_retried", "cells_from_host")
    """Run totals carried through checkpoints (a resumed run reports every leg)."""

    def state_dict(self) -> dict:
        acc = [None if not np.isfinite(a) else float(a) for a in self.accumulated]
        return {"accumulated": acc, "since_full": self._since_full,
                "counters": {k: getattr(self, k) for k in self.COUNTERS}}

    def load_state_dict(self, d: dict | None) -> None:
        if not d:
            self.reset()
            return
        acc = np.array([np.inf if a is None else a for a in d["accumulated"]], dtype=float)
        self.accumulated = acc if len(acc) == self.nslab else np.full(self.nslab, np.inf)
        self._since_full = int(d.get("since_full", 0))
        for k, v in d.get("counters", {}).items():
            if k in self.COUNTERS:
                setattr(self, k, type(getattr(self, k))(v))

    def stats(self) -> dict:
        return {"policy": self.policy, "calls": self.calls, "cells_built": self.cells_built,
                "cells_seen": self.cells_seen,
                "built_fraction": self.cells_built / self.cells_seen if self.cells_seen else 0.0,
                "full_refreshes": self.full_refreshes, "guard_refreshes": self.guard_refreshes,
                "cells_retried": self.cells_retried, "cells_from_host": self.cells_from_host}
