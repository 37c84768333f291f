"""VerletList: the full Verlet list with skin: its rows, their CSR compression, the rebuild, growth.

The list is a *full* list (each pair appears for both partners): each particle sums its own
force, so the force kernel needs no atomics and no zeroing pass. Row ``i`` is
``nbr[i * (K + 1) : i * (K + 1) + nbr_count[i]]`` (a spare slot per row takes the build's
unconditional writes, see :meth:`VerletList._scan_slots`); ``K`` grows on the host when some
row overflows (the build is then redone), so no neighbour is ever dropped. The compressed
rows (CSR) are what the force passes read.

A rebuild sorts the state by cell first (:mod:`taichi_shock.engine.cells`: every
per-particle field is permuted, so slot numbers change), and lays out the slabs and chunks
of the rebuild criterion (:mod:`taichi_shock.engine.criterion`). With the pooled schedule
(the CPU's) its stages run as pooled tasks (:class:`~taichi_shock.engine.schedule.PooledRebuild`),
with the plain one (a GPU's) as plain kernels.
"""

import numpy as np
import taichi as ti

from taichi_shock.engine.cells import CellSort
from taichi_shock.engine.criterion import RebuildCriterion
from taichi_shock.engine.geometry import Box
from taichi_shock.engine.schedule import PooledRebuild, pool_workers, resolve_schedule

GPU_MIN_CHUNKS = 4 * 132 * 64
"""Chunks (one GPU thread each in the drift's bounds and the check) a list keeps at least
when the capacity allows: 4 x the SM count x the warps an SM holds, on an H100 (132 SMs, 64
warps each): 33,792."""

GPU_CHUNK_RANGE = (4, 16)
"""The shortest and longest chunks :func:`gpu_chunk` picks."""


def gpu_chunk(capacity: int) -> int:
    """Slots per chunk on a GPU for a state of ``capacity`` slots: the largest power of two in
    :data:`GPU_CHUNK_RANGE` that leaves at least :data:`GPU_MIN_CHUNKS` chunks, else the
    shortest: 4 below 270,336 slots (the paper's 135k-270k particles: 34k-68k threads), 8
    below 540,672, 16 from there (62,500 threads at 1e6). The CPU's chunks do not follow it."""
    lo, hi = GPU_CHUNK_RANGE
    c = lo
    while 2 * c <= hi and int(capacity) // (2 * c) >= GPU_MIN_CHUNKS:
        c *= 2
    return c


class NeighborOverflowError(RuntimeError):
    """A neighbour structure could not hold every neighbour and could not grow."""


@ti.data_oriented
class VerletList(PooledRebuild, RebuildCriterion, CellSort):
    """Cell list + full Verlet list with skin over a
    :class:`~taichi_shock.engine.state.ParticleState`.

    ``cutoff`` is the contact distance (1 d for unit spheres), ``skin`` the Verlet skin.
    Call :meth:`rebuild` (which also sorts the state by cell); :meth:`needs_rebuild` after
    positions moved (the drift kernel fills the displacement bounds, see
    :mod:`taichi_shock.engine.criterion`). ``schedule`` (:func:`.schedule.resolve_schedule`):
    "pooled" runs the rebuild in pooled tasks and merges the check serially (the CPU's
    default), "plain" runs the plain kernels and the parallel check (a GPU's, the only one
    there). The chunk lengths follow the arch, not the schedule: both schedules on one arch
    check the same chunks, so they give the same lists and bounds bit for bit.
    """

    RUN_CHUNK = 64
    """Slots per chunk of the lists that ``DEMEngine.run`` builds on the CPU (at least
    ``chunk``)."""
    GPU_CHUNK = None
    """Slots per chunk on a GPU: None (default) follows the capacity (:func:`gpu_chunk`); an
    int fixes it (``tools/gpu_chunk_sweep.py`` compares values)."""

    def __init__(self, state, box: Box, cutoff: float = 1.0, skin: float = 0.1,
                 max_neighbors: int = 16, slab_cells: int = 4, chunk: int | None = None,
                 schedule: str = "auto"):
        if skin <= 0:
            raise ValueError(f"skin must be > 0, got {skin}")
        self.schedule = resolve_schedule(schedule)
        self.state = state
        self.box = box
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.list_cutoff = self.cutoff + self.skin
        self._init_cells(state, box, self.list_cutoff)
        arch_is_cuda = ti.lang.impl.current_cfg().arch == ti.cuda
        if chunk is None:
            if arch_is_cuda:
                chunk = int(self.GPU_CHUNK or gpu_chunk(state.capacity))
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
        self.capacity = cap
        self._init_criterion(state, slab_cells, parallel_check=self.schedule == "plain")
        self._init_pool_rebuild()
        self.nbr_count = ti.field(ti.i32, cap)
        self.max_count = ti.field(ti.i32, ())
        # compressed rows (CSR): row i is csr[row_start[i] : row_start[i + 1]]
        self.row_start = ti.field(ti.i32, cap + 1)
        self.pblock_sum = ti.field(ti.i32, (cap + self.SCAN_BLOCK - 1) // self.SCAN_BLOCK + 1)
        self.nnz = 0
        self._csr_fb = None
        self.csr = None
        self.csr_capacity = 0
        self.K = 0
        self._fb = None
        self.nbr = None
        self._allocate_rows(max(1, int(max_neighbors)))  # and the CSR
        self.n_active = 0
        self.rebuilds = 0
        self.grows = 0
        self._reset_bounds()

    def _pool_workers(self) -> int:
        """Loop iterations of the pooled rebuild (:func:`.schedule.pool_workers`); 0: the
        plain kernels (the plain schedule)."""
        return pool_workers() if self.schedule == "pooled" else 0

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

        The plain schedule (a GPU's) takes three launches: sort (bin, scan, scatter,
        permute), build, rows + finish. The pooled one (the CPU's) two, in three parallel
        tasks instead of ~20 (each a wake-up of the thread pool, a third of a rebuild's time
        at 1e4 particles): the sort in one pooled task and the build
        (:meth:`_sort_and_build_pool`), the rows in one pooled task (:meth:`_rows_pool`).
        A row that overflows grows the rows, and the CSR with them (it holds K entries a
        slot, so the compressed rows always fit), and builds them again."""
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

    # ------------------------------------------------------------------ rows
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
        ok = 1
        for a in ti.static(range(3)):
            if ti.static(self.periodic[a]):
                m = ti.static(rc)
                lo = ti.static(self.lo[a])
                hi = ti.static(self.lo[a] + self.length[a])
                ok &= ti.select((x[a] >= lo + m) & (x[a] <= hi - m), 1, 0)
        return ok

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
        in a bed, too irregular for branch prediction."""
        rl2 = ti.static(self.list_cutoff * self.list_cutoff)
        row = i * (K + 1)
        for j in range(a, b):
            d = xi - self.state.position[j]
            for ax in ti.static(range(3)):
                if ti.static(self.periodic[ax] and self.nc[ax] < 5):
                    d[ax] += self._image_of(d[ax], ax)
                elif ti.static(self.periodic[ax]):
                    d[ax] += shift[ax]
            nbr[row + ti.min(cnt, K)] = j
            cnt += ti.select(d.dot(d) < rl2, 1, 0) * ti.select(j != i, 1, 0)
        return cnt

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
    def _finish_func(self, n, chunk):
        for i in range(n):
            self.x_ref[i] = self.state.position[i]
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._lay_slabs(chunk)
        if ti.static(self.parallel_check):
            for c in range(self.nchunks[None]):
                self._fill_chunk_of(c, chunk)
