"""The neighbour search's cell grid: binning, the counting sort of the state by cell, cell layers.

At every rebuild the particles are binned into cells of side >= ``cutoff + skin`` (cell
index x-major: ``c = (ix * ny + iy) * nz + iz``), counting-sorted by cell (deterministic:
ties inside a cell are ordered by old slot), and *every per-particle field of the state is
permuted into that order* on the device. After a rebuild slots ``[0, n_active)`` hold the
active particles in cell order and ``[n_active, n)`` the holes (inactive slots). Anything that
holds slot numbers across a rebuild must therefore use ``state.pid`` instead.

Axes are periodic (minimum image; the box must hold >= 3 cells on such an axis) or open:
positions outside ``[lower, upper]`` of an open axis are clamped into the edge cells (correct,
only slower when many particles are out there). On a periodic axis every rebuild wraps a
position placed outside ``[lower, upper)`` back in (the drift keeps them there between
rebuilds): the build's image shifts and the force rows' image-free test
(:meth:`~taichi_shock.engine.verlet.VerletList.image_free`) rely on wrapped positions.
"""

import math

import taichi as ti

from taichi_shock.engine.geometry import Box


@ti.func
def group_of(start: ti.template(), stride, cap, count, slot):
    """The last of ``count`` groups of sorted slots, group k starting at slot
    ``start[min(k * stride, cap)]``, whose start is at or before ``slot`` (binary search;
    an empty group starts where the next one does, so this is the group holding ``slot``).
    Cell layers (``start`` = cell_start, ``stride`` = cells a layer) and the pooled
    kernel's runs of chunks (``start`` = chunk_start, ``stride`` = chunks a run)."""
    lo = 0
    hi = count - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if start[ti.min(mid * stride, cap)] <= slot:
            lo = mid
        else:
            hi = mid - 1
    return lo


