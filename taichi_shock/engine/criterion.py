"""The Verlet list's rigorous rebuild criterion: displacement bounds per chunk and slab; the check.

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
serial pass per step that merges the chunks into their slabs and tests the slabs (with the
plain schedule, a GPU's, the merge runs in parallel, chunks into groups and groups into
slabs, before the serial test: :attr:`RebuildCriterion.parallel_check`).

A chunk's bounds need not be measured against the build positions at every step: if its
displacements lay in a box B and had lengths up to m at one check, and this step's
displacements dt v lie in a box S with lengths up to m_S, they now lie in B + S (the
Minkowski sum: add the corners) with lengths up to m + m_S. ``DEMEngine.run``'s passes
after a launch's first do that in f64 (``DEMEngine.stepped_bounds``): the step bounds are
padded for the rounding of the positions and the sums for their own, so the result still
contains the measured bounds, and the passes read no build positions. Per chunk of 64 slots
the sum stays tight: a chunk's fastest particle is mostly the one that has moved furthest.
"""

import taichi as ti

from taichi_shock.engine.cells import group_of


def unit_roundoff(dtype) -> float:
    """The unit roundoff u of a Taichi float type: |fl(x) - x| <= u |x|."""
    return 2.0 ** -53 if dtype == ti.f64 else 2.0 ** -24


@ti.func
def _merged(lo, hi, m2, lo2, hi2, m22):
    """Two displacement bounds (box corners lo / hi, largest |dx|^2) merged into one."""
    return ti.min(lo, lo2), ti.max(hi, hi2), ti.max(m2, m22)


class RebuildCriterion:
    """The displacement bounds and the rebuild check over the sorted slots of a
    :class:`~taichi_shock.engine.cells.CellSort`: a base of
    :class:`~taichi_shock.engine.verlet.VerletList` (its Taichi funcs and kernels are the
    list's). The drift stores each chunk's bounds (:meth:`track_chunk`), the check merges
    them into the slabs and tests the slabs (:meth:`check_func`)."""

    CHECK_GROUP = 64
    """Chunks per group of the parallel check (groups never straddle a slab)."""

    def _init_criterion(self, state, slab_cells: int, parallel_check: bool) -> None:
        """The slab, chunk and group tables and their bounds (``self.chunk`` slots a chunk
        at most); ``parallel_check``: merge the chunks in parallel (:meth:`check_func`)."""
        nc = self.nc
        cap = state.capacity
        dt = state.dtype
        self.slab_cells = max(1, min(int(slab_cells), nc[0]))
        self.nslab = (nc[0] + self.slab_cells - 1) // self.slab_cells
        # narrowest slab that can lie *between* two others (the last one may be short, and
        # with periodic x it can sit between slab nslab-2 and slab 0)
        last = nc[0] - (self.nslab - 1) * self.slab_cells
        narrow = min(self.slab_cells, last) if self.periodic[0] else self.slab_cells
        self.slab_width = narrow * self.h[0]
        self.max_chunks = cap // self.chunk + self.nslab + 2
        self.x_ref = ti.Vector.field(3, dt, cap)  # the positions at the build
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
        self.parallel_check = bool(parallel_check)
        """How :meth:`check_func` merges the chunks' bounds: in parallel (the plain
        schedule's, a GPU's: its single thread merging the ~62,500 chunks of 1e6 particles
        would take milliseconds a pass, more than the pass itself) or serially (the pooled
        schedule's, the CPU's). The same result bit for bit."""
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

    # ------------------------------------------------------------------ host API
    def needs_rebuild(self) -> bool:
        """Evaluate the rigorous criterion on the bounds the drift accumulated; resets them."""
        return bool(self._check())

    # ------------------------------------------------------------------ displacements
    @ti.func
    def displacement_image(self, d):
        """:meth:`min_image` of a displacement since the build, the same value, with a
        branch per periodic axis instead of the selects: a particle has wrapped since the
        build (the only case with a correction) on a tiny fraction of the slots, so the
        branch is predicted and costs less than two selects."""
        for a in ti.static(range(3)):
            if ti.static(self.periodic[a]):
                if ti.abs(d[a]) > ti.static(0.5 * self.length[a]):
                    d[a] += self._image_of(d[a], a)
        return d

    # ------------------------------------------------------------------ slabs and chunks
    @ti.func
    def _lay_slabs(self, chunk):
        """Serial: slabs = contiguous ranges of sorted slots; chunks never straddle a slab;
        groups of CHECK_GROUP chunks start at the slab's first chunk. The pooled schedule
        (the CPU's) fills the slabs' chunks here too, the plain one (a GPU's) in parallel
        after it (:meth:`_fill_chunk_of`: one GPU thread over the ~62,500 chunks of 1e6
        particles takes milliseconds). Resets the slabs' bounds."""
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

    # ------------------------------------------------------------------ the check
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
        :attr:`parallel_check` (the plain schedule) two parallel tasks that merge the chunks into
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
