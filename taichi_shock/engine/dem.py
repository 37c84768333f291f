"""DEMEngine: neighbour list + Hertz contacts + velocity Verlet over a ParticleState.

The simulation calls, each step (docs/architecture.md step order)::

    engine.first_half()       # v += dt/2 f; x += dt v; wrap periodic axes
    ... boundaries: delete / insert / compact, then engine.invalidate() if slots changed
    engine.compute_forces()   # list check / rebuild; state.force = contact forces
    ... state.force += gas forces
    engine.second_half()      # v += dt/2 f

Before the first step the forces must be current (``engine.compute_forces()`` plus the gas
forces), as LIGGGHTS' setup does. ``step()`` is the three calls for pure-DEM use, ``run(k)``
does k pure-DEM steps with the kicks of consecutive steps fused.

Rebuilds sort the state by cell: every per-particle field of the state is permuted together
(see :mod:`taichi_shock.engine.neighbors`), so slot numbers change at a rebuild; ``pid`` does not.
Anything that moves particles other than :meth:`first_half` (loading a checkpoint, an
external displacement) must call :meth:`invalidate`.
"""

import taichi as ti

from taichi_shock.engine.contacts import ContactForces
from taichi_shock.engine.geometry import Box
from taichi_shock.engine.integrate import VelocityVerlet
from taichi_shock.engine.neighbors import NeighborOverflowError, VerletList, group_of
from taichi_shock.engine.schedule import PAD, is_worker, pool_workers, wait_at_least
from taichi_shock.physics.contact import HertzContact

__all__ = ["Box", "DEMEngine", "NeighborOverflowError"]


