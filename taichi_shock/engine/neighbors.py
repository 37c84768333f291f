"""Neighbour search: a cell list (counting sort into cells) feeding a Verlet list with a skin.

Layout
------
At every rebuild the particles are binned into cells of side >= ``cutoff + skin`` (cell
index x-major: ``c = (ix * ny + iy) * nz + iz``), counting-sorted by cell (deterministic:
ties inside a cell are ordered by old slot), and *every per-particle field of the state is
permuted into that order* on the device. After a rebuild slots ``[0, n_active)`` hold the
active particles in cell order and ``[n_active, n)`` the holes (inactive slots). Anything that
holds slot numbers across a rebuild must therefore use ``state.pid`` instead.

The Verlet list is a *full* list (each pair appears for both partners): each particle sums
its own force, so the force kernel needs no atomics and no zeroing pass. Row ``i`` is
``nbr[i * (K + 1) : i * (K + 1) + nbr_count[i]]`` (a spare slot per row takes the build's
unconditional writes, see ``_scan_slots``); ``K`` grows on the host when some row overflows
(the build is then redone), so no neighbour is ever dropped.

Axes are periodic (minimum image; the box must hold >= 3 cells on such an axis) or open:
positions outside ``[lower, upper]`` of an open axis are clamped into the edge cells (correct,
only slower when many particles are out there). On a periodic axis every rebuild wraps a
position placed outside ``[lower, upper)`` back in (the drift keeps them there between
rebuilds): the build's image shifts and the force rows' image-free test
(:meth:`VerletList.image_free`) rely on wrapped positions.

Rebuild criterion (rigorous)
----------------------------
Let ``dx_i`` be the displacement of particle i since the last build and ``r_c`` the contact
distance (1 d). A pair missing from the list had ``r_ij > r_c + s`` (s = skin) at the build,
and ``r_ij(t) >= r_ij(t0) - |dx_i - dx_j|``, so it cannot touch while ``|dx_i - dx_j| < s``.
For *any* common vector ``c``, ``|dx_i - dx_j| <= |dx_i - c| + |dx_j - c|``; bounding the
displacements of a set of particles by their axis-aligned box B, every pair inside the set
has ``|dx_i - dx_j| <= diag(B)``, and with ``c = 0`` also ``<= 2 max |dx|``. ``diag(B)`` is
blind to a common translation: in the shock-attached frame, where every particle streams at
up to u0 (~0.03 d per step), ``max |dx| > s/2`` would trigger a rebuild every ~2 steps, while
``diag(B)`` only grows with velocity *differences*.

To keep the large velocity difference between the free stream (u0) and the relaxed particles
(u_e ~ 0.2 u0) far behind the shock from counting, the x range is cut into slabs of
``slab_cells`` cells (width w >= r_c + s; slab membership from the build-time position,
edge slabs open-ended). Per slab we track the box B_s of displacements and ``m_s = max|dx|``.
Then the list is still valid when

1. for every slab s and every adjacent pair (s, s+1) (cyclic if x is periodic):
   ``min(diag(B_s u B_{s+1}), m_s + m_{s+1}) < s``   (pairs in the same or adjacent slabs);
2. ``min(diag(B_all), 2 max_s m_s) < w - r_c``          (pairs two or more slabs apart: their
   x separation at the build exceeded the full slab between them, w, so they need a relative
   displacement of at least w - r_c to touch).

Both bounds are rigorous for every pair, so taking the minimum of two of them is too. The
check costs one reduction fused into the drift (one chunk of contiguous sorted slots lies in
one slab: each chunk reduces in registers and stores its 7 bounds, no atomics) and one small
serial pass per step that merges the chunks into their slabs and tests the slabs (on a GPU
the merge runs in parallel, chunks into groups and groups into slabs, before the serial
test: :attr:`VerletList.PARALLEL_CHECK`).

A chunk's bounds need not be measured against the build positions at every step: if its
displacements lay in a box B and had lengths up to m at one check, and this step's
displacements dt v lie in a box S with lengths up to m_S, they now lie in B + S (the
Minkowski sum: add the corners) with lengths up to m + m_S. ``DEMEngine.run``'s passes
after a launch's first do that (``DEMEngine.stepped_bounds``): the step bounds are
padded for the rounding of the positions and the sums for their own, so the result still
contains the measured bounds, and the passes read no build positions. Per chunk of 64 slots
the sum stays tight: a chunk's fastest particle is mostly the one that has moved furthest.
"""

import math

import numpy as np
import taichi as ti

from taichi_shock.engine.geometry import Box
from taichi_shock.engine.schedule import PAD, is_worker, pool_workers, wait_at_least


class NeighborOverflowError(RuntimeError):
    """A neighbour structure could not hold every neighbour and could not grow."""


def unit_roundoff(dtype) -> float:
    """The unit roundoff u of a Taichi float type: |fl(x) - x| <= u |x|."""
    return 2.0 ** -53 if dtype == ti.f64 else 2.0 ** -24


@ti.func
def _merged(lo, hi, m2, lo2, hi2, m22):
    """Two displacement bounds (box corners lo / hi, largest |dx|^2) merged into one."""
    return ti.min(lo, lo2), ti.max(hi, hi2), ti.max(m2, m22)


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


