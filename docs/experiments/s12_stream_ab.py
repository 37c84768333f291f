"""Session 12 A/B: the pooled kernel without barriers between sweeps (``s12_stream.patch``:
the next sweep starts while the last items of one are still running, each sweep's runs
rotated) against main's sweeps (each sweep's last worker checks both passes while the
others wait, then opens the next). The old kernel is copied here from
commit 7731cd9 (``SweepEngine``). One engine: checks that both give the same state bit for
bit, then alternates the two every PIECE steps (the same dynamics, so every piece of both
sees the same particles), summing each one's pooled launches' time (the rebuilds between
them left out) over blocks restarted from one state. Needs ``s12_stream.patch`` applied
(main keeps the sweeps); ``aa`` as a sixth argument times the old kernel against itself.

    git apply docs/experiments/s12_stream.patch
    # N, piece (steps), blocks, threads, pieces per block [aa]:
    python docs/experiments/s12_stream_ab.py 10000 64 6 2 25
"""
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
from taichi_shock.backend import init_taichi  # noqa: E402

init_taichi("cpu", "f64", threads=int(sys.argv[4]))
import taichi as ti  # noqa: E402

from taichi_shock import bench, dem  # noqa: E402
from taichi_shock.dem import DEMEngine  # noqa: E402
from taichi_shock.neighbors import group_of  # noqa: E402