@ti.data_oriented
class DEMEngine:
    """Soft-sphere DEM of identical frictionless spheres (mass 1, contact distance 1)."""

    def __init__(self, state, contact: HertzContact, box: Box, dt: float, skin: float = 0.1,
                 contact_distance: float = 1.0, max_neighbors: int = 16, slab_cells: int = 4,
                 track_overlap: bool = False):
        self.state = state
        self.contact = contact
        self.box = box
        self.dt = float(dt)
        self.skin = float(skin)
        self.nlist = VerletList(state, box, cutoff=contact_distance, skin=skin,
                                max_neighbors=max_neighbors, slab_cells=slab_cells)
        self.forces = ContactForces(state, self.nlist, contact, contact_distance,
                                    track_overlap=track_overlap)
        self.integrator = VelocityVerlet(state, box)
        self._valid = False
        self._n_built = -1
        self.substeps = ti.field(ti.i32, ())
        # the pooled multi-step kernel: counters, one per 64-byte line (PAD apart); the
        # runs of chunks it claims (count, length), each run's dependencies and the order
        # of a sweep's work items
        sweeps = (self.POOL_SUBSTEPS + 1) // 2
        self._sync = ti.field(ti.i32, (2 * sweeps + 10 + self.POOL_RUNS) * PAD)
        self._finished = ti.field(ti.i32, ())  # 1: the launch did run()'s final forces + kick
        self._plan = ti.field(ti.i32, 2)
        self._dep_lo = ti.field(ti.i32, self.POOL_RUNS)
        self._dep_n = ti.field(ti.i32, self.POOL_RUNS)
        self._items = ti.field(ti.i32, 2 * self.POOL_RUNS)
        # second position / velocity buffers of run()'s fused passes
        self._xb = ti.Vector.field(3, state.dtype, state.capacity)
        self._vb = ti.Vector.field(3, state.dtype, state.capacity)
        # the pooled kernel's force bits per chunk and pass parity (skip_still_velocities):
        # a bit a slot, so its chunks (run()'s, of the CPU) hold at most 64
        assert VerletList.RUN_CHUNK <= 64 and self.nlist.chunk <= 64
        self._still = ti.field(ti.u64, (2, self.nlist.max_chunks + 1))
        self.steps = 0
        self.pool_follow = 2
        """How the pooled kernel's second pass of a sweep follows the first: k >= 1, k - 1
        runs behind the last run it depends on (2: one run of slack, so it seldom waits
        for the run the other thread has in hand); 0: after the whole first pass (the A/B
        of ``tools/dem_pool_ab.py --compare follow``)."""
        self.stepped_bounds = state.dtype == ti.f64
        """The rebuild criterion's displacement bounds in run()'s launches (pooled or
        plain): the first pass of a launch measures each chunk's displacements since the
        build against the build positions; every later pass bounds only its own steps dt v,
        and the check adds those to the bounds it kept from the pass before
        (:meth:`VerletList.check_body`). The result contains the measured bounds (rounding
        padded); on the bench gas it exceeds them by ~1e-12 relative, so the list is
        rebuilt at the same steps. The passes no longer load the build positions (24 bytes
        a particle) nor correct their image. Pooled launches alone, stepped over measured:
        0.83-0.94 at 1e4-1e6 on 1 and 2 threads, against A/A controls of 0.99-1.05
        (``docs/experiments/s12_attr_ab.py``, session 13). False (the default in f32,
        whose rounding pad, ~1e-4 d a pass 500 d from the origin, would eat into the
        skin): every pass measures."""
        self.skip_still_velocities = True
        """run()'s pooled passes leave out the velocity store of a particle that had no
        contact force in this pass nor in the one before: its second buffer holds that
        velocity already (:meth:`VelocityVerlet.force_kick_drift_chunk`). The same values
        bit for bit; most particles of a gas are between contacts, so most passes store
        24 bytes a particle less (and read as many less for ownership)."""
        self.pooled_start = True
        """The CPU's first pooled launch of run() does run()'s first half-step and its
        criterion (when the list is current) instead of two host launches before it; False:
        the host's (the A/B of ``docs/experiments/s16_start_ab.py``)."""
        self.pool_run_min = 8
        """The fewest chunks (of 64 slots in run()'s lists) a run of the pooled kernel holds:
        small systems' runs of ~2 chunks spent a tenth of a 1e4 pass on their claims and
        counters; 8 against 4 was faster still at 1e4 and 2e4 in sessions 9 and 10
        (``docs/experiments/s9_run_min_ab.py``). From about 33,000 particles (512 chunks)
        the runs are longer anyway: nchunks // 64 >= 8."""

    def set_contact(self, contact: HertzContact) -> None:
        """Switch the contact coefficients (e.g. another restitution) without recompiling."""
        self.contact = contact
        self.forces.set_contact(contact)

    # ------------------------------------------------------------------ step parts
    def first_half(self) -> None:
        """v += dt/2 f; x += dt v; wrap periodic axes."""
        if self._list_current():
            self.integrator.kick_drift_tracked(self.nlist, 0.5 * self.dt, self.dt)
        else:
            self.integrator.kick_drift(self.state.n, 0.5 * self.dt, self.dt)
            self._valid = False

    def invalidate(self) -> None:
        """Slots changed (insertion, deletion, compaction) or particles were moved outside
        :meth:`first_half`: the next :meth:`compute_forces` rebuilds."""
        self._valid = False

    def compute_forces(self) -> None:
        """Rebuild the list if needed, then ``state.force = contact forces`` (and
        ``state.f_contact`` when the state keeps components)."""
        nl = self.nlist
        if self._list_current():
            # criterion and forces in one launch; the forces are skipped if it fired
            if not self.forces.check_and_compute(self.state.n, nl.n_active, nl.csr):
                return
        self._rebuild()
        self.forces.compute(self.state.n, nl.n_active, nl.csr)

    def second_half(self) -> None:
        """v += dt/2 f."""
        self.integrator.kick(self.state.n, 0.5 * self.dt)
        self.steps += 1

    def step(self) -> None:
        self.first_half()
        self.compute_forces()
        self.second_half()

    SUBSTEPS = 8
    """Pure-DEM steps per launch of the plain :meth:`_fused_steps` (a GPU's :meth:`run`;
    amortises launch and sync costs; the passes are unrolled, so more compile longer)."""

    def run(self, steps: int) -> None:
        """``steps`` pure-DEM steps (forces must be current on entry, as after step()).

        After the first half-step, each step's force pass, the fused kicks (``v += dt f``)
        and the next drift run as one pass over the particles, reading one position /
        velocity buffer pair and writing the other (same arithmetic per particle as the
        separate passes). Up to SUBSTEPS such passes (each followed by the rebuild
        criterion) run in one kernel launch, which stops as soon as the criterion fires;
        the host then rebuilds and goes on. On the CPU the launch is
        :meth:`_fused_steps_pool` (up to POOL_SUBSTEPS passes in a single parallel task, on
        any number of threads, its criterion on :attr:`stepped_bounds`), on a GPU
        :meth:`_fused_steps`. Both do the same arithmetic per particle, so they give the
        same result bit for bit whenever their criteria fire after the same passes (the
        stepped bounds contain the measured ones and exceed them by ~1e-12 relative on
        the bench gas: they may fire a pass earlier, never later). The pooled launch also
        copies its result back from the second buffers; the first one does the first
        half-step and its criterion when the list is current, the last one the final
        forces and half kick when its criterion did not fire; otherwise the host does."""
        if steps <= 0:
            return
        nl = self.nlist
        workers = self._pool_workers()
        left = steps - 1
        # the pooled launch also does the first half-step and its criterion when the list
        # can vouch for the drift (two launches fewer a call)
        start = self.pooled_start and bool(workers) and left > 0 and self._list_current()
        stale = False
        if not start:
            self.first_half()
            stale = not self._list_current() or nl.needs_rebuild()
        while left > 0:
            if stale:
                self._rebuild(nl.run_chunk)
            if workers:
                m = min(left, self.POOL_SUBSTEPS)  # a runtime argument: one compiled kernel
                code = self._fused_steps_pool(m, self.dt, self.dt, nl.csr, workers,
                                              self.pool_follow, self.pool_run_min,
                                              int(self.stepped_bounds),
                                              int(self.skip_still_velocities),
                                              self.state.n, int(start), int(m == left),
                                              0.5 * self.dt)
                if start and code == 0:  # the criterion fired on the first half-step
                    start = False
                    stale = True
                    continue
                start = False
                if code == left and int(self._finished[None]):
                    self.steps += code + 1  # its passes and the final half-step
                    return
            else:
                m = self.SUBSTEPS if left >= self.SUBSTEPS else 1
                code = self._fused_steps(m, self.dt, self.dt, nl.csr, int(self.stepped_bounds))
            done = code if code > 0 else -code
            if done % 2 == 1 and not workers:  # the last pass wrote the second buffers
                self.integrator.copy_back(nl.n_active, self._xb, self._vb)
            stale = code < 0
            left -= done
            self.steps += done
        if stale:
            self._rebuild(nl.run_chunk)
        self.forces.compute(self.state.n, nl.n_active, nl.csr)
        self.second_half()

    @ti.kernel
    def _fused_steps(self, m: ti.template(), h: ti.template(), dt: ti.template(),
                     csr: ti.template(), stepped_bounds: ti.i32) -> ti.i32:
        """m x (forces + kick + drift, criterion), alternating between the state's position /
        velocity and the second buffers; returns the number of passes done, negated when the
        criterion fired after the last one (its positions need a rebuild). With
        ``stepped_bounds`` (:attr:`stepped_bounds`) the passes after the first bound their
        steps instead of their displacements since the build."""
        self.nlist.flag[None] = 0
        self.substeps[None] = 0
        st = self.state
        for s in ti.static(range(m)):
            if self.nlist.flag[None] == 0:
                self.substeps[None] += 1
            stepped = 0
            if ti.static(s > 0):
                stepped = stepped_bounds
            if ti.static(s % 2 == 0):
                self.integrator.force_kick_drift_func(self.nlist, self.forces, csr, h, dt,
                                                      st.position, st.velocity,
                                                      self._xb, self._vb, stepped)
            else:
                self.integrator.force_kick_drift_func(self.nlist, self.forces, csr, h, dt,
                                                      self._xb, self._vb,
                                                      st.position, st.velocity, stepped)
            self.nlist.check_func(stepped, stepped_bounds)
        code = self.substeps[None]
        if self.nlist.flag[None] != 0:
            code = -code
        return code

    POOL_SUBSTEPS = 128
    """Most passes a pooled launch runs (sizes its counters). A launch ends anyway when the
    rebuild criterion fires, every ~100-130 steps on the bench workload, so 128 leaves
    about one launch per list build. Each launch costs the host's work around it and the
    wake-up of the pool's threads: at 1e4 particles on 2 threads 128 against 32 was
    0.87-0.91 of the time of run() less its rebuilds, at 1e5 1.00
    (``docs/experiments/s12_attr_ab.py``, session 12)."""
    POOL_RUNS = 128  # most runs of chunks per pass (nchunks // 64 chunks a run: < 128)

    def _pool_workers(self) -> int:
        """Loop iterations of :meth:`_fused_steps_pool` (:func:`.pool.pool_workers`): one
        block per thread on a CPU, 1 on one thread (a single worker: up to POOL_SUBSTEPS
        passes a launch instead of the plain kernel's SUBSTEPS: with 32, 6-11 % faster at
        1e5-1e4 particles); 0 on a GPU (the plain :meth:`_fused_steps`)."""
        return pool_workers()

    @ti.func
    def _run_slots(self, q, run, nch):
        """The sorted slots [a, b) of run q of a pass (runs of ``run`` chunks)."""
        nl = self.nlist
        return nl.chunk_start[q * run], nl.chunk_start[ti.min((q + 1) * run, nch)]

    @ti.func
    def _plan_sweeps(self, nch, follow, run_min):
        """The runs of a pass (about 64, of whole chunks, at least ``run_min``), the runs
        each one depends on (:meth:`VerletList.row_reach`, cyclic over R runs: ``_dep_lo``
        may be negative), and the order of a sweep's 2R work items (``_items``:
        p * POOL_RUNS + r, pass p of the sweep on run r). Item (1, r) follows (0, r + lag),
        lag the longest forward reach, so every run it depends on was claimed before it;
        items whose dependencies wrap past the last run (over a periodic x) go last.
        ``follow`` (:attr:`pool_follow`) adds follow - 1 runs of slack to the lag; 0 makes
        it R: the second pass after the first. Serial."""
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
        if follow == 0:
            lag = R
        else:
            lag = ti.min(R, lag + follow - 1)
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
                          csr: ti.template(), workers: ti.i32, follow: ti.i32,
                          run_min: ti.i32, stepped_bounds: ti.i32, skip_still: ti.i32,
                          n: ti.i32, start: ti.i32, finish: ti.i32,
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
        ~15 ms, the start's 0.3-0.4 ms (``docs/experiments/s15_run_parts.py``)."""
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
                self._plan_sweeps(nch, follow, run_min)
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
                    first_still = skip_still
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
                        prev = skip_still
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

    # ------------------------------------------------------------------ internals
    def _list_current(self) -> bool:
        """The list was built for these slots, and every move since went through the
        tracked drift (so the displacement criterion can vouch for it)."""
        return self._valid and self.state.n == self._n_built

    def _rebuild(self, chunk: int | None = None) -> None:
        self.nlist.rebuild(chunk)
        self._valid = True
        self._n_built = self.state.n

    # ------------------------------------------------------------------ counters
    @property
    def rebuilds(self) -> int:
        return self.nlist.rebuilds

    def _stats(self):
        if not self._list_current():
            self._rebuild()
        nl = self.nlist
        self.forces.overlap_stats(nl.n_active, nl.csr)
        return self.forces.stats.to_numpy()

    def max_overlap(self) -> float:
        """Largest overlap (in length units, d = 1) among the current contacts."""
        return float(self._stats()[0])

    def contact_count(self) -> int:
        """Number of touching pairs now."""
        return int(round(float(self._stats()[1])))

    def max_overlap_seen(self) -> float:
        """Largest overlap met in any force evaluation (needs ``track_overlap=True``)."""
        return float(self.forces.max_overlap_seen[None])

    def bytes_per_particle(self) -> float:
        """Device memory per particle slot: the state's fields plus the neighbour structures."""
        per = 0
        for f in self.state.per_particle_fields().values():
            n = f.n if isinstance(f, ti.MatrixField) else 1
            per += n * (8 if f.dtype in (ti.f64, ti.i64) else 4)
        per += 2 * 3 * (8 if self.state.dtype == ti.f64 else 4)  # run()'s second buffers
        per += 2 * 8 * self._still.shape[1] / self.state.capacity  # their force bits
        return per + self.nlist.bytes_per_particle()
