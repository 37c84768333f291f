"""The CPU's work pools: a sequence of small loops as ONE parallel task (the rebuild's, run()'s).

The schedule of the engine's launches (:func:`resolve_schedule`) is "pooled" (the CPU's
default) or "plain" (a GPU's, the only one there; on the CPU it runs exactly the launches a
GPU takes). The plain launches are the kernels of :class:`~taichi_shock.engine.verlet.VerletList`
and :class:`~taichi_shock.engine.dem.DEMEngine` themselves; this module holds the pooled
ones: :class:`PooledRebuild` (the list's rebuild stages) and :class:`PooledSteps` (run()'s
multi-step pass), composed into those two classes.

A Taichi kernel runs each top-level loop as a parallel task: the host wakes the thread pool,
waits for it, and goes on. On a small system a task's work is shorter than that wake-up
(tens of microseconds on a VM whose idle vCPU halts), so a sequence of small loops costs
its wake-ups more than its work. The pooled kernels (:meth:`PooledSteps._fused_steps_pool`,
:meth:`PooledRebuild._pool_stages`) run a whole sequence as ONE task instead: its loop has one
iteration per thread that becomes a *worker*, and workers claim work items with atomic
counters, waiting (spinning) only on items that running workers have claimed, so a pool
never deadlocks, whatever the number of threads and however Taichi hands out the loop's
iterations (one thread may run every item itself).
"""

import taichi as ti

from taichi_shock.engine.cells import group_of

POOL_BLOCK = 512
"""Taichi's CPU range-for gives each thread a contiguous range of at least this many
iterations (measured; ``loop_config(block_dim)`` is not honoured there): a pooled kernel asks
for one such range per thread, and the first iteration of each range becomes a worker (the
others skip the body, :func:`is_worker`)."""

BACKOFF = 64
"""Delay-loop iterations between two polls of a waiting worker."""

PAD = 16
"""i32 per 64-byte cache line: counters that threads spin on share no line."""

SCHEDULES = ("auto", "pooled", "plain")