@ti.data_oriented
class SweepEngine(DEMEngine):
    """DEMEngine with the sweeps kernel of 7731cd9 beside the new one."""

    @ti.func
    def _plan_sweeps_old(self, nch, follow, run_min):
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
    def _fused_steps_pool_old(self, m: ti.i32, h: ti.template(), dt: ti.template(),
                          csr: ti.template(), workers: ti.i32, follow: ti.i32,
                          run_min: ti.i32) -> ti.i32:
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
        bit for bit."""
        nl = self.nlist
        st = self.state
        pad = ti.static(self._PAD)
        RM = ti.static(self.POOL_RUNS)
        S = (m + 1) // 2
        # counters: [s] items of sweep s claimed, [S + s] finished, [2S] the sweep now open
        # (S: none), [2S + 1] passes done when the criterion fired, [2S + 2 + r] sweeps
        # whose first pass has finished run r
        ti.loop_config(serialize=True)
        for _k0 in range(1):
            for k in range(2 * S + 2 + RM):
                self._sync[k * pad] = 0
            nl.flag[None] = 0
            nch = nl.nchunks[None]
            if nch == 0:
                self._sync[2 * S * pad] = S
            else:
                self._plan_sweeps_old(nch, follow, run_min)
        for _w in range(workers):
            s = ti.atomic_add(self._sync[2 * S * pad], 0)
            while s < S:
                nch = nl.nchunks[None]
                R = self._plan[0]
                run = self._plan[1]
                two = 0
                if 2 * s + 1 < m:
                    two = 1
                nitems = R * (1 + two)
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
                            got = ti.atomic_add(self._sync[(2 * S + 2 + d) * pad], 0)
                            while got <= s:
                                if self._pool_delay(got):
                                    got = -1
                                got = ti.atomic_add(self._sync[(2 * S + 2 + d) * pad], 0)
                    for c in range(r * run, ti.min((r + 1) * run, nch)):
                        if p == 0:
                            self.integrator.force_kick_drift_chunk(
                                nl, self.forces, csr, h, dt, c, st.position, st.velocity,
                                self._xb, self._vb, 0)
                        else:
                            self.integrator.force_kick_drift_chunk(
                                nl, self.forces, csr, h, dt, c, self._xb, self._vb,
                                st.position, st.velocity, 1)
                    if p == 0:
                        ti.atomic_add(self._sync[(2 * S + 2 + r) * pad], 1)
                    if ti.atomic_add(self._sync[(S + s) * pad], 1) + 1 == nitems:
                        # the sweep is complete: this thread is its last
                        nxt = s + 1
                        nl.check_body(0)
                        if nl.flag[None] != 0:
                            self._sync[(2 * S + 1) * pad] = 2 * s + 1
                            nxt = S
                        elif two == 1:
                            nl.check_body(1)
                            if nl.flag[None] != 0:
                                self._sync[(2 * S + 1) * pad] = 2 * s + 2
                                nxt = S
                        ti.atomic_add(self._sync[2 * S * pad], nxt - s)
                    q = ti.atomic_add(self._sync[s * pad], 1)
                t = ti.atomic_add(self._sync[2 * S * pad], 0)
                while t == s:
                    if self._pool_delay(t):
                        t = -1
                    t = ti.atomic_add(self._sync[2 * S * pad], 0)
                s = t
        code = m
        if self._sync[(2 * S + 1) * pad] != 0:
            code = -self._sync[(2 * S + 1) * pad]
        return code


n, piece, blocks, per_block = (int(sys.argv[i]) for i in (1, 2, 3, 5))
aa = len(sys.argv) > 6 and sys.argv[6] == "aa"  # the old kernel against itself
dem.DEMEngine = SweepEngine  # bench_engine imports the class from here
e = bench.bench_engine(bench.bench_workload(n))
names = ("sweeps", "stream")
launch = {"stream": e._fused_steps_pool_old if aa else e._fused_steps_pool,
          "sweeps": e._fused_steps_pool_old}
spent = {k: 0.0 for k in names}
kernels = {}
for k in names:  # time the pooled launches alone: the rebuilds between them fall into
    # whichever piece the criterion fires in, and at 1e4 one costs ~12 % of a 64-step
    # piece, so with pieces timed whole their pattern aliased with the alternation (an
    # A/A run gave 1.07)
    def timed(*a, _k=k, _f=launch[k]):
        t0 = time.perf_counter()
        code = _f(*a)  # returns a value: the launch has finished
        spent[_k] += time.perf_counter() - t0
        return code
    kernels[k] = timed
e.compute_forces()
for k in names:
    e._fused_steps_pool = kernels[k]
    e.run(20)
start = e.state.to_numpy()


def restart():
    e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
    e.invalidate()
    e.compute_forces()


ends = []
for k in names:
    restart()
    e._fused_steps_pool = kernels[k]
    e.run(10 * piece)
    st = e.state.to_numpy()
    o = np.argsort(st["pid"])
    ends.append((st["position"][o], st["velocity"][o]))
print("bit for bit:", all(np.array_equal(a, b) for a, b in zip(*ends, strict=True)),
      "(A/A: the old kernel against itself)" if aa else "")
tot = {k: 0.0 for k in names}
ratios = []
for b in range(blocks):
    restart()
    for k in names:
        spent[k] = 0.0
    first = names if b % 2 == 0 else names[::-1]  # which one leads alternates by block
    for j in range(per_block):
        for k in (first if j % 2 == 0 else first[::-1]):
            e._fused_steps_pool = kernels[k]
            e.run(piece)
    for k in names:
        tot[k] += spent[k]
    ratios.append(spent["stream"] / spent["sweeps"])
    ps = n * piece * per_block
    print(f"block {b}: sweeps {spent['sweeps'] / ps * 1e9:.2f} ns, stream "
          f"{spent['stream'] / ps * 1e9:.2f} ns, ratio {ratios[-1]:.3f}", flush=True)
ps = n * piece * per_block * blocks
print(f"N {n}: pooled launches' time per particle-step: sweeps {tot['sweeps'] / ps * 1e9:.2f}"
      f" ns, stream {tot['stream'] / ps * 1e9:.2f} ns, stream / sweeps "
      f"{tot['stream'] / tot['sweeps']:.3f}; block ratios median {np.median(ratios):.3f} "
      f"({min(ratios):.3f}-{max(ratios):.3f})")
