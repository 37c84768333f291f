"""The contact-force pass: the Hertz law summed over each particle's Verlet row."""

import numpy as np
import taichi as ti

from taichi_shock.engine.schedule import PAD
from taichi_shock.physics.contact import HertzContact, pair_contact_force

COUNT_SHARD = 512
"""Slots a shard of the pass's active count covers on the CPU. The count is summed in shards,
one per 64-byte line, so the threads, which take contiguous ranges of slots, do not fight over
one counter: a single shared counter cost the force pass 2.2x on 2 threads (4.9-5.1 against
10.6-11.1 ms on a 188k-particle bed), nothing on one. A GPU keeps one counter, at a constant
index: Taichi can then accumulate the adds in each thread and make one atomic of each
thread's total (its thread-local pass needs a loop-invariant address; an index computed from
the slot, even one always 0, leaves an atomic on one address for every slot). A serial sum of
many shards would cost a GPU more than the whole count."""


@ti.data_oriented
class ContactForces:
    """The pair-force kernel: maps :func:`pair_contact_force` over a full Verlet list.

    Each particle sums the forces from its own row (no atomics) and *assigns* the sum to
    ``state.force`` (so the force is zeroed and the contact part added in one pass), and to
    ``state.f_contact`` when the state keeps force components. Masses are 1 (engine units),
    so the force is the acceleration. Rows of slots at least r_c inside every periodic face
    skip the minimum image (:meth:`VerletList.image_free`, the same forces bit for bit).
    """

    def __init__(self, state, nlist, contact: HertzContact, contact_distance: float = 1.0,
                 track_overlap: bool = False, extra=None):
        self.state = state
        # per-particle forces added in the same pass after the contacts: an object with a
        # ``particle(state, i)`` ti.func and a ``sync()`` (the gas forces,
        # FusedGasForces.in_pass); the pass then also counts the active slots
        self.extra = extra
        self.has_extra = extra is not None
        cpu = ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)
        self._sharded = cpu
        self._shard = COUNT_SHARD if cpu else state.capacity + 1  # slots a shard
        self._shards = ti.field(ti.i32, (state.capacity // self._shard + 1) * PAD)
        self.active_count = 0  # the last pass's count (with extra forces)
        self.nl = nlist
        self.rc = float(contact_distance)
        self.coefficients = ti.field(state.dtype, 2)  # (kn, gn): runtime, no recompiling
        self.set_contact(contact)
        self.track_overlap = bool(track_overlap)
        self.max_overlap_seen = ti.field(state.dtype, ())
        self.stats = ti.field(state.dtype, 2)  # (max overlap, contacts) from overlap_stats

    def set_contact(self, contact: HertzContact) -> None:
        """Use another contact's coefficients (same kernels)."""
        self.contact = contact
        np_dtype = np.float64 if self.state.dtype == ti.f64 else np.float32
        self.coefficients.from_numpy(np.array([contact.kn_coefficient,
                                               contact.gn_coefficient], dtype=np_dtype))

    @ti.func
    def row_force(self, i, xi, pos: ti.template(), vel: ti.template(), csr: ti.template()):
        """Contact force on active slot ``i`` at ``xi`` from its list row, neighbours read
        from ``pos`` / ``vel`` (the state's fields or the engine's second buffers)."""
        f = ti.Vector.zero(self.state.dtype, 3)
        dmax = ti.cast(0.0, self.state.dtype)
        if self.nl.image_free(xi, ti.static(self.rc)):  # most rows: no image per neighbour
            f, dmax = self._row_sum(i, xi, pos, vel, csr, False)
        else:
            f, dmax = self._row_sum(i, xi, pos, vel, csr, True)
        if ti.static(self.track_overlap):
            if dmax > 0:
                ti.atomic_max(self.max_overlap_seen[None], dmax)
        return f

    @ti.func
    def _row_sum(self, i, xi, pos: ti.template(), vel: ti.template(), csr: ti.template(),
                 image: ti.template()):
        """Sum of row i's pair forces and its largest overlap (when tracked); ``image``:
        the minimum image per neighbour (rows near a periodic face, see
        :meth:`VerletList.image_free`)."""
        kn = self.coefficients[0]
        gn = self.coefficients[1]
        f = ti.Vector.zero(self.state.dtype, 3)
        dmax = ti.cast(0.0, self.state.dtype)
        for k in range(self.nl.row_start[i], self.nl.row_start[i + 1]):
            j = csr[k]
            rij = xi - pos[j]
            if ti.static(image):
                rij = self.nl.min_image(rij)
            if rij.dot(rij) < ti.static(self.rc * self.rc):  # v only on contact
                fij, delta = pair_contact_force(rij, vel[i] - vel[j], ti.static(self.rc),
                                                kn, gn)
                f += fij
                if ti.static(self.track_overlap):
                    dmax = ti.max(dmax, delta)
        return f, dmax

    @ti.func
    def store(self, i, f):
        """state.force[i] = f (and state.f_contact[i] when the state keeps components)."""
        self.state.force[i] = f
        if ti.static(self.state.force_components):
            self.state.f_contact[i] = f

    @ti.func
    def compute_func(self, n, n_act, csr: ti.template(), skip_if_flagged: ti.template()):
        """The pair-force loop; with ``skip_if_flagged`` it does nothing when the neighbour
        list raised its rebuild flag (the fused step then rebuilds and calls again)."""
        for i in range(n):
            go = True
            if ti.static(skip_if_flagged):
                go = self.nl.flag[None] == 0
            if go:
                f = ti.Vector.zero(self.state.dtype, 3)
                if i < n_act:
                    f = self.row_force(i, self.state.position[i], self.state.position,
                                       self.state.velocity, csr)
                self.store(i, f)
                if ti.static(self.has_extra):
                    if self.state.active[i] == 1:
                        if ti.static(self._sharded):
                            ti.atomic_add(self._shards[(i // ti.static(self._shard))
                                                       * ti.static(PAD)], 1)
                        else:
                            ti.atomic_add(self._shards[0], 1)
                        self.extra.particle(self.state, i)

    @ti.func
    def _take_count(self, n):
        """Serial: the sum of the count's shards over [0, n), each reset to 0."""
        total = 0
        ti.loop_config(serialize=True)
        for s in range((n + ti.static(self._shard) - 1) // ti.static(self._shard)):
            total += self._shards[s * ti.static(PAD)]
            self._shards[s * ti.static(PAD)] = 0
        return total

    def compute(self, n: int, n_act: int, csr) -> None:
        """state.force = contact forces (+ the ``extra`` forces, and then
        :attr:`active_count`)."""
        if self.extra is not None:
            self.extra.sync()
            self.active_count = int(self._compute_counted(n, n_act, csr))
        else:
            self._compute(n, n_act, csr)

    def check_and_compute(self, n: int, n_act: int, csr) -> int:
        """Rebuild criterion, then the forces unless it fired; returns the flag."""
        if self.extra is None:
            return int(self._check_and_compute(n, n_act, csr)[0])
        self.extra.sync()
        flag, count = self._check_and_compute(n, n_act, csr)
        self.active_count = int(count)
        return int(flag)

    @ti.kernel
    def _compute(self, n: ti.i32, n_act: ti.i32, csr: ti.template()):
        self.compute_func(n, n_act, csr, False)

    @ti.kernel
    def _compute_counted(self, n: ti.i32, n_act: ti.i32, csr: ti.template()) -> ti.i32:
        self.compute_func(n, n_act, csr, False)
        return self._take_count(n)

    @ti.kernel
    def _check_and_compute(self, n: ti.i32, n_act: ti.i32,
                           csr: ti.template()) -> ti.types.vector(2, ti.i32):
        """(the rebuild flag, the active count: 0 when the flag skipped the forces)."""
        self.nl.flag[None] = 0
        self.nl.check_func(0, 0)
        self.compute_func(n, n_act, csr, True)
        count = 0
        if ti.static(self.has_extra):
            count = self._take_count(n)
        return ti.Vector([self.nl.flag[None], count])

    @ti.kernel
    def particle_virial(self, n_act: ti.i32, csr: ti.template(), out: ti.types.ndarray()):
        """Each active slot's half of its contacts' virial and power: ``out[i, 0]`` =
        1/2 sum_j f_ij,x r_ij,x and ``out[i, 1]`` = 1/2 sum_j r_ij,x f_ij . (v_i + v_j)/2
        over its touching row partners (f_ij on i from j, r_ij = x_i - x_j, minimum image;
        the forces of the current positions and velocities). Summed over the particles of
        a slab and divided by its volume they are the contact stress and the contact energy
        flux of that slab (per-particle attribution, as LAMMPS' stress/atom); no atomics,
        so the result is the same on any number of threads."""
        kn = self.coefficients[0]
        gn = self.coefficients[1]
        for i in range(n_act):
            xi = self.state.position[i]
            vi = self.state.velocity[i]
            sxx = ti.cast(0.0, ti.f64)
            pw = ti.cast(0.0, ti.f64)
            for k in range(self.nl.row_start[i], self.nl.row_start[i + 1]):
                j = csr[k]
                rij = self.nl.min_image(xi - self.state.position[j])
                if rij.dot(rij) < ti.static(self.rc * self.rc):
                    vj = self.state.velocity[j]
                    fij, _d = pair_contact_force(rij, vi - vj, ti.static(self.rc), kn, gn)
                    sxx += ti.cast(fij[0] * rij[0], ti.f64)
                    pw += ti.cast(rij[0] * fij.dot(0.5 * (vi + vj)), ti.f64)
            out[i, 0] = 0.5 * sxx
            out[i, 1] = 0.5 * pw

    @ti.kernel
    def overlap_stats(self, n_act: ti.i32, csr: ti.template()):
        """stats[0] = largest overlap now, stats[1] = number of touching pairs (i < j)."""
        self.stats[0] = 0.0
        self.stats[1] = 0.0
        for i in range(n_act):
            xi = self.state.position[i]
            for k in range(self.nl.row_start[i], self.nl.row_start[i + 1]):
                j = csr[k]
                if j > i:
                    d = self.nl.min_image(xi - self.state.position[j])
                    delta = self.rc - d.norm()
                    if delta > 0:
                        ti.atomic_max(self.stats[0], delta)
                        ti.atomic_add(self.stats[1], 1.0)
