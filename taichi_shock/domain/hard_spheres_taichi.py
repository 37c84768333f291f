"""The hard-sphere Monte Carlo chain in Taichi: one serial kernel (the CPU's), and the parallel
checkerboard (a GPU's).

:func:`taichi_shock.domain.hard_spheres.mc_sweeps` runs the Metropolis sweeps of a batch in
NumPy, one checkerboard colour at a time (``backend="numpy"``), or here (``"taichi"``): on
the CPU backend the same sweeps as one serial Taichi kernel, which at the inflow's sizes (a
few hundred to a few thousand particles, tens of sweeps) is 16x faster than NumPy: the
inflow of a full-size case 1 run cost ~1.2 ms per step in NumPy, 0.08 ms with the kernel
(docs/performance.md).

The chain is the NumPy one with a sequential update order in place of the checkerboard:
every sweep shifts the cell grid at random, lays every particle (free and fixed) into a
linked list of cells of width >= d, and visits the free particles in a random order; each
proposes a move (a uniform step of half-width ``step``, or on every second sweep with
``jumps`` a uniform new place in its cell), rejected when it leaves its cell (the proposal is
then symmetric and the cell lists stay valid through the sweep) or the slab, or comes within
MIN_DISTANCE of any particle in the 27 cells around. A composition of such Metropolis moves
keeps the hard-sphere Gibbs measure, as the checkerboard's does. The step adapts between
plain sweeps as in NumPy.

Every random number is drawn on the host from the caller's ``numpy.random.Generator`` (the
visiting orders, the proposals, the grid shifts), so the result depends only on that
generator's state: a checkpointed run resumes bit for bit. Serial code on a GPU would be
slow, so :class:`~taichi_shock.running.simulation.Simulation` uses this kernel on the CPU
only.

On a GPU it uses :func:`mc_sweeps_taichi_parallel` (``backend="taichi-parallel"``, any arch):
the NumPy checkerboard on the device. Every sweep bins all particles into the shifted grid
(one parallel pass, each cell's free particles then sorted by index), then runs the 8
colours in a random order, each one launch in which every cell of the colour holding a free
particle moves one of them, in parallel; the step adapts on the device after each plain
sweep. The grid shifts, the colour orders and a seed come from the generator; each cell's
draws from a counter-based hash of (seed, sweep, colour, cell, draw) (``_uniform``), so the
result is the same whatever the thread count or the order the threads run in, and the
positions cross to the device and back once a batch (about 10 launches a sweep, no host
round trip between them).
"""

import math

import numpy as np
import taichi as ti

__all__ = ["mc_sweeps_taichi", "mc_sweeps_taichi_parallel"]

F64 = ti.f64


@ti.func
def _grid_cell(q: ti.template(), i, x0, ox, oy, oz, length, w, xper, sx, sy, nx, ny,
               clamp_x):
    """Particle i in this sweep's shifted grid: its coordinates (y, z wrapped into [0, W);
    x into [0, L) when periodic, else from the grid's origin x0) and cell (y, z clamped
    against rounding; x clamped with ``clamp_x``, else -1 or nx when outside)."""
    ux = q[i, 0] - x0 - ox
    if xper == 1:
        ux = q[i, 0] - ox
        ux -= length * ti.floor(ux / length)
    uy = q[i, 1] - oy
    uy -= w * ti.floor(uy / w)
    uz = q[i, 2] - oz
    uz -= w * ti.floor(uz / w)
    ix = ti.cast(ti.floor(ux / sx), ti.i32)
    if clamp_x:
        ix = ti.min(ti.max(ix, 0), nx - 1)
    iy = ti.min(ti.max(ti.cast(ti.floor(uy / sy), ti.i32), 0), ny - 1)
    iz = ti.min(ti.max(ti.cast(ti.floor(uz / sy), ti.i32), 0), ny - 1)
    return ux, uy, uz, ix, iy, iz