@ti.data_oriented
class VerletList:
    """Cell list + full Verlet list with skin over a :class:`~taichi_shock.engine.state.ParticleState`.

    ``cutoff`` is the contact distance (1 d for unit spheres), ``skin`` the Verlet skin.
    Call :meth:`rebuild` (which also sorts the state by cell); :meth:`needs_rebuild` after
    positions moved (the drift kernel fills the displacement bounds, see module docstring).
    """

    SCAN_BLOCK = 256
    IMAGE_SHIFT = True
    """The build adds each wrapped cell's periodic image shift (axes of >= 5 cells) instead
    of a per-candidate minimum image; the same rows. False only for the A/B of
    ``tools/list_build_bench.py --ab`` (read when the build compiles)."""
    RUN_CHUNK = 64
    """Slots per chunk of the lists that ``DEMEngine.run`` builds on the CPU (at least
    ``chunk``)."""
    IMAGE_FREE = True
    """Force rows of slots at least r_c inside every periodic face skip the minimum image
    (:meth:`image_free`), and the displacement since the build corrects its image by a
    branch (:meth:`displacement_image`); the same values bit for bit. False only for the
    A/B of ``tools/dem_pool_ab.py --compare image`` (read when the passes compile)."""

    PARALLEL_CHECK = None
    """How :meth:`check_func` merges the chunks' displacement bounds: None (auto) in
    parallel on a GPU, serially on the CPU; True / False force one (the tests compare the
    two on every arch). A GPU's single thread merging the ~62,500 chunks of 1e6 particles
    would take milliseconds a pass, more than the pass itself."""
    POOLED_REBUILD = None
    """How :meth:`rebuild` runs on the CPU: None (auto) and True in pooled tasks
    (:meth:`_sort_and_build_pool`, :meth:`_rows_pool`), False as the plain kernels (a
    GPU's, always); the tests compare the two."""
    CHECK_GROUP = 64
    """Chunks per group of the parallel check (groups never straddle a slab)."""
    GPU_CHUNK = 16
    """Slots per chunk on a GPU (one thread walks a chunk: 16 gives 62,500 threads at 1e6
    particles); not yet measured on a GPU, ``tools/gpu_chunk_sweep.py`` compares values."""

    def __init__(self, state, box: Box, cutoff: float = 1.0, skin: float = 0.1,
                 max_neighbors: int = 16, slab_cells: int = 4, chunk: int | None = None):
        if skin <= 0:
            raise ValueError(f"skin must be > 0, got {skin}")
        self.state = state
        self.box = box
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.list_cutoff = self.cutoff + self.skin
        L = box.lengths
        nc = []
        for a in range(3):
            k = max(1, int(math.floor(L[a] / self.list_cutoff)))
            if box.periodic[a] and k < 3:
                raise ValueError(
                    f"periodic axis {a} of length {L[a]:g} holds {k} cells of side "
                    f"cutoff + skin = {self.list_cutoff:g}; at least 3 are needed "
                    f"(length >= {3 * self.list_cutoff:g})")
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
        self.slab_cells = max(1, min(int(slab_cells), nc[0]))
        self.nslab = (nc[0] + self.slab_cells - 1) // self.slab_cells
        # narrowest slab that can lie *between* two others (the last one may be short, and
        # with periodic x it can sit between slab nslab-2 and slab 0)
        last = nc[0] - (self.nslab - 1) * self.slab_cells
        narrow = min(self.slab_cells, last) if box.periodic[0] else self.slab_cells
        self.slab_width = narrow * self.h[0]
        arch_is_cuda = ti.lang.impl.current_cfg().arch == ti.cuda
        if chunk is None:
            if arch_is_cuda:
                chunk = int(self.GPU_CHUNK)
            else:
                # Taichi's CPU backend runs a loop of <= 512 iterations whose bound is read
                # from a field on one thread: keep more than 1024 chunks when the state allows
                # (32 particles per chunk from 32k slots up, down to 4 for small states)
                chunk = max(4, min(32, state.capacity // 1024))
        self.chunk = int(chunk)
        # run()'s passes (the pooled kernel, or one thread) need no chunk count per thread:
        # there a chunk's fixed cost (its bounds' stores and merge, the loop's start) is all
        # that the size changes, so they take longer chunks
        self.run_chunk = self.chunk if arch_is_cuda else max(self.chunk, self.RUN_CHUNK)
        cap = state.capacity
        dt = state.dtype
        self.capacity = cap
        self.max_chunks = cap // self.chunk + self.nslab + 2

        self.cell_count = ti.field(ti.i32, self.ncell + 1)
        self.cell_start = ti.field(ti.i32, self.ncell + 2)
        nblocks = (self.ncell + 1 + self.SCAN_BLOCK - 1) // self.SCAN_BLOCK
        self.nblocks = nblocks
        self.block_sum = ti.field(ti.i32, nblocks + 1)
        self.cell_of = ti.field(ti.i32, cap)
        self.order = ti.field(ti.i32, cap)
        self.nbr_count = ti.field(ti.i32, cap)
        self.x_ref = ti.Vector.field(3, dt, cap)
        self.max_count = ti.field(ti.i32, ())
        self.slab_start = ti.field(ti.i32, self.nslab + 1)
        self.chunk_start = ti.field(ti.i32, self.max_chunks + 1)
        self.chunk_slab = ti.field(ti.i32, self.max_chunks)
        self.nchunks = ti.field(ti.i32, ())
        # displacement bounds per slab: lo (3), hi (3), max |dx|^2
        self.disp_lo = ti.Vector.field(3, dt, self.nslab)
        self.disp_hi = ti.Vector.field(3, dt, self.nslab)
        self.disp_max2 = ti.field(dt, self.nslab)
        # the same per chunk, written by the drift without atomics, merged by the check
        # two sets (``par`` 0 and 1, max_chunks apart): two passes in flight each write
        # their own (DEMEngine's pooled kernel)
        self.chunk_lo = ti.Vector.field(3, dt, 2 * self.max_chunks)
        self.chunk_hi = ti.Vector.field(3, dt, 2 * self.max_chunks)
        self.chunk_max2 = ti.field(dt, 2 * self.max_chunks)
        # each chunk's displacement bounds kept by a check for the next one's stepped
        # bounds (check_body)
        self.kept_lo = ti.Vector.field(3, dt, self.max_chunks)
        self.kept_hi = ti.Vector.field(3, dt, self.max_chunks)
        self.kept_max2 = ti.field(dt, self.max_chunks)
        # the parallel check's groups of chunks (CHECK_GROUP at most, within one slab):
        # group g holds chunks [group_chunk0[g], group_chunk0[g + 1]), slab s the groups
        # [slab_group0[s], slab_group0[s + 1])
        self.parallel_check = arch_is_cuda if self.PARALLEL_CHECK is None \
            else bool(self.PARALLEL_CHECK)
        self.max_groups = self.max_chunks // self.CHECK_GROUP + self.nslab + 2
        self.group_chunk0 = ti.field(ti.i32, self.max_groups + 1)
        self.slab_group0 = ti.field(ti.i32, self.nslab + 1)
        self.slab_chunk0 = ti.field(ti.i32, self.nslab + 1)  # first chunk of each slab
        self.ngroups = ti.field(ti.i32, ())
        self.group_lo = ti.Vector.field(3, dt, self.max_groups)
        self.group_hi = ti.Vector.field(3, dt, self.max_groups)
        self.group_max2 = ti.field(dt, self.max_groups)
        self.last_bound = ti.field(dt, 2)  # (local bound / skin, global bound / (w - rc))
        self.flag = ti.field(ti.i32, ())  # 1: the list may miss a contact, rebuild
        self._psync = ti.field(ti.i32, (2 * self._END + 1) * PAD)  # the pooled rebuild's
        # compressed rows (CSR): row i is csr[row_start[i] : row_start[i + 1]]
        self.row_start = ti.field(ti.i32, cap + 1)
        self.pblock_sum = ti.field(ti.i32, (cap + self.SCAN_BLOCK - 1) // self.SCAN_BLOCK + 1)
        self.nnz = 0
        self._csr_fb = None
        self.csr = None
        self.csr_capacity = 0
        # one scratch buffer per permuted field
        self._pairs = []
        for f in state.per_particle_fields().values():
            if isinstance(f, ti.MatrixField):
                tmp = ti.Vector.field(f.n, f.dtype, cap)
            else:
                tmp = ti.field(f.dtype, cap)
            self._pairs.append((f, tmp))
        self.K = 0
        self._fb = None
        self.nbr = None
        self._allocate_rows(max(1, int(max_neighbors)))  # and the CSR
        self.n_active = 0
        self.rebuilds = 0
        self.grows = 0
        self._reset_bounds()

    # ------------------------------------------------------------------ memory
    def _allocate_rows(self, K: int) -> None:
        if self.capacity * (K + 1) >= 2**31:
            raise NeighborOverflowError(
                f"a neighbour table of {self.capacity} x {K} entries exceeds int32 indexing")
        if self._fb is not None:
            self._fb.destroy()
        fb = ti.FieldsBuilder()
        nbr = ti.field(ti.i32)
        fb.dense(ti.i, self.capacity * (K + 1)).place(nbr)  # K + 1: the spare slot
        self._fb = fb.finalize()
        self.nbr = nbr
        self.K = K
        # the CSR holds every row at its full length, so only a row's overflow grows it:
        # each new field recompiles every kernel that takes it, run()'s pooled one among
        # them, for seconds to a minute in the middle of a run (a dense bed's ~7-12
        # entries a row used to outgrow a CSR sized for 4)
        self._allocate_csr(K * self.capacity)

    def _allocate_csr(self, size: int) -> None:
        if size >= 2**31:
            raise NeighborOverflowError(f"{size} neighbour entries exceed int32 indexing")
        if self._csr_fb is not None:
            self._csr_fb.destroy()
        fb = ti.FieldsBuilder()
        csr = ti.field(ti.i32)
        fb.dense(ti.i, max(1, size)).place(csr)
        self._csr_fb = fb.finalize()
        self.csr = csr
        self.csr_capacity = max(1, size)

    def bytes_per_particle(self) -> float:
        """Device bytes of this structure per particle slot (cells amortised over capacity)."""
        # cell_of, order, nbr_count (+ slack) ints, the row, x_ref; scratch = permuted fields
        fb = 8 if self.state.dtype == ti.f64 else 4
        per_slot = 5 * 4 + (self.K + 1) * 4 + 3 * fb + 4 * self.csr_capacity / self.capacity
        for f, _ in self._pairs:
            n = f.n if isinstance(f, ti.MatrixField) else 1
            per_slot += n * (8 if f.dtype in (ti.f64, ti.i64) else 4)
        cells = (2 * (self.ncell + 2) * 4) / self.capacity
        # per chunk: two sets of displacement bounds and the kept one (7 floats each), its
        # first slot and slab
        chunks = (3 * 7 * fb + 2 * 4) * self.max_chunks / self.capacity
        return per_slot + cells + chunks

    # ------------------------------------------------------------------ host API
    def rebuild(self, chunk: int | None = None) -> None:
        """Sort the state by cell (all its per-particle fields) and rebuild the Verlet list,
        its slabs cut into chunks of ``chunk`` slots (default ``self.chunk``, at least it).

        Three launches on a GPU: sort (bin, scan, scatter, permute), build, rows + finish.
        Two on the CPU, in three parallel tasks instead of ~20 (each a wake-up of the
        thread pool, a third of a rebuild's time at 1e4 particles): the sort in one pooled
        task and the build (:meth:`_sort_and_build_pool`), the rows in one pooled task
        (:meth:`_rows_pool`). A row that overflows grows the rows, and the CSR with them
        (it holds K entries a slot, so the compressed rows always fit), and builds them
        again."""
        chunk = self.chunk if chunk is None else int(chunk)
        if chunk < self.chunk:
            raise ValueError(f"chunk {chunk} < {self.chunk}, the length the chunk table "
                             "was sized for")
        n = self.state.n
        # the list, the cells and the slabs all assume slots in cell order
        workers = self._pool_workers()
        if workers:
            m, n_act = (int(v) for v in self._sort_and_build_pool(n, self.nbr, self.K,
                                                                  workers))
            self.n_active = n_act
        else:
            self.n_active = int(self._sort(n))
            m = -1
        while m < 0 or m > self.K:
            if m > self.K:  # a row overflowed: grow the rows (and the CSR), build again
                self.grows += 1
                self._allocate_rows(int(m * 1.25) + 2)
            self._build(n, self.n_active, self.nbr, self.K)
            m = int(self.max_count[None])
        if workers:
            nnz = int(self._rows_pool(n, self.nbr, self.K, self.csr, self.csr_capacity,
                                      chunk, workers))
        else:
            nnz = int(self._rows_and_finish(n, self.nbr, self.K, self.csr,
                                            self.csr_capacity, chunk))
        self.nnz = nnz
        if self.nnz > self.csr_capacity:  # rows hold <= K entries, the CSR K a slot
            raise NeighborOverflowError(
                f"{self.nnz} list entries overflowed a CSR of {self.csr_capacity} "
                f"({self.K} a slot): the rows' compression left it unwritten (a bug)")
        self.rebuilds += 1

    def needs_rebuild(self) -> bool:
        """Evaluate the rigorous criterion on the bounds the drift accumulated; resets them."""
        return bool(self._check())

    def neighbor_counts(self) -> np.ndarray:
        return self.nbr_count.to_numpy()[: self.state.n]

    def pairs(self) -> set[tuple[int, int]]:
        """The list as a set of slot pairs (i < j) in the current slot order (for tests)."""
        n = self.state.n
        start = self.row_start.to_numpy()[: n + 1]
        csr = self.csr.to_numpy()
        out = set()
        for i in range(n):
            for j in csr[start[i]:start[i + 1]]:
                out.add((min(i, int(j)), max(i, int(j))))
        return out

    # ------------------------------------------------------------------ Taichi funcs
    @ti.func
    def cell_coords(self, x):
        c = ti.Vector([0, 0, 0])
        for a in ti.static(range(3)):
            t = (x[a] - self.lo[a]) * self.inv_h[a]
            t = ti.min(ti.max(t, -1.0), ti.static(float(self.nc[a])))
            k = ti.cast(ti.floor(t), ti.i32)
            if ti.static(self.periodic[a]):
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
    def displacement_image(self, d):
        """:meth:`min_image` of a displacement since the build, the same value, with a
        branch per periodic axis instead of the selects: a particle has wrapped since the
        build (the only case with a correction) on a tiny fraction of the slots, so the
        branch is predicted and costs less than two selects."""
        if ti.static(not self.IMAGE_FREE):
            d = self.min_image(d)
        else:
            for a in ti.static(range(3)):
                if ti.static(self.periodic[a]):
                    if ti.abs(d[a]) > ti.static(0.5 * self.length[a]):
                        d[a] += self._image_of(d[a], a)
        return d

    @ti.func
    def image_free(self, x, rc: ti.template()):
        """1 when the contact forces on a slot at ``x`` need no minimum image: on every
        periodic axis x lies at least the contact distance ``rc`` (r_c) inside the box,
        else 0.

        Why, with no assumption on the list: a neighbour j touches i only if their
        minimum-image separation d has |d_a| < r_c on every axis. From an x that far
        inside, x - d (j's true image) lies inside the box, so it is j's wrapped position
        and x_i - x_j is d itself, bit for bit (the selects of :meth:`min_image` would add
        0.0). For a pair that does not touch, x_i - x_j is either d, or d shifted by a box
        length on some axis, whose component is then at least L / 2 >= 1.5 (r_c + skin) >
        r_c: not a contact either. So every row force is the same, bit for bit."""
        ok = 0
        if ti.static(self.IMAGE_FREE):
            ok = 1
        for a in ti.static(range(3)):
            if ti.static(self.periodic[a]):
                m = ti.static(rc)
                lo = ti.static(self.lo[a])
                hi = ti.static(self.lo[a] + self.length[a])
                ok &= ti.select((x[a] >= lo + m) & (x[a] <= hi - m), 1, 0)
        return ok

    @ti.func
    def _image_of(self, da, a: ti.template()):
        """The minimum-image correction of separation component ``da`` on periodic axis a."""
        L = ti.static(self.length[a])
        return ti.select(da > ti.static(0.5 * L), -L, 0.0) \
            + ti.select(da < ti.static(-0.5 * L), L, 0.0)

    # ------------------------------------------------------------------ kernels
    # Every stage of a rebuild is a body over one index (a slot, a cell, a block of a scan)
    # or a serial step. The plain kernels loop over the bodies, a parallel task a loop;
    # the CPU's pooled rebuild (:meth:`_pool_stages`) claims them in items of one task.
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
    def _scan_slots(self, i, xi, a, b, nbr: ti.template(), K, cnt, shift):
        """Append the slots j in [a, b) within the list cutoff of ``xi`` (j != i) to row i.

        ``shift`` is the periodic image of the range's cell (+-L on an axis where the
        neighbour cell wrapped, else 0): on a periodic axis of at least 5 cells a candidate
        needs the image correction exactly when its cell wrapped, so adding ``shift`` is the
        minimum image, bit for bit, with no compare per candidate. Axes of 3 or 4 cells keep
        the per-candidate :meth:`min_image`.

        Branch-free: every candidate is written to the row's next free slot (or its spare
        slot once K are taken), and the count advances only for a neighbour, so the next
        candidate overwrites a non-neighbour. One candidate in five to eight is a neighbour
        in a bed, too irregular for branch prediction (docs/performance.md, session 7)."""
        rl2 = ti.static(self.list_cutoff * self.list_cutoff)
        row = i * (K + 1)
        for j in range(a, b):
            d = xi - self.state.position[j]
            for ax in ti.static(range(3)):
                if ti.static(self.periodic[ax] and (self.nc[ax] < 5 or not self.IMAGE_SHIFT)):
                    d[ax] += self._image_of(d[ax], ax)
                elif ti.static(self.periodic[ax]):
                    d[ax] += shift[ax]
            nbr[row + ti.min(cnt, K)] = j
            cnt += ti.select(d.dot(d) < rl2, 1, 0) * ti.select(j != i, 1, 0)
        return cnt

    @ti.func
    def _image(self, k, a: ti.template()):
        """The periodic image shift of neighbour-cell coordinate k (before wrapping) on axis
        a: +L below the first cell, -L past the last, else 0."""
        sh = 0.0
        if ti.static(self.periodic[a]):
            L = ti.static(self.length[a])
            sh = ti.select(k < 0, L, 0.0) + ti.select(k >= self.nc[a], -L, 0.0)
        return sh

    @ti.kernel
    def _build(self, n: ti.i32, n_act: ti.i32, nbr: ti.template(), K: ti.i32):
        """Rows of the Verlet list (:meth:`_build_row`)."""
        self.max_count[None] = 0
        for i in range(n):
            self._build_row(i, n_act, nbr, K)

    @ti.func
    def _build_row(self, i, n_act, nbr: ti.template(), K):
        """Row i of the Verlet list. Slots are in cell order, so the three z-neighbour
        cells of an (x, y) column are one contiguous slot range (two where z wraps): 9 to 18
        ranges per particle instead of 27 cells; the order of a row is the same as cell by
        cell (z offsets -1, 0, +1)."""
        ny = ti.static(self.nc[1])
        nz = ti.static(self.nc[2])
        cnt = 0
        if i < n_act:
            xi = self.state.position[i]
            ci = self.cell_coords(xi)
            z0 = ci[2] - 1
            z1 = ci[2] + 1  # inclusive
            pre = -1  # periodic z: a wrapped cell before [z0, z1] (cell nz - 1)
            post = -1  # periodic z: a wrapped cell after it (cell 0)
            if ti.static(self.periodic[2]):
                if z0 < 0:
                    pre = nz - 1
                    z0 = 0
                if z1 >= nz:
                    post = 0
                    z1 = nz - 1
            else:
                z0 = ti.max(z0, 0)
                z1 = ti.min(z1, nz - 1)
            for ox in range(-1, 2):
                jx = self._wrap_cell(ci[0] + ox, 0)
                if jx >= 0:
                    sx = self._image(ci[0] + ox, 0)
                    for oy in range(-1, 2):
                        jy = self._wrap_cell(ci[1] + oy, 1)
                        if jy >= 0:
                            sh = ti.Vector([sx, self._image(ci[1] + oy, 1), 0.0])
                            row = (jx * ny + jy) * nz
                            if pre >= 0:
                                sh[2] = self._image(-1, 2)
                                cnt = self._scan_slots(i, xi, self.cell_start[row + pre],
                                                       self.cell_start[row + pre + 1],
                                                       nbr, K, cnt, sh)
                            sh[2] = 0.0
                            cnt = self._scan_slots(i, xi, self.cell_start[row + z0],
                                                   self.cell_start[row + z1 + 1],
                                                   nbr, K, cnt, sh)
                            if post >= 0:
                                sh[2] = self._image(nz, 2)
                                cnt = self._scan_slots(i, xi, self.cell_start[row + post],
                                                       self.cell_start[row + post + 1],
                                                       nbr, K, cnt, sh)
            if cnt > K:  # rare: only overflowing rows touch the shared counter
                ti.atomic_max(self.max_count[None], cnt)
        self.nbr_count[i] = ti.min(cnt, K)

    @ti.func
    def _row_offsets_func(self, n):
        """row_start = exclusive prefix sum of nbr_count."""
        self._exclusive_scan(self.nbr_count, self.pblock_sum, self.row_start, n)

    @ti.func
    def _compress_row(self, i, n, nbr: ti.template(), K, csr: ti.template(), cap):
        if self.row_start[n] <= cap:
            s = self.row_start[i]
            for k in range(self.nbr_count[i]):
                csr[s + k] = nbr[i * (K + 1) + k]

    @ti.func
    def _compress_func(self, n, nbr: ti.template(), K, csr: ti.template(), cap):
        for i in range(n):
            self._compress_row(i, n, nbr, K, csr, cap)

    @ti.kernel
    def _rows_and_finish(self, n: ti.i32, nbr: ti.template(), K: ti.i32, csr: ti.template(),
                         cap: ti.i32, chunk: ti.i32) -> ti.i32:
        """CSR offsets, compression (when it fits in ``cap``), x_ref, slabs and chunks;
        returns the number of entries."""
        self._row_offsets_func(n)
        self._compress_func(n, nbr, K, csr, cap)
        self._finish_func(n, chunk)
        return self.row_start[n]

    @ti.func
    def _lay_slabs(self, chunk):
        """Serial: slabs = contiguous ranges of sorted slots; chunks never straddle a slab;
        groups of CHECK_GROUP chunks start at the slab's first chunk. The CPU fills the
        slabs' chunks here too, a GPU in parallel after it (:meth:`_fill_chunk_of`: one GPU
        thread over the ~62,500 chunks of 1e6 particles takes milliseconds). Resets the
        slabs' bounds."""
        per = ti.static(self.slab_cells * self.nc[1] * self.nc[2])
        G = ti.static(self.CHECK_GROUP)
        w = 0
        g = 0
        for s in range(self.nslab):
            a = self.cell_start[ti.min(s * per, self.ncell)]
            b = self.cell_start[ti.min((s + 1) * per, self.ncell)]
            self.slab_start[s] = a
            self.slab_chunk0[s] = w
            self.slab_group0[s] = g
            m = (b - a + chunk - 1) // chunk  # the slab's chunks
            if ti.static(not self.parallel_check):
                for j in range(m):
                    self._fill_chunk(w + j, s, j, chunk)
            w += m
            g += (m + G - 1) // G
            self._reset_slab(s)
        self._close_tables(w, g)

    @ti.func
    def _fill_chunk_of(self, c, chunk):
        """Chunk c of the laid-out slabs (their parallel fill)."""
        s = group_of(self.slab_chunk0, 1, self.nslab, self.nslab, c)
        self._fill_chunk(c, s, c - self.slab_chunk0[s], chunk)

    @ti.func
    def _finish_func(self, n, chunk):
        for i in range(n):
            self.x_ref[i] = self.state.position[i]
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._lay_slabs(chunk)
        if ti.static(self.parallel_check):
            for c in range(self.nchunks[None]):
                self._fill_chunk_of(c, chunk)

    # ------------------------------------------------------------------ pooled rebuild
    # the stages of the pooled rebuild, in order; a stage opens when every item of the one
    # before has finished (and its closing step, if any, has run)
    _ZERO, _BIN, _TOTALS, _FILL, _SCATTER, _CELLS, _PERM_OUT, _PERM_IN, _BUILD, \
        _ROW_TOTALS, _ROW_FILL, _COMPRESS, _CHUNKS, _END = range(14)  # 0-8 sort, 9-12 rows
    POOL_ITEM = 256
    """Slots (or chunks) per work item of the pooled rebuild; cells and scans go by
    SCAN_BLOCK."""

    def _pool_workers(self) -> int:
        """Loop iterations of the pooled rebuild (:func:`.pool.pool_workers`); 0: the
        plain kernels (a GPU, or :attr:`POOLED_REBUILD` False)."""
        on = self.POOLED_REBUILD
        return pool_workers() if on is None or on else 0

    @ti.func
    def _stage_items(self, st: ti.template(), n):
        """Work items of stage ``st`` (at least one, so that every stage has a last one to
        finish and open the next)."""
        B = ti.static(self.SCAN_BLOCK)
        P = ti.static(self.POOL_ITEM)
        k = (n + P - 1) // P  # slot stages
        if ti.static(st in (self._ZERO, self._TOTALS, self._FILL)):
            k = (self.ncell + 1 + B - 1) // B
        elif ti.static(st == self._CELLS):
            k = (self.ncell + B - 1) // B
        elif ti.static(st in (self._ROW_TOTALS, self._ROW_FILL)):
            k = (n + B - 1) // B
        elif ti.static(st == self._CHUNKS):
            k = (self.nchunks[None] + P - 1) // P
        return ti.max(k, 1)

    @ti.func
    def _stage_item(self, st: ti.template(), q, n, nbr: ti.template(), K,
                    csr: ti.template(), cap, chunk):
        """Item q of stage st: the bodies of the plain kernels' loops over its range."""
        B = ti.static(self.SCAN_BLOCK)
        P = ti.static(self.POOL_ITEM)
        m = self.ncell + 1
        lo = q * P
        hi = ti.min(lo + P, n)
        if ti.static(st == self._ZERO):
            for c in range(q * B, ti.min((q + 1) * B, m)):
                self.cell_count[c] = 0
        elif ti.static(st == self._BIN):
            for i in range(lo, hi):
                self._bin_one(i)
        elif ti.static(st == self._TOTALS):
            self._block_total(self.cell_count, self.block_sum, q, m)
        elif ti.static(st == self._FILL):
            # the scatter counts again from zero: clear each count once read
            self._block_fill(self.cell_count, self.block_sum, self.cell_start, q, m, True)
        elif ti.static(st == self._SCATTER):
            for i in range(lo, hi):
                self._scatter_one(i)
        elif ti.static(st == self._CELLS):
            for c in range(q * B, ti.min((q + 1) * B, self.ncell)):
                self._order_cell(c)
        elif ti.static(st == self._PERM_OUT):
            for k in range(lo, hi):
                self._permute_out(k)
        elif ti.static(st == self._PERM_IN):
            for k in range(lo, hi):
                self._permute_in(k)
        elif ti.static(st == self._BUILD):
            n_act = self.cell_start[self.ncell]
            for i in range(lo, hi):
                self._build_row(i, n_act, nbr, K)
        elif ti.static(st == self._ROW_TOTALS):
            self._block_total(self.nbr_count, self.pblock_sum, q, n)
        elif ti.static(st == self._ROW_FILL):
            self._block_fill(self.nbr_count, self.pblock_sum, self.row_start, q, n, False)
        elif ti.static(st == self._COMPRESS):
            for i in range(lo, hi):
                self._compress_row(i, n, nbr, K, csr, cap)
                self.x_ref[i] = self.state.position[i]
        elif ti.static(st == self._CHUNKS):
            for c in range(lo, ti.min(lo + P, self.nchunks[None])):
                self._fill_chunk_of(c, chunk)

    @ti.func
    def _close_stage(self, st: ti.template(), n, K, chunk):
        """The serial step after stage st (by the thread that finished its last item);
        returns the next stage."""
        nxt = st + 1
        if ti.static(st == self._TOTALS):
            self._scan_totals(self.block_sum, self.cell_start, self.ncell + 1)
        elif ti.static(st == self._CELLS):
            self._order_holes(n)
        elif ti.static(st == self._ROW_TOTALS):
            self._scan_totals(self.pblock_sum, self.row_start, n)
        elif ti.static(st == self._COMPRESS):
            self._lay_slabs(chunk)
            if ti.static(not self.parallel_check):
                nxt = self._END
        return nxt

    @ti.func
    def _pool_stages(self, first: ti.template(), last: ti.template(), n, nbr: ti.template(),
                     K, csr: ti.template(), cap, chunk, workers):
        """One parallel task whose workers run stages [first, last): each claims the open
        stage's items; the one that finishes its last item runs the stage's serial step
        and opens the next. A worker finds the task done once the open stage is ``last``
        (or _END, which the rows' compression opens when no chunk fill follows it)."""
        pad = ti.static(PAD)
        NS = ti.static(self._END)
        for _w in range(workers):
            if not is_worker(_w):  # the rest of this thread's range: idle
                continue
            st = ti.atomic_add(self._psync[0], 0)
            while st >= first and st < last:
                nit = 1
                for s in ti.static(range(first, last)):
                    if st == s:
                        nit = self._stage_items(s, n)
                q = ti.atomic_add(self._psync[(1 + st) * pad], 1)
                while q < nit:
                    for s in ti.static(range(first, last)):
                        if st == s:
                            self._stage_item(s, q, n, nbr, K, csr, cap, chunk)
                    if ti.atomic_add(self._psync[(1 + NS + st) * pad], 1) + 1 == nit:
                        nxt = st + 1
                        for s in ti.static(range(first, last)):
                            if st == s:
                                nxt = self._close_stage(s, n, K, chunk)
                        ti.atomic_add(self._psync[0], nxt - st)
                    q = ti.atomic_add(self._psync[(1 + st) * pad], 1)
                st = wait_at_least(self._psync, 0, st + 1)  # the open stage only grows

    @ti.func
    def _open_stages(self, first: ti.template(), last: ti.template()):
        """Serial: reset the counters of stages [first, last) and open ``first``."""
        pad = ti.static(PAD)
        NS = ti.static(self._END)
        # counters: [0] the open stage, [1 + st] items of st claimed, [1 + NS + st] finished
        for s in range(first, last):
            self._psync[(1 + s) * pad] = 0
            self._psync[(1 + NS + s) * pad] = 0
        self._psync[0] = first

    @ti.kernel
    def _sort_and_build_pool(self, n: ti.i32, nbr: ti.template(), K: ti.i32,
                             workers: ti.i32) -> ti.types.vector(2, ti.i32):
        """:meth:`_sort` and :meth:`_build` on the CPU: the sort's eight stages and the
        build as ONE pooled parallel task (:mod:`taichi_shock.engine.schedule`, :meth:`_pool_stages`).
        Returns (the longest row, the active count). The sort's stages take no CSR, so
        they pass ``nbr`` in its place; the rows' stages are a kernel of their own, the
        only one to recompile when the CSR grows (one kernel for all stages also
        compiled twice as long)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._open_stages(self._ZERO, self._ROW_TOTALS)
            self.max_count[None] = 0
        self._pool_stages(self._ZERO, self._ROW_TOTALS, n, nbr, K, nbr, 0, 0, workers)
        return ti.Vector([self.max_count[None], self.cell_start[self.ncell]])

    @ti.kernel
    def _rows_pool(self, n: ti.i32, nbr: ti.template(), K: ti.i32, csr: ti.template(),
                   cap: ti.i32, chunk: ti.i32, workers: ti.i32) -> ti.i32:
        """:meth:`_rows_and_finish` on the CPU: its stages as ONE pooled parallel task.
        Returns the number of entries."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._open_stages(self._ROW_TOTALS, self._END)
        self._pool_stages(self._ROW_TOTALS, self._END, n, nbr, K, csr, cap, chunk, workers)
        return self.row_start[n]

    @ti.func
    def _fill_chunk(self, c, s, j, chunk):
        """Chunk c, the j-th of slab s: its first slot, its slab, its group's start if it
        opens one, its bounds reset."""
        self.chunk_start[c] = self.slab_start[s] + j * chunk
        self.chunk_slab[c] = s
        if j % ti.static(self.CHECK_GROUP) == 0:
            self.group_chunk0[self.slab_group0[s] + j // ti.static(self.CHECK_GROUP)] = c
        self._reset_chunk(c)

    @ti.func
    def _close_tables(self, w, g):
        """The sentinels and counts of the slab / chunk / group tables: w chunks, g groups."""
        self.slab_start[self.nslab] = self.cell_start[self.ncell]
        self.slab_chunk0[self.nslab] = w
        self.slab_group0[self.nslab] = g
        self.chunk_start[w] = self.cell_start[self.ncell]
        self.group_chunk0[g] = w
        self.nchunks[None] = w
        self.ngroups[None] = g

    @ti.func
    def _reset_slab(self, s):
        """Slab s's merged displacement bounds to empty."""
        self.disp_lo[s] = ti.Vector([1e30, 1e30, 1e30])
        self.disp_hi[s] = ti.Vector([-1e30, -1e30, -1e30])
        self.disp_max2[s] = 0.0

    @ti.func
    def _reset_chunk(self, c):
        """Chunk c's displacement bounds, both sets, to empty."""
        for par in ti.static(range(2)):
            iw = par * self.max_chunks + c
            self.chunk_lo[iw] = ti.Vector([1e30, 1e30, 1e30])
            self.chunk_hi[iw] = ti.Vector([-1e30, -1e30, -1e30])
            self.chunk_max2[iw] = 0.0

    @ti.kernel
    def _reset_bounds(self):
        for s in range(self.nslab):
            self._reset_slab(s)

    @ti.func
    def _pair_bound(self, s, t):
        lo = ti.min(self.disp_lo[s], self.disp_lo[t])
        hi = ti.max(self.disp_hi[s], self.disp_hi[t])
        b = 0.0
        if lo[0] <= hi[0]:  # not both empty
            diag = (hi - lo).norm()
            b = ti.min(diag, ti.sqrt(self.disp_max2[s]) + ti.sqrt(self.disp_max2[t]))
        return b

    @ti.func
    def check_func(self, stepped, keep):
        """The rebuild criterion (module docstring) into ``flag[None]``; resets the bounds.
        On the chunk bounds of set 0, ``stepped`` and ``keep`` as in :meth:`check_body`.

        Callers reset ``flag[None] = 0`` first; a set flag is left alone (multi-step
        kernels skip everything after it fired). A serial task of its own, or with
        :attr:`parallel_check` (a GPU) two parallel tasks that merge the chunks into
        groups and the groups into slabs, then the serial test of the slabs: the same
        result bit for bit (min and max are exact in any order)."""
        if ti.static(self.parallel_check):
            for g in range(self.ngroups[None]):
                if self.flag[None] == 0:
                    lo, hi, m2 = self._merged_range(self.group_chunk0[g],
                                                    self.group_chunk0[g + 1], 0, stepped, keep)
                    self.group_lo[g] = lo
                    self.group_hi[g] = hi
                    self.group_max2[g] = m2
            for s in range(self.nslab):
                if self.flag[None] == 0:  # an empty slab merges the empty bounds: no-op
                    lo, hi, m2 = self._merged_range(self.slab_group0[s],
                                                    self.slab_group0[s + 1], -1, 0, 0)
                    self._merge_slab(s, lo, hi, m2)
            ti.loop_config(serialize=True)
            for _ in range(1):
                if self.flag[None] == 0:
                    self._test_slabs()
        else:
            ti.loop_config(serialize=True)
            for _ in range(1):
                self.check_body(0, stepped, keep)

    @ti.func
    def _merged_range(self, a, b, par: ti.template(), stepped, keep):
        """Bounds k in [a, b) of one table merged, from empty bounds: the groups' (``par``
        -1), or the chunks' of set ``par`` (:meth:`_chunk_bounds`)."""
        lo = ti.Vector([1e30, 1e30, 1e30], dt=self.disp_lo.dtype)
        hi = -lo
        m2 = ti.cast(0.0, self.disp_max2.dtype)
        for k in range(a, b):
            if ti.static(par < 0):
                lo, hi, m2 = _merged(lo, hi, m2, self.group_lo[k], self.group_hi[k],
                                     self.group_max2[k])
            else:
                klo, khi, km2 = self._chunk_bounds(k, par, stepped, keep)
                lo, hi, m2 = _merged(lo, hi, m2, klo, khi, km2)
        return lo, hi, m2

    @ti.func
    def check_body(self, par, stepped, keep):
        """:meth:`check_func`'s work on the chunk bounds of set ``par`` (0 or 1), for a
        caller already inside a loop body (one thread: the last finisher of a sweep in the
        pooled multi-step kernel).

        With ``stepped`` 1 the chunk bounds are those of one pass's steps, not of the
        displacements since the build: each chunk's displacement bounds are then its
        bounds at the check before (which kept them) plus these (:meth:`_stepped_chunk`).
        With ``keep`` 1 they are kept for the next check."""
        if self.flag[None] == 0:  # once fired, it stays fired until reset
            # chunks of one slab are consecutive: merge each run of them in registers and
            # store the slab once (a load and store of the slab per chunk chained every
            # chunk's merge on the last one's store: 4.2 us a check at 1e4 particles in
            # chunks of 9, 1.9 us merged in registers)
            cur = -1
            lo = ti.Vector([1e30, 1e30, 1e30], dt=self.disp_lo.dtype)
            hi = -lo
            m2 = ti.cast(0.0, self.disp_max2.dtype)
            for c in range(self.nchunks[None]):
                sc = self.chunk_slab[c]
                clo, chi, cm2 = self._chunk_bounds(c, par, stepped, keep)
                if sc != cur:
                    if cur >= 0:
                        self._merge_slab(cur, lo, hi, m2)
                    cur = sc
                    lo = clo
                    hi = chi
                    m2 = cm2
                else:
                    lo, hi, m2 = _merged(lo, hi, m2, clo, chi, cm2)
            if cur >= 0:
                self._merge_slab(cur, lo, hi, m2)
            self._test_slabs()

    @ti.func
    def _chunk_bounds(self, c, par, stepped, keep):
        """Chunk c's displacement bounds from its set ``par``: as stored, or with
        ``stepped`` advanced from the kept ones (:meth:`_stepped_chunk`); kept with
        ``keep``."""
        b = par * self.max_chunks + c
        lo = self.chunk_lo[b]
        hi = self.chunk_hi[b]
        m2 = self.chunk_max2[b]
        if stepped != 0:
            lo, hi, m2 = self._stepped_chunk(c, lo, hi, m2)
        if keep != 0:
            self.kept_lo[c] = lo
            self.kept_hi[c] = hi
            self.kept_max2[c] = m2
        return lo, hi, m2

    @ti.func
    def _stepped_chunk(self, c, ls, hs, m2s):
        """Chunk c's displacement bounds: its kept ones advanced by one pass's step bounds
        (ls, hs, m2s), which cover the rounding of the positions.

        A particle's displacement was d in the kept bounds and is now d + s: it lies in
        [lo_d + ls, hi_d + hs] and |d + s| <= |d| + |s|. These sums are widened by a few
        units in the last place of their terms. (Chunks are never empty.)"""
        u = ti.static(8.0 * unit_roundoff(self.disp_lo.dtype))
        la = self.kept_lo[c]
        ha = self.kept_hi[c]
        ra = ti.sqrt(self.kept_max2[c])
        rs = ti.sqrt(m2s)
        e = u * (ti.max(ti.max(la.norm(), ha.norm()), ra) +
                 ti.max(ti.max(ls.norm(), hs.norm()), rs))
        r = (ra + rs + e) * (1.0 + u)
        return la + ls - e, ha + hs + e, r * r

    @ti.func
    def _test_slabs(self):
        """The criterion on the slabs' merged bounds into ``flag[None]``; resets them."""
        flag = 0
        local = 0.0
        glo = ti.Vector([1e30, 1e30, 1e30])
        ghi = ti.Vector([-1e30, -1e30, -1e30])
        gm2 = 0.0
        for s in range(self.nslab):
            local = ti.max(local, self._pair_bound(s, s))
            if s + 1 < self.nslab:
                local = ti.max(local, self._pair_bound(s, s + 1))
            glo = ti.min(glo, self.disp_lo[s])
            ghi = ti.max(ghi, self.disp_hi[s])
            gm2 = ti.max(gm2, self.disp_max2[s])
        if ti.static(self.periodic[0] and self.nslab >= 2):
            local = ti.max(local, self._pair_bound(self.nslab - 1, 0))
        glob = 0.0
        if glo[0] <= ghi[0]:
            glob = ti.min((ghi - glo).norm(), 2.0 * ti.sqrt(gm2))
        margin = ti.static(self.slab_width - self.cutoff)
        self.last_bound[0] = local / self.skin
        self.last_bound[1] = glob / margin
        if local >= self.skin:
            flag = 1
        if ti.static(self.nslab >= 3) and glob >= margin:
            flag = 1
        for s in range(self.nslab):
            self._reset_slab(s)
        self.flag[None] = flag

    @ti.func
    def _merge_slab(self, s, lo, hi, m2):
        self.disp_lo[s], self.disp_hi[s], self.disp_max2[s] = _merged(
            self.disp_lo[s], self.disp_hi[s], self.disp_max2[s], lo, hi, m2)

    @ti.kernel
    def _check(self) -> ti.i32:
        self.flag[None] = 0
        self.check_func(0, 0)
        return self.flag[None]

    @ti.func
    def track_chunk(self, c, lo, hi, m2, par):
        """Store chunk ``c``'s displacement bounds in set ``par`` (called by the drift; the
        check merges them into the slabs). One writer per chunk: no atomics, no cache-line
        contention between threads on the few slab entries."""
        b = par * self.max_chunks + c
        self.chunk_lo[b] = lo
        self.chunk_hi[b] = hi
        self.chunk_max2[b] = m2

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