class CellSort:
    """The cell grid over a box and the counting sort of a state by cell: a base of
    :class:`~taichi_shock.engine.verlet.VerletList` (its Taichi funcs and kernels are the
    list's).

    Also the grid's periodic images (:meth:`min_image`, :meth:`_image`) and its cell
    layers (:meth:`row_reach`)."""

    SCAN_BLOCK = 256

    def _init_cells(self, state, box: Box, side: float) -> None:
        """The grid of cells of side >= ``side`` over ``box``, the sort's tables and one
        scratch buffer per permuted field of ``state``."""
        L = box.lengths
        nc = []
        for a in range(3):
            k = max(1, int(math.floor(L[a] / side)))
            if box.periodic[a] and k < 3:
                raise ValueError(
                    f"periodic axis {a} of length {L[a]:g} holds {k} cells of side "
                    f"cutoff + skin = {side:g}; at least 3 are needed "
                    f"(length >= {3 * side:g})")
            nc.append(k)
        self.nc = tuple(nc)
        self.ncell = nc[0] * nc[1] * nc[2]
        if self.ncell >= 2**31 - 2:
            raise ValueError(f"{self.ncell} cells: box too large for the cell list")
        self.h = tuple(L[a] / nc[a] for a in range(3))
        self.inv_h = tuple(1.0 / h for h in self.h)
        self.lo = box.lower
        self.length = L
        self.periodic = box.periodic
        cap = state.capacity
        self.cell_count = ti.field(ti.i32, self.ncell + 1)
        self.cell_start = ti.field(ti.i32, self.ncell + 2)
        nblocks = (self.ncell + 1 + self.SCAN_BLOCK - 1) // self.SCAN_BLOCK
        self.nblocks = nblocks
        self.block_sum = ti.field(ti.i32, nblocks + 1)
        self.cell_of = ti.field(ti.i32, cap)
        self.order = ti.field(ti.i32, cap)
        # the stable compaction's flags and their exclusive scan (its destinations)
        self.keep = ti.field(ti.i32, cap)
        self.keep_dest = ti.field(ti.i32, cap + 1)
        self.keep_block_sum = ti.field(ti.i32, (cap + self.SCAN_BLOCK - 1) // self.SCAN_BLOCK + 1)
        # one scratch buffer per permuted field
        self._pairs = []
        for f in state.per_particle_fields().values():
            if isinstance(f, ti.MatrixField):
                tmp = ti.Vector.field(f.n, f.dtype, cap)
            else:
                tmp = ti.field(f.dtype, cap)
            self._pairs.append((f, tmp))

    @ti.func
    def cell_coords(self, x):
        c = ti.Vector([0, 0, 0])
        for a in ti.static(range(3)):
            t = (x[a] - self.lo[a]) * self.inv_h[a]
            t = ti.min(ti.max(t, -1.0), ti.static(float(self.nc[a])))
            k = ti.cast(ti.floor(t), ti.i32)
            if ti.static(self.periodic[a]):
                # a wrapped position that rounds onto the top face stays in the top cell
                # (where it lies: the build's image shifts assume it)
                k = ti.min(k, self.nc[a] - 1)
                k = (k % self.nc[a] + self.nc[a]) % self.nc[a]
            else:
                k = ti.min(ti.max(k, 0), self.nc[a] - 1)
            c[a] = k
        return c

    @ti.func
    def cell_index(self, c):
        return (c[0] * self.nc[1] + c[1]) * self.nc[2] + c[2]

    @ti.func
    def min_image(self, d):
        """Minimum image of a separation of two wrapped positions (|d_a| < L_a); compare and
        select, no rounding call."""
        for a in ti.static(range(3)):
            if ti.static(self.periodic[a]):
                d[a] += self._image_of(d[a], a)
        return d

    @ti.func
    def _image_of(self, da, a: ti.template()):
        """The minimum-image correction of separation component ``da`` on periodic axis a."""
        L = ti.static(self.length[a])
        return ti.select(da > ti.static(0.5 * L), -L, 0.0) \
            + ti.select(da < ti.static(-0.5 * L), L, 0.0)

    # ------------------------------------------------------------------ the sort
    # Every stage of a rebuild is a body over one index (a slot, a cell, a block of a scan)
    # or a serial step. The plain kernels loop over the bodies, a parallel task a loop;
    # the CPU's pooled rebuild (:class:`~taichi_shock.engine.schedule.PooledRebuild`)
    # claims them in items of one task.
    @ti.func
    def _bin_one(self, i):
        """Slot i's cell (``ncell`` for a hole) into ``cell_of``, counted in ``cell_count``."""
        c = self.ncell
        if self.state.active[i] == 1:
            x, moved = self._wrap_any(self.state.position[i])
            if moved:  # rare: a position placed off the box
                self.state.position[i] = x
            c = self.cell_index(self.cell_coords(x))
        self.cell_of[i] = c
        ti.atomic_add(self.cell_count[c], 1)

    @ti.func
    def _bin_func(self, n):
        for c in range(self.ncell + 1):
            self.cell_count[c] = 0
        for i in range(n):
            self._bin_one(i)

    @ti.func
    def _wrap_any(self, x):
        """(x wrapped into [lower, upper) on the periodic axes from any distance, 1 if that
        moved it else 0)."""
        moved = 0
        for a in ti.static(range(3)):
            if ti.static(self.periodic[a]):
                lo = ti.static(self.lo[a])
                L = ti.static(self.length[a])
                if x[a] < lo or x[a] >= lo + L:
                    moved = 1
                    x[a] -= L * ti.floor((x[a] - lo) / L)
                    if x[a] >= lo + L:  # rounding of a tiny negative offset
                        x[a] -= L
                    if x[a] < lo:
                        x[a] = lo
        return x, moved

    @ti.func
    def _scan_func(self):
        """cell_start = exclusive prefix sum of cell_count (ncell + 1 entries)."""
        self._exclusive_scan(self.cell_count, self.block_sum, self.cell_start, self.ncell + 1)

    @ti.func
    def _block_total(self, count: ti.template(), block_sum: ti.template(), b, m):
        """block_sum[b] = the sum of block b of count[:m] (blocks of SCAN_BLOCK)."""
        B = ti.static(self.SCAN_BLOCK)
        acc = 0
        for k in range(b * B, ti.min((b + 1) * B, m)):
            acc += count[k]
        block_sum[b] = acc

    @ti.func
    def _scan_totals(self, block_sum: ti.template(), start: ti.template(), m):
        """Serial: the block totals into each block's start (exclusive), start[m] = all."""
        B = ti.static(self.SCAN_BLOCK)
        acc = 0
        for b in range((m + B - 1) // B):
            v = block_sum[b]
            block_sum[b] = acc
            acc += v
        start[m] = acc

    @ti.func
    def _block_fill(self, count: ti.template(), block_sum: ti.template(),
                    start: ti.template(), b, m, clear: ti.template()):
        """start[k] for block b of [0, m) from its block's start; ``clear`` zeroes count[k]
        once read."""
        B = ti.static(self.SCAN_BLOCK)
        acc = block_sum[b]
        for k in range(b * B, ti.min((b + 1) * B, m)):
            start[k] = acc
            acc += count[k]
            if ti.static(clear):
                count[k] = 0

    @ti.func
    def _exclusive_scan(self, count: ti.template(), block_sum: ti.template(),
                        start: ti.template(), m):
        """start[k] = sum(count[:k]) for k in [0, m], blocked: parallel block sums, one serial
        pass over the blocks, parallel fill. Serves the cell list and the CSR rows."""
        B = ti.static(self.SCAN_BLOCK)
        nb = (m + B - 1) // B
        for b in range(nb):
            self._block_total(count, block_sum, b, m)
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._scan_totals(block_sum, start, m)
        for b in range(nb):
            self._block_fill(count, block_sum, start, b, m, False)

    @ti.func
    def _scatter_one(self, i):
        c = self.cell_of[i]
        k = ti.atomic_add(self.cell_count[c], 1)
        self.order[self.cell_start[c] + k] = i

    @ti.func
    def _order_cell(self, c):
        """Deterministic order inside cell c: by old slot (cells hold a few particles)."""
        s = self.cell_start[c]
        e = self.cell_start[c + 1]
        for a in range(s + 1, e):
            v = self.order[a]
            b = a - 1
            while b >= s and self.order[b] > v:
                self.order[b + 1] = self.order[b]
                b -= 1
            self.order[b + 1] = v

    @ti.func
    def _order_holes(self, n):
        """Serial: the holes (inactive slots) in slot order, after the active particles."""
        if self.cell_count[self.ncell] > 0:
            w = self.cell_start[self.ncell]
            for i in range(n):
                if self.cell_of[i] == self.ncell:
                    self.order[w] = i
                    w += 1

    @ti.func
    def _scatter_func(self, n):
        for c in range(self.ncell + 1):
            self.cell_count[c] = 0
        for i in range(n):
            self._scatter_one(i)
        for c in range(self.ncell):
            self._order_cell(c)
        self._order_holes(n)

    @ti.func
    def _permute_out(self, k):
        """Every field's slot order[k] into its scratch slot k."""
        o = self.order[k]
        for pair in ti.static(self._pairs):
            pair[1][k] = pair[0][o]

    @ti.func
    def _permute_in(self, k):
        for pair in ti.static(self._pairs):
            pair[0][k] = pair[1][k]

    @ti.func
    def _permute_func(self, n):
        # all fields in one pass each way (two parallel tasks, whatever the field count)
        for k in range(n):
            self._permute_out(k)
        for k in range(n):
            self._permute_in(k)

    @ti.kernel
    def _sort(self, n: ti.i32) -> ti.i32:
        """Bin, counting sort, permute every state field; returns the active count."""
        self._bin_func(n)
        self._scan_func()
        self._scatter_func(n)
        self._permute_func(n)
        return self.cell_start[self.ncell]

    # ------------------------------------------------------------------ compaction
    def compact_state(self) -> int:
        """Remove the holes of the state (slots in [0, n) with ``active`` 0), keeping the
        order of the survivors; returns the number removed. A parallel stable compaction:
        the exclusive scan of the active flags gives each survivor its new slot, every
        per-particle field goes to its scratch buffer there and back into [0, n_active);
        the slots [n_active, n) keep their data with ``active`` 0. The same slots, bit for
        bit, as the serial :meth:`ParticleState.compact
        <taichi_shock.engine.state.ParticleState.compact>`, in four parallel passes."""
        st = self.state
        if st.n == 0:
            return 0
        new_n = int(self._compact_kernel(st.n))
        removed = st.n - new_n
        st.n = new_n
        return removed

    @ti.kernel
    def _compact_kernel(self, n: ti.i32) -> ti.i32:
        for i in range(n):
            self.keep[i] = ti.select(self.state.active[i] == 1, 1, 0)
        self._exclusive_scan(self.keep, self.keep_block_sum, self.keep_dest, n)
        for i in range(n):
            if self.keep[i] == 1:
                d = self.keep_dest[i]
                for pair in ti.static(self._pairs):
                    pair[1][d] = pair[0][i]
        for k in range(self.keep_dest[n]):
            for pair in ti.static(self._pairs):
                pair[0][k] = pair[1][k]
        for i in range(n):
            if i >= self.keep_dest[n]:
                self.state.active[i] = 0
        return self.keep_dest[n]

    # ------------------------------------------------------------------ neighbour cells
    @ti.func
    def _wrap_cell(self, k, a: ti.template()):
        """Neighbour-cell coordinate on axis a: wrapped (periodic) or -1 when outside."""
        r = k
        if ti.static(self.periodic[a]):
            if r < 0:
                r += self.nc[a]
            elif r >= self.nc[a]:
                r -= self.nc[a]
        else:
            if r < 0 or r >= self.nc[a]:
                r = -1
        return r

    @ti.func
    def _image(self, k, a: ti.template()):
        """The periodic image shift of neighbour-cell coordinate k (before wrapping) on axis
        a: +L below the first cell, -L past the last, else 0."""
        sh = 0.0
        if ti.static(self.periodic[a]):
            L = ti.static(self.length[a])
            sh = ti.select(k < 0, L, 0.0) + ti.select(k >= self.nc[a], -L, 0.0)
        return sh

    @ti.func
    def _layer_start(self, ix):
        """First sorted slot of cell layer ``ix`` (x-major cells; ``ix = nc[0]``: n_active)."""
        return self.cell_start[ti.min(ix * ti.static(self.nc[1] * self.nc[2]), self.ncell)]

    @ti.func
    def _layer_of(self, slot):
        """The cell layer holding sorted slot ``slot`` (the last layer starting at or before
        it: empty layers start where the next one does)."""
        return group_of(self.cell_start, ti.static(self.nc[1] * self.nc[2]), self.ncell,
                        self.nc[0], slot)

    @ti.func
    def row_reach(self, a, b):
        """A slot interval [lo, hi) holding every list neighbour of the sorted slots [a, b)
        (a < b), so also every slot whose row reads one of them (the list is symmetric).

        Neighbours lie in the cells next to a particle's cell at the build (cells are at
        least the list cutoff wide), so in the x-layers from one before a's to one after
        (b - 1)'s. Over a periodic x the interval is unwrapped: lo < 0 stands for the last
        layer's slots (minus n_active), hi > n_active for the first layer's. hi - lo >=
        n_active when it covers every slot."""
        nx = ti.static(self.nc[0])
        na = self._layer_start(nx)
        la = self._layer_of(a) - 1
        lb = self._layer_of(b - 1) + 1
        lo = 0
        hi = na
        if ti.static(self.periodic[0]):
            if lb - la + 1 < nx:
                if la >= 0:
                    lo = self._layer_start(la)
                else:
                    lo = self._layer_start(nx - 1) - na
                if lb + 1 <= nx:
                    hi = self._layer_start(lb + 1)
                else:
                    hi = self._layer_start(1) + na
        else:
            lo = self._layer_start(ti.max(la, 0))
            hi = self._layer_start(ti.min(lb + 1, nx))
        return lo, hi

