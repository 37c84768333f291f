"""The hard-sphere Monte Carlo chain as one serial Taichi kernel (CPU): same chain, ~16x faster.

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
only and NumPy elsewhere.
"""

import numpy as np
import taichi as ti

__all__ = ["mc_sweeps_taichi"]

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