def resolve_schedule(schedule: str) -> str:
    """The schedule "pooled" or "plain" that ``schedule`` (one of :data:`SCHEDULES`) names
    on the current runtime: "auto" is pooled on a CPU, plain on a GPU; "plain" runs the
    plain kernels (a GPU's launches, also on a CPU); "pooled" needs a CPU."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    cpu = ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)
    if schedule == "auto":
        return "pooled" if cpu else "plain"
    if schedule == "pooled" and not cpu:
        raise ValueError("the pooled schedule runs on a CPU only")
    return schedule


def pool_workers() -> int:
    """Loop iterations of a pooled kernel on the current runtime: one :data:`POOL_BLOCK` per
    thread on a CPU with two threads or more, 1 on one thread (one worker: a single task
    still saves the launches of the loops it replaces), 0 on a GPU (no pool: its kernels
    launch their loops as they are)."""
    cfg = ti.lang.impl.current_cfg()
    if cfg.arch not in (ti.x64, ti.arm64):
        return 0
    threads = int(cfg.cpu_max_num_threads)
    return POOL_BLOCK * threads if threads >= 2 else 1


@ti.func
def is_worker(w):
    """Whether iteration ``w`` of a pooled kernel's loop (``pool_workers()`` iterations)
    works: the first of each thread's range. The other iterations of the range run after
    it on the same thread, once the task's work is done, and skip the body. Run through
    it, each of them found the work done only after a round of atomic operations on the
    stage counters (511 a thread, up to ~8 each in run()'s pooled launch), at the same
    time as the other thread's and on the same cache lines: 30-70 us a launch at 1e4
    particles on 2 threads. Correct for any split of the range: a worker only waits on
    items that a running worker claimed."""
    return w % POOL_BLOCK == 0


@ti.func
def spin_delay(q):
    """A short busy wait between polls (never true: the result keeps the loop alive)."""
    acc = ti.cast(q, ti.f64)
    for _k in range(BACKOFF):
        acc = acc * 0.5 + 1.0
    return acc < -1.0


@ti.func
def wait_at_least(counter: ti.template(), k, target):
    """Spin until ``counter[k]`` (a count that only grows, bumped by running workers) reaches
    ``target``; returns the value seen."""
    got = ti.atomic_add(counter[k], 0)
    while got < target:
        if spin_delay(got):
            got = -1
        got = ti.atomic_add(counter[k], 0)
    return got


class PooledRebuild:
    """The CPU's rebuild of a :class:`~taichi_shock.engine.verlet.VerletList` (a base of it)
    in pooled tasks: every stage of the plain kernels' sort, build and rows is claimed in
    work items (the same bodies, :meth:`_stage_item`), the serial steps between them run by
    the worker that finishes a stage. The chunks are filled serially with the slabs (the
    pooled schedule's serial check)."""

    # the stages of the pooled rebuild, in order; a stage opens when every item of the one
    # before has finished (and its closing step, if any, has run)
    _ZERO, _BIN, _TOTALS, _FILL, _SCATTER, _CELLS, _PERM_OUT, _PERM_IN, _BUILD, \
        _ROW_TOTALS, _ROW_FILL, _COMPRESS, _END = range(13)  # 0-8 sort, 9-11 rows
    POOL_ITEM = 256
    """Slots per work item of the pooled rebuild; cells and scans go by SCAN_BLOCK."""

    def _init_pool_rebuild(self) -> None:
        """The stage counters, one per 64-byte line."""
        self._psync = ti.field(ti.i32, (2 * self._END + 1) * PAD)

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
        return ti.max(k, 1)

    @ti.func
    def _stage_item(self, st: ti.template(), q, n, nbr: ti.template(), K,
                    csr: ti.template(), cap):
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
            self._lay_slabs(chunk)  # and the chunks (serial check)
        return nxt

    @ti.func
    def _pool_stages(self, first: ti.template(), last: ti.template(), n, nbr: ti.template(),
                     K, csr: ti.template(), cap, chunk, workers):
        """One parallel task whose workers run stages [first, last): each claims the open
        stage's items; the one that finishes its last item runs the stage's serial step
        and opens the next. A worker finds the task done once the open stage is ``last``."""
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
                            self._stage_item(s, q, n, nbr, K, csr, cap)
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
        build as ONE pooled parallel task (:meth:`_pool_stages`). Returns (the longest row,
        the active count). The sort's stages take no CSR, so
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


class PooledSteps:
    """run()'s pure-DEM passes on the CPU as ONE pooled task a launch
    (:meth:`_fused_steps_pool`), composed into :class:`~taichi_shock.engine.dem.DEMEngine`
    (it uses the engine's list, forces, integrator and second buffers).

    The passes leave out the velocity store of a particle that had no contact force in this
    pass nor in the one before: its second buffer holds that velocity already
    (:meth:`VelocityVerlet.force_kick_drift_chunk`; the same values bit for bit, and most
    particles of a gas are between contacts, so most passes store 24 bytes a particle
    less). The first launch of a run() call also does its first half-step and criterion
    when the list is current, the last one its final forces and half kick."""

    POOL_SUBSTEPS = 128
    """Most passes a pooled launch runs (sizes its counters). A launch ends anyway when the
    rebuild criterion fires, every ~100-130 steps on the bench workload, so 128 leaves
    about one launch per list build. Each launch costs the host's work around it and the
    wake-up of the pool's threads: at 1e4 particles on 2 threads 128 against 32 was
    0.87-0.91 of the time of run() less its rebuilds, at 1e5 1.00."""
    POOL_RUNS = 128  # most runs of chunks per pass (nchunks // 64 chunks a run: < 128)
    POOL_RUN_MIN = 8
    """The fewest chunks (of 64 slots in run()'s lists) a run of a pass holds: small
    systems' runs of ~2 chunks spent a tenth of a 1e4 pass on their claims and counters,
    and 8 was faster than 4 at 1e4 and 2e4. From about 33,000 particles (512 chunks) the
    runs are longer anyway: nchunks // 64 >= 8."""

    def _init_pool_steps(self, state, nlist) -> None:
        """The pooled kernel's counters, one per 64-byte line (PAD apart); the runs of
        chunks it claims (count, length), each run's dependencies, the order of a sweep's
        work items, and the force bits per chunk and pass parity."""
        sweeps = (self.POOL_SUBSTEPS + 1) // 2
        self._sync = ti.field(ti.i32, (2 * sweeps + 10 + self.POOL_RUNS) * PAD)
        self._finished = ti.field(ti.i32, ())  # 1: the launch did run()'s final forces + kick
        self._plan = ti.field(ti.i32, 2)
        self._dep_lo = ti.field(ti.i32, self.POOL_RUNS)
        self._dep_n = ti.field(ti.i32, self.POOL_RUNS)
        self._items = ti.field(ti.i32, 2 * self.POOL_RUNS)
        # a bit a slot, so its chunks (run()'s, of the CPU) hold at most 64
        assert nlist.RUN_CHUNK <= 64 and nlist.chunk <= 64
        self._still = ti.field(ti.u64, (2, nlist.max_chunks + 1))

    @ti.func
    def _run_slots(self, q, run, nch):
        """The sorted slots [a, b) of run q of a pass (runs of ``run`` chunks)."""
        nl = self.nlist
        return nl.chunk_start[q * run], nl.chunk_start[ti.min((q + 1) * run, nch)]

    @ti.func
    def _plan_sweeps(self, nch, run_min):
        """The runs of a pass (about 64, of whole chunks, at least ``run_min``), the runs
        each one depends on (:meth:`VerletList.row_reach`, cyclic over R runs: ``_dep_lo``
        may be negative), and the order of a sweep's 2R work items (``_items``:
        p * POOL_RUNS + r, pass p of the sweep on run r). Item (1, r) follows (0, r + lag),
        lag the longest forward reach plus one run of slack (so it seldom waits for the run
        the other thread has in hand), so every run it depends on was claimed before it;
        items whose dependencies wrap past the last run (over a periodic x) go last.
        Serial."""
        nl = self.nlist
        RM = ti.static(self.POOL_RUNS)
        run = ti.max(run_min, nch // 64)
        R = (nch + run - 1) // run
        self._plan[0] = R
        self._plan[1] = run
        na = nl.chunk_start[nch]
        lag = 1
        for r in range(R):
            lo, hi = nl.row_reach(nl.chunk_start[r * run],
                                  nl.chunk_start[ti.min((r + 1) * run, nch)])
            dlo = 0
            dn = R
            if hi - lo < na:
                s0 = lo
                if s0 < 0:
                    s0 += na
                s1 = hi - 1
                if s1 >= na:
                    s1 -= na
                rl = group_of(nl.chunk_start, run, nch, R, s0)  # the runs holding them
                rh = group_of(nl.chunk_start, run, nch, R, s1)
                if lo < 0:
                    rl -= R
                if hi - 1 >= na:
                    rh += R
                dlo = rl
                dn = ti.min(R, rh - rl + 1)
            self._dep_lo[r] = dlo
            self._dep_n[r] = dn
            if dlo >= 0 and dn < R:
                lag = ti.max(lag, dlo + dn - r)
        lag = ti.min(R, lag + 1)
        q = 0
        for k in range(R + lag):
            if k < R:
                self._items[q] = k
                q += 1
            r = k - lag
            if r >= 0 and r < R:
                if self._dep_lo[r] >= 0 and self._dep_n[r] < R:
                    self._items[q] = RM + r
                    q += 1
        for r in range(R):
            if self._dep_lo[r] < 0 or self._dep_n[r] >= R:
                self._items[q] = RM + r
                q += 1

    @ti.kernel
    def _fused_steps_pool(self, m: ti.i32, h: ti.template(), dt: ti.template(),
                          csr: ti.template(), workers: ti.i32, run_min: ti.i32,
                          stepped_bounds: ti.i32, n: ti.i32, start: ti.i32, finish: ti.i32,
                          h_half: ti.template()) -> ti.i32:
        """:meth:`_fused_steps` as ONE parallel task on the CPU, two passes at a time: the m
        passes and their rebuild checks run inside a single range-for, so the thread pool
        is woken once per launch instead of once per pass (that wake-up is most of a
        step's cost at 1e4 particles), and the second pass of each pair follows the first
        a few runs behind, reading what the first just wrote while it is still in cache
        (1e6 particles do not fit in it from one pass to the next).

        The passes go in sweeps of two (the last one alone when m is odd). A pass is cut
        into R runs of chunks (:meth:`_plan_sweeps`). The first iteration of each thread's
        range becomes a worker: workers claim the sweep's work items in the planned order
        with an atomic counter. The second pass may run run r once the first has finished
        every run that r's rows read or whose rows read r (the list is symmetric): then
        its inputs are written, and nobody still reads the slots it overwrites (the first
        pass's inputs). It waits only on items claimed before it, by running threads, so
        the kernel cannot deadlock whatever the number of threads or the block layout (one
        thread simply does every item itself).

        The worker that finishes a sweep's last item checks its first pass, then its
        second (:meth:`VerletList.check_body`, each pass with its own set of chunk
        bounds), and opens the next sweep, or none when the criterion fired. When it fired
        after the first pass, the second, which ran on forces the list may have got wrong,
        is discarded: its writes went to the first pass's inputs, and the result is the
        first pass's output. Each particle's arithmetic is that of :meth:`_fused_steps`,
        and the check merges per-chunk bounds with min / max, so the result is the same
        bit for bit as long as the criterion fires after the same passes.

        With ``stepped_bounds`` (:attr:`stepped_bounds`) every pass but the launch's first
        bounds its chunks' steps dt v instead of their displacements since the build, and
        the check adds them to the bounds it kept from the pass before
        (:meth:`VerletList.check_body`).

        With ``start`` (the first launch of run(), the list current) the workers first do
        run()'s first half-step, run by run, as the host's :meth:`first_half` would
        (:meth:`VelocityVerlet.kick_drift_chunk`: ``v += h_half f; x += dt v``, the
        displacement bounds tracked), and the last of them the criterion on it
        (:meth:`VerletList.check_body`, as :meth:`VerletList.needs_rebuild`); the sweeps
        open once it passed. When it fires the launch stops there and returns 0: the host
        rebuilds and launches again without ``start``.

        Once the passes are done the workers copy the result back from the second buffers
        after an odd number of them, and with ``finish`` (the last launch of run()), when
        the criterion did not fire, they also do run()'s end: the forces on the final
        positions (the holes' forces zeroed), then the half kick ``v += h_half f``, each as
        the host's kernels would (:meth:`ContactForces.compute`,
        :meth:`VelocityVerlet.kick`) and each once the stage before it is done everywhere;
        ``_finished[None]`` says whether they did. Two launches fewer a run() call at each
        end: at 1e4 particles on 2 threads the end's were 0.5-0.65 ms of a 100-step call's
        ~15 ms, the start's 0.3-0.4 ms."""
        nl = self.nlist
        st = self.state
        pad = ti.static(PAD)
        RM = ti.static(self.POOL_RUNS)
        S = (m + 1) // 2
        # counters: [s] items of sweep s claimed, [S + s] finished, [2S] the sweep now open
        # (S: none), [2S + 1] passes done when the criterion fired, [2S + 2 + r] sweeps
        # whose first pass has finished run r; run()'s end: [2S + 2 + RM] runs claimed for
        # the copy back, [2S + 3 + RM] copied, [2S + 4 + RM] claimed for the forces,
        # [2S + 5 + RM] forces done, [2S + 6 + RM] claimed for the kick; run()'s start:
        # [2S + 7 + RM] runs claimed, [2S + 8 + RM] done, [2S + 9 + RM] its criterion
        # (0: not yet, 1: passed, 2: fired)
        E = 2 * S + 2 + RM
        ti.loop_config(serialize=True)
        for _k0 in range(1):
            for k in range(E + 8):
                self._sync[k * pad] = 0
            self._finished[None] = 0
            nl.flag[None] = 0
            nch = nl.nchunks[None]
            if nch == 0:
                self._sync[2 * S * pad] = S
            else:
                self._plan_sweeps(nch, run_min)
        for _w in range(workers):
            if not is_worker(_w):  # the rest of this thread's range: idle
                continue
            if start != 0 and nl.nchunks[None] > 0:  # run()'s first half-step, run by run
                nch = nl.nchunks[None]
                R = self._plan[0]
                run = self._plan[1]
                q = ti.atomic_add(self._sync[(E + 5) * pad], 1)
                while q < R:
                    for c in range(q * run, ti.min((q + 1) * run, nch)):
                        self.integrator.kick_drift_chunk(nl, h_half, dt, c)
                    if ti.atomic_add(self._sync[(E + 6) * pad], 1) + 1 == R:
                        nl.check_body(0, 0, 0)  # the last one: the criterion
                        verdict = 1
                        if nl.flag[None] != 0:
                            ti.atomic_add(self._sync[2 * S * pad], S)  # no sweep opens
                            verdict = 2
                        ti.atomic_add(self._sync[(E + 7) * pad], verdict)
                    q = ti.atomic_add(self._sync[(E + 5) * pad], 1)
                wait_at_least(self._sync, (E + 7) * pad, 1)
            s = ti.atomic_add(self._sync[2 * S * pad], 0)
            while s < S:
                nch = nl.nchunks[None]
                R = self._plan[0]
                run = self._plan[1]
                two = 0
                if 2 * s + 1 < m:
                    two = 1
                nitems = R * (1 + two)
                # the launch's first pass measures its bounds, later ones step; and it has
                # no force bits of a pass before (the second buffers are stale), later ones do
                first = 0
                first_still = 0
                if s > 0:
                    first = stepped_bounds
                    first_still = 1
                q = ti.atomic_add(self._sync[s * pad], 1)
                while q < nitems:
                    p = 0
                    r = q
                    if two == 1:
                        p = self._items[q] // RM
                        r = self._items[q] % RM
                    if p == 1:  # wait for the first pass on the runs r depends on
                        d0 = self._dep_lo[r]
                        for k in range(self._dep_n[r]):
                            d = (d0 + k + R) % R
                            wait_at_least(self._sync, (2 * S + 2 + d) * pad, s + 1)
                    stepped = first
                    prev = first_still
                    if p == 1:
                        stepped = stepped_bounds
                        prev = 1
                    for c in range(r * run, ti.min((r + 1) * run, nch)):
                        if p == 0:
                            self.integrator.force_kick_drift_chunk(
                                nl, self.forces, csr, h, dt, c, st.position, st.velocity,
                                self._xb, self._vb, 0, stepped, self._still, prev)
                        else:
                            self.integrator.force_kick_drift_chunk(
                                nl, self.forces, csr, h, dt, c, self._xb, self._vb,
                                st.position, st.velocity, 1, stepped, self._still, prev)
                    if p == 0:
                        ti.atomic_add(self._sync[(2 * S + 2 + r) * pad], 1)
                    if ti.atomic_add(self._sync[(S + s) * pad], 1) + 1 == nitems:
                        # the sweep is complete: this thread is its last
                        nxt = s + 1
                        nl.check_body(0, first, stepped_bounds)
                        if nl.flag[None] != 0:
                            self._sync[(2 * S + 1) * pad] = 2 * s + 1
                            nxt = S
                        elif two == 1:
                            nl.check_body(1, stepped_bounds, stepped_bounds)
                            if nl.flag[None] != 0:
                                self._sync[(2 * S + 1) * pad] = 2 * s + 2
                                nxt = S
                        ti.atomic_add(self._sync[2 * S * pad], nxt - s)
                    q = ti.atomic_add(self._sync[s * pad], 1)
                s = wait_at_least(self._sync, 2 * S * pad, s + 1)  # the sweep counter grows
            # the passes are done; after an odd number of them the result is in the second
            # buffers: the workers still here copy it back, run by run (a launch of its
            # own was one more wake-up of the pool, 2 % of a 1e4 step)
            nch = nl.nchunks[None]
            fired = self._sync[(2 * S + 1) * pad]
            done = m
            if fired != 0:
                done = fired
            started = self._sync[(E + 7) * pad] != 2
            if not started:  # the criterion fired on the first half-step: no pass ran
                done = 0
            R = self._plan[0]
            run = self._plan[1]
            copy = done % 2 == 1 and nch > 0
            if copy:
                q = ti.atomic_add(self._sync[E * pad], 1)
                while q < R:
                    a, b = self._run_slots(q, run, nch)
                    for i in range(a, b):
                        self.integrator.copy_slot(i, self._xb, self._vb)
                    ti.atomic_add(self._sync[(E + 1) * pad], 1)
                    q = ti.atomic_add(self._sync[E * pad], 1)
            if finish != 0 and fired == 0 and started and nch > 0:
                if copy:
                    wait_at_least(self._sync, (E + 1) * pad, R)
                # the forces run by run, item R the holes' (zero, as compute() stores)
                n_act = nl.chunk_start[nch]
                q = ti.atomic_add(self._sync[(E + 2) * pad], 1)
                while q <= R:
                    if q < R:
                        a, b = self._run_slots(q, run, nch)
                        for i in range(a, b):
                            self.forces.store(i, self.forces.row_force(
                                i, st.position[i], st.position, st.velocity, csr))
                    else:
                        for i in range(n_act, n):
                            self.forces.store(i, ti.Vector.zero(st.dtype, 3))
                    ti.atomic_add(self._sync[(E + 3) * pad], 1)
                    q = ti.atomic_add(self._sync[(E + 2) * pad], 1)
                wait_at_least(self._sync, (E + 3) * pad, R + 1)
                q = ti.atomic_add(self._sync[(E + 4) * pad], 1)
                while q < R:
                    a, b = self._run_slots(q, run, nch)
                    for i in range(a, b):
                        self.integrator.kick_slot(i, h_half)
                    q = ti.atomic_add(self._sync[(E + 4) * pad], 1)
                self._finished[None] = 1
        code = m
        if self._sync[(2 * S + 1) * pad] != 0:
            code = -self._sync[(2 * S + 1) * pad]
        if self._sync[(E + 7) * pad] == 2:
            code = 0
        return code