@ti.func
def _proposal(q: ti.template(), i, dx, dy, dz, lx, ly, lz, sx, sy, length, w, xper, x_lo,
              x_hi):
    """A move of particle i by (dx, dy, dz): whether it stays in its cell (local coordinates
    lx, ly, lz in a cell of sx x sy x sy) and in the slab, and its new position, wrapped into
    the periodic axes (a value that rounds onto the upper end goes to 0)."""
    nlx, nly, nlz = lx + dx, ly + dy, lz + dz
    ok = nlx >= 0 and nlx < sx and nly >= 0 and nly < sy and nlz >= 0 and nlz < sy
    px, py, pz = q[i, 0] + dx, q[i, 1] + dy, q[i, 2] + dz
    if xper == 1:
        px -= length * ti.floor(px / length)
        if px >= length:
            px = 0.0
    elif px < x_lo or px >= x_hi:
        ok = False
    if ok:
        py -= w * ti.floor(py / w)
        if py >= w:
            py = 0.0
        pz -= w * ti.floor(pz / w)
        if pz >= w:
            pz = 0.0
    return ok, px, py, pz


@ti.kernel
def _sweeps(q: ti.types.ndarray(dtype=F64, ndim=2), n_free: ti.i32,
            order: ti.types.ndarray(dtype=ti.i32, ndim=2),
            u: ti.types.ndarray(dtype=F64, ndim=3),
            shift: ti.types.ndarray(dtype=F64, ndim=2),
            fp: ti.types.ndarray(dtype=F64, ndim=1), ip: ti.types.ndarray(dtype=ti.i32, ndim=1),
            head: ti.types.ndarray(dtype=ti.i32, ndim=1),
            nxt: ti.types.ndarray(dtype=ti.i32, ndim=1),
            out: ti.types.ndarray(dtype=F64, ndim=1)):
    """All sweeps in one serial pass. fp: sx, sy, L (periodic x length, or slab length),
    x_lo, x_hi, W, x origin (non-periodic), step, step_cap, min_d2, target; ip: nx, ny,
    x_periodic, sweeps, jumps, adapt. out: step, acceptance of the last plain sweep, and the
    trial moves tried and accepted over all plain sweeps."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        sx, sy, length = fp[0], fp[1], fp[2]
        x_lo, x_hi, w, x0 = fp[3], fp[4], fp[5], fp[6]
        step, cap, min_d2, target = fp[7], fp[8], fp[9], fp[10]
        nx, ny, xper, n_sweeps, jumps, adapt = ip[0], ip[1], ip[2], ip[3], ip[4], ip[5]
        ncell = nx * ny * ny
        n_all = q.shape[0]
        acc = ti.cast(-1.0, F64)
        tried_all = 0
        accepted_all = 0
        for s in range(n_sweeps):
            jump = jumps == 1 and s % 2 == 1
            ox, oy, oz = shift[s, 0], shift[s, 1], shift[s, 2]
            for c in range(ncell):
                head[c] = -1
            for i in range(n_all):  # every particle into its cell (fixed ones may be outside)
                cell = _grid_cell(q, i, x0, ox, oy, oz, length, w, xper, sx, sy, nx, ny,
                                  i < n_free)
                ix, iy, iz = cell[3], cell[4], cell[5]
                if ix >= 0 and ix < nx:
                    c = (ix * ny + iy) * ny + iz
                    nxt[i] = head[c]
                    head[c] = i
            tried = 0
            accepted = 0
            for k in range(n_free):
                i = order[s, k]
                # its cell and position inside it (as binned above)
                ux, uy, uz, ix, iy, iz = _grid_cell(q, i, x0, ox, oy, oz, length, w, xper,
                                                    sx, sy, nx, ny, True)
                lx, ly, lz = ux - ix * sx, uy - iy * sy, uz - iz * sy
                dx, dy, dz = ti.cast(0.0, F64), ti.cast(0.0, F64), ti.cast(0.0, F64)
                if jump:
                    dx = u[s, k, 0] * sx - lx
                    dy = u[s, k, 1] * sy - ly
                    dz = u[s, k, 2] * sy - lz
                else:
                    dx = (2.0 * u[s, k, 0] - 1.0) * step
                    dy = (2.0 * u[s, k, 1] - 1.0) * step
                    dz = (2.0 * u[s, k, 2] - 1.0) * step
                tried += 1
                ok, px, py, pz = _proposal(q, i, dx, dy, dz, lx, ly, lz, sx, sy, length, w,
                                           xper, x_lo, x_hi)
                if ok:
                    for a, b, cc in ti.static(ti.ndrange((-1, 2), (-1, 2), (-1, 2))):
                        jx = ix + a
                        if xper == 1:
                            jx = (jx + nx) % nx
                        jy = (iy + b + ny) % ny
                        jz = (iz + cc + ny) % ny
                        if ok and jx >= 0 and jx < nx:
                            j = head[(jx * ny + jy) * ny + jz]
                            while j >= 0:
                                if j != i:
                                    ex = q[j, 0] - px
                                    ey = q[j, 1] - py
                                    ez = q[j, 2] - pz
                                    if xper == 1:
                                        ex -= length * ti.round(ex / length)
                                    ey -= w * ti.round(ey / w)
                                    ez -= w * ti.round(ez / w)
                                    if ex * ex + ey * ey + ez * ez < min_d2:
                                        ok = False
                                        j = -1
                                if j >= 0:
                                    j = nxt[j]
                if ok:
                    q[i, 0] = px
                    q[i, 1] = py
                    q[i, 2] = pz
                    accepted += 1
            if not jump:
                tried_all += tried
                accepted_all += accepted
                acc = ti.cast(accepted, F64) / ti.max(tried, 1)
                if adapt == 1:
                    if acc > target + 0.05:
                        step = ti.min(step * 1.15, cap)
                    elif acc < target - 0.05:
                        step = ti.max(step / 1.15, 0.02)
        out[0] = step
        out[1] = acc
        out[2] = ti.cast(tried_all, F64)
        out[3] = ti.cast(accepted_all, F64)


def mc_sweeps_taichi(q: np.ndarray, n_free: int, slab, grid: tuple, sweeps: int,
                     rng: np.random.Generator, step: float, adapt: bool, target: float,
                     jumps: bool, min_distance: float
                     ) -> tuple[np.ndarray, float, float, tuple[int, int]]:
    """The sweeps of :func:`taichi_shock.domain.hard_spheres.mc_sweeps` on ``q`` (internal
    coordinates, free particles first) over its cell ``grid`` (nx, sx, ny, sy); returns (q,
    step, acceptance of the last plain sweep, (tried, accepted) over the plain sweeps)."""
    nx, sx, ny, sy = grid
    w = slab.width
    x0 = 0.0 if slab.x_periodic else slab.x_lo - 1.0 - sx
    n_all = len(q)
    order = np.argsort(rng.random((sweeps, n_free)), axis=1).astype(np.int32)
    u = rng.random((sweeps, n_free, 3))
    shift = rng.random((sweeps, 3)) * np.array([sx, sy, sy])
    fp = np.array([sx, sy, slab.length, slab.x_lo, slab.x_hi, w, x0, step, 0.5 * min(sx, sy),
                   min_distance**2, target], dtype=np.float64)
    ip = np.array([nx, ny, 1 if slab.x_periodic else 0, sweeps, 1 if jumps else 0,
                   1 if adapt else 0], dtype=np.int32)
    head = np.empty(nx * ny * ny, dtype=np.int32)
    nxt = np.empty(max(n_all, 1), dtype=np.int32)
    out = np.zeros(4, dtype=np.float64)
    q = np.ascontiguousarray(q, dtype=np.float64)
    _sweeps(q, int(n_free), order, u, shift, fp, ip, head, nxt, out)
    acc = float(out[1]) if out[1] >= 0 else float("nan")
    return q, float(out[0]), acc, (int(out[2]), int(out[3]))


# ---------------------------------------------------------------------------------------------
# the parallel chain: the checkerboard, one colour's cells at a time, for a GPU

_U32 = ti.u32


@ti.func
def _mix32(h):
    """A 32-bit integer finaliser (lowbias32): a bijection of u32 with good avalanche."""
    h ^= h >> _U32(16)
    h *= _U32(0x7FEB352D)
    h ^= h >> _U32(15)
    h *= _U32(0x846CA68B)
    h ^= h >> _U32(16)
    return h


@ti.func
def _uniform(seed, a, b, c):
    """A uniform number in [0, 1) (53 bits) that is a pure function of the counters
    (seed, a, b, c): the counter-based draws of the parallel chain."""
    h = _mix32(ti.cast(seed, _U32) ^ _U32(0x9E3779B9))
    h = _mix32(h ^ ti.cast(a, _U32))
    h = _mix32(h ^ ti.cast(b, _U32))
    h = _mix32(h ^ ti.cast(c, _U32))
    hi = _mix32(h ^ _U32(0x68E31DA4))
    lo = _mix32(h ^ _U32(0xB5297A4D))
    return (ti.cast(hi >> _U32(5), F64) * 67108864.0 + ti.cast(lo >> _U32(6), F64)) \
        * (1.0 / 9007199254740992.0)


@ti.kernel
def _par_bin(q: ti.types.ndarray(dtype=F64, ndim=2), n_free: ti.i32, n_all: ti.i32,
             shift: ti.types.ndarray(dtype=F64, ndim=2), s: ti.i32,
             fp: ti.types.ndarray(dtype=F64, ndim=1), ip: ti.types.ndarray(dtype=ti.i32, ndim=1),
             cnt_free: ti.types.ndarray(dtype=ti.i32, ndim=1),
             tab_free: ti.types.ndarray(dtype=ti.i32, ndim=1),
             cnt_all: ti.types.ndarray(dtype=ti.i32, ndim=1),
             tab_all: ti.types.ndarray(dtype=ti.i32, ndim=1), slots: ti.i32,
             status: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """Sweep s's shifted grid: every particle (free and fixed) into the table of its cell,
    the free ones also into the free table, sorted by index inside each cell (so the draw of
    a cell's particle does not depend on the order the threads binned them in). status[0]:
    the largest cell occupancy met (above ``slots``: the tables overflowed, bin again)."""
    sx, sy, length, w, x0 = fp[0], fp[1], fp[2], fp[5], fp[6]
    nx, ny, xper = ip[0], ip[1], ip[2]
    ncell = nx * ny * ny
    ox, oy, oz = shift[s, 0], shift[s, 1], shift[s, 2]
    for c in range(ncell):
        cnt_free[c] = 0
        cnt_all[c] = 0
    for i in range(n_all):
        cell = _grid_cell(q, i, x0, ox, oy, oz, length, w, xper, sx, sy, nx, ny, i < n_free)
        ix, iy, iz = cell[3], cell[4], cell[5]
        if ix >= 0 and ix < nx:
            c = (ix * ny + iy) * ny + iz
            k = ti.atomic_add(cnt_all[c], 1)
            if k < slots:
                tab_all[c * slots + k] = i
            else:
                ti.atomic_max(status[0], k + 1)
            if i < n_free:
                kf = ti.atomic_add(cnt_free[c], 1)
                if kf < slots:
                    tab_free[c * slots + kf] = i
    for c in range(ncell):
        m = ti.min(cnt_free[c], slots)
        for a in range(1, m):  # insertion sort: a cell holds a few particles
            v = tab_free[c * slots + a]
            b = a - 1
            while b >= 0 and tab_free[c * slots + b] > v:
                tab_free[c * slots + b + 1] = tab_free[c * slots + b]
                b -= 1
            tab_free[c * slots + b + 1] = v


@ti.kernel
def _par_colour(q: ti.types.ndarray(dtype=F64, ndim=2), n_free: ti.i32,
                shift: ti.types.ndarray(dtype=F64, ndim=2), s: ti.i32, colour: ti.i32,
                jump: ti.i32, seed: ti.u32,
                fp: ti.types.ndarray(dtype=F64, ndim=1), ip: ti.types.ndarray(dtype=ti.i32, ndim=1),
                cnt_free: ti.types.ndarray(dtype=ti.i32, ndim=1),
                tab_free: ti.types.ndarray(dtype=ti.i32, ndim=1),
                cnt_all: ti.types.ndarray(dtype=ti.i32, ndim=1),
                tab_all: ti.types.ndarray(dtype=ti.i32, ndim=1), slots: ti.i32,
                acc: ti.types.ndarray(dtype=F64, ndim=1),
                counts: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """One checkerboard pass: in parallel, every cell of ``colour`` that holds a free
    particle moves one of them (drawn uniformly), as the NumPy pass does. Moves stay inside
    their cell, and cells of one colour are a cell width (>= d) apart, so the moves of a pass
    cannot interact and none of the cells a move reads is written in the pass."""
    sx, sy, length, x_lo, x_hi = fp[0], fp[1], fp[2], fp[3], fp[4]
    w, x0, min_d2 = fp[5], fp[6], fp[9]
    nx, ny, xper = ip[0], ip[1], ip[2]
    ncell = nx * ny * ny
    ox, oy, oz = shift[s, 0], shift[s, 1], shift[s, 2]
    step = acc[0]
    px_c = (colour >> 2) & 1
    py_c = (colour >> 1) & 1
    pz_c = colour & 1
    for c in range(ncell):
        cix = c // (ny * ny)
        ciy = (c // ny) % ny
        ciz = c % ny
        if cix % 2 == px_c and ciy % 2 == py_c and ciz % 2 == pz_c and cnt_free[c] > 0:
            m = ti.min(cnt_free[c], slots)
            ctr = s * 8 + colour
            k = ti.min(ti.cast(_uniform(seed, ctr, c, 0) * m, ti.i32), m - 1)
            i = tab_free[c * slots + k]
            ux, uy, uz, ix, iy, iz = _grid_cell(q, i, x0, ox, oy, oz, length, w, xper,
                                                sx, sy, nx, ny, True)
            lx, ly, lz = ux - ix * sx, uy - iy * sy, uz - iz * sy
            r1 = _uniform(seed, ctr, c, 1)
            r2 = _uniform(seed, ctr, c, 2)
            r3 = _uniform(seed, ctr, c, 3)
            dx, dy, dz = ti.cast(0.0, F64), ti.cast(0.0, F64), ti.cast(0.0, F64)
            if jump == 1:
                dx = r1 * sx - lx
                dy = r2 * sy - ly
                dz = r3 * sy - lz
            else:
                dx = (2.0 * r1 - 1.0) * step
                dy = (2.0 * r2 - 1.0) * step
                dz = (2.0 * r3 - 1.0) * step
            ti.atomic_add(counts[0], 1)
            ok, px, py, pz = _proposal(q, i, dx, dy, dz, lx, ly, lz, sx, sy, length, w, xper,
                                       x_lo, x_hi)
            if ok:
                for a, b, cc in ti.static(ti.ndrange((-1, 2), (-1, 2), (-1, 2))):
                    jx = ix + a
                    if xper == 1:
                        jx = (jx + nx) % nx
                    jy = (iy + b + ny) % ny
                    jz = (iz + cc + ny) % ny
                    if ok and jx >= 0 and jx < nx:
                        cj = (jx * ny + jy) * ny + jz
                        for t in range(ti.min(cnt_all[cj], slots)):
                            j = tab_all[cj * slots + t]
                            if ok and j != i:
                                ex = q[j, 0] - px
                                ey = q[j, 1] - py
                                ez = q[j, 2] - pz
                                if xper == 1:
                                    ex -= length * ti.round(ex / length)
                                ey -= w * ti.round(ey / w)
                                ez -= w * ti.round(ez / w)
                                if ex * ex + ey * ey + ez * ez < min_d2:
                                    ok = False
            if ok:
                q[i, 0] = px
                q[i, 1] = py
                q[i, 2] = pz
                ti.atomic_add(counts[1], 1)


@ti.kernel
def _par_adapt(acc: ti.types.ndarray(dtype=F64, ndim=1),
               counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
               fp: ti.types.ndarray(dtype=F64, ndim=1), jump: ti.i32, adapt: ti.i32):
    """After a sweep, on the device: a plain sweep's acceptance tallied and the step adapted
    (as the serial chains do); the sweep's counts cleared. acc: step, acceptance of the last
    plain sweep, plain moves tried and accepted."""
    for _ in range(1):
        if jump == 0:
            tried = counts[0]
            accepted = counts[1]
            a = ti.cast(accepted, F64) / ti.max(tried, 1)
            acc[1] = a
            acc[2] += ti.cast(tried, F64)
            acc[3] += ti.cast(accepted, F64)
            if adapt == 1:
                target, cap = fp[10], fp[8]
                if a > target + 0.05:
                    acc[0] = ti.min(acc[0] * 1.15, cap)
                elif a < target - 0.05:
                    acc[0] = ti.max(acc[0] / 1.15, 0.02)
        counts[0] = 0
        counts[1] = 0


def _slots_per_cell(sx: float, sy: float) -> int:
    """Table slots per cell: hard spheres of diameter d with centres in a cell of sides
    (sx, sy, sy) fill a box one d larger at most at close packing (pi / sqrt(18))."""
    return int(math.ceil((sx + 1.0) * (sy + 1.0) ** 2 * 0.7405 / (math.pi / 6.0))) + 1


def mc_sweeps_taichi_parallel(q: np.ndarray, n_free: int, slab, grid: tuple, sweeps: int,
                              rng: np.random.Generator, step: float, adapt: bool,
                              target: float, jumps: bool, min_distance: float
                              ) -> tuple[np.ndarray, float, float, tuple[int, int]]:
    """The checkerboard chain of :func:`taichi_shock.domain.hard_spheres.mc_sweeps` on the
    Taichi device, one colour's cells in parallel: same arguments and returns as
    :func:`mc_sweeps_taichi`.

    Random numbers: the grid shifts (one per sweep), the colour orders (a permutation of 8
    per sweep) and one 32-bit seed are drawn on the host from ``rng``; each cell's draws
    (which of its particles, the proposal) come on the device from a counter-based hash of
    (seed, sweep, colour, cell, draw). So the result depends only on the generator's state,
    on every backend and thread count (a run resumes bit for bit), and only the positions
    cross to the device and back, once a batch. It is a different chain from the NumPy and
    serial ones, with the same stationary measure."""
    nx, sx, ny, sy = grid
    w = slab.width
    x0 = 0.0 if slab.x_periodic else slab.x_lo - 1.0 - sx
    n_all = len(q)
    ncell = nx * ny * ny
    shift = rng.random((sweeps, 3)) * np.array([sx, sy, sy])
    colours = np.stack([rng.permutation(8) for _ in range(sweeps)]).astype(np.int32)
    seed = int(rng.integers(0, 2**32, dtype=np.uint64))
    fp = np.array([sx, sy, slab.length, slab.x_lo, slab.x_hi, w, x0, step, 0.5 * min(sx, sy),
                   min_distance**2, target], dtype=np.float64)
    ip = np.array([nx, ny, 1 if slab.x_periodic else 0], dtype=np.int32)
    # the fixed particles are two hard-sphere sets at most (the seam layer or its image, and
    # the obstacles), so no cell holds more than twice the bound
    slots = 2 * _slots_per_cell(sx, sy)
    dev = {}
    for name, arr in (("q", np.ascontiguousarray(q, dtype=np.float64)), ("shift", shift),
                      ("fp", fp), ("ip", ip)):
        dev[name] = ti.ndarray(F64 if arr.dtype == np.float64 else ti.i32, arr.shape)
        dev[name].from_numpy(arr)
    acc = ti.ndarray(F64, 4)
    acc.from_numpy(np.array([step, -1.0, 0.0, 0.0]))
    counts = ti.ndarray(ti.i32, 2)
    counts.fill(0)
    status = ti.ndarray(ti.i32, 1)
    status.fill(0)
    cnt_free = ti.ndarray(ti.i32, ncell)
    cnt_all = ti.ndarray(ti.i32, ncell)
    tab_free = ti.ndarray(ti.i32, ncell * slots)
    tab_all = ti.ndarray(ti.i32, ncell * slots)
    for s in range(int(sweeps)):
        jump = 1 if (jumps and s % 2 == 1) else 0
        _par_bin(dev["q"], n_free, n_all, dev["shift"], s, dev["fp"], dev["ip"], cnt_free,
                 tab_free, cnt_all, tab_all, slots, status)
        for colour in colours[s]:
            _par_colour(dev["q"], n_free, dev["shift"], s, int(colour), jump, seed,
                        dev["fp"], dev["ip"], cnt_free, tab_free, cnt_all, tab_all, slots,
                        acc, counts)
        _par_adapt(acc, counts, dev["fp"], jump, 1 if adapt else 0)
    if int(status.to_numpy()[0]) > slots:
        raise RuntimeError(
            f"hard-sphere Monte Carlo: a cell held {int(status.to_numpy()[0])} particles, more "
            f"than its {slots} table slots (fixed particles overlapping each other?)")
    q = dev["q"].to_numpy()
    out = acc.to_numpy()
    a = float(out[1]) if out[1] >= 0 else float("nan")
    return q, float(out[0]), a, (int(out[2]), int(out[3]))
