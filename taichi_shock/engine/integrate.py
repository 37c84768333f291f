"""Velocity Verlet exactly as LIGGGHTS ``fix nve/sphere`` (frictionless: no rotation).

One step, with f the force per unit mass (the engine's force is the acceleration, m = 1;
any consistent units work as long as ``state.force`` holds accelerations)::

    v += dt/2 f            (first half: initial_integrate)
    x += dt v, wrap periodic axes
    f = f(x, v)            (forces see the half-step velocity, as LIGGGHTS' damping does)
    v += dt/2 f            (second half: final_integrate)

For pure-DEM loops the second half of one step and the first half of the next are fused into
one pass (``v += dt f; x += dt v``), which is the same arithmetic up to rounding.
"""

import taichi as ti

from taichi_shock.engine.criterion import unit_roundoff


@ti.data_oriented
class VelocityVerlet:
    """Kick and drift kernels over ``state``; ``box`` supplies the periodic wrap."""

    def __init__(self, state, box):
        self.state = state
        self.lo = box.lower
        self.length = box.lengths
        self.periodic = box.periodic
        # the largest coordinate magnitude a wrapped position can have on a periodic axis
        self.wrapped_reach = max([max(abs(self.lo[a]), abs(self.lo[a] + self.length[a]))
                                  for a in range(3) if self.periodic[a]], default=0.0)

    @ti.func
    def wrap(self, x):
        """Back into [lower, upper) on periodic axes (a particle moves far less than a box
        length per step, so one compare-and-shift suffices)."""
        for a in ti.static(range(3)):
            if ti.static(self.periodic[a]):
                lo = ti.static(self.lo[a])
                L = ti.static(self.length[a])
                if x[a] >= lo + L:
                    x[a] -= L
                elif x[a] < lo:
                    x[a] += L
        return x

    @ti.kernel
    def kick(self, n: ti.i32, h: ti.template()):
        """v += h f on active slots [0, n)."""
        for i in range(n):
            self.kick_slot(i, h)

    @ti.func
    def kick_slot(self, i, h: ti.template()):
        if self.state.active[i] == 1:
            self.state.velocity[i] += h * self.state.force[i]

    @ti.func
    def kicked(self, i, h: ti.template(), kicks: ti.template()):
        """Slot i's velocity after ``kicks`` (1 or 2) kicks v += h f, one addition each."""
        v = self.state.velocity[i] + h * self.state.force[i]
        if ti.static(kicks == 2):
            v = v + h * self.state.force[i]
        return v

    @ti.kernel
    def kick_drift(self, n: ti.i32, h: ti.template(), dt: ti.template(),
                   kicks: ti.template()):
        """v += h f (``kicks`` times); x += dt v; wrap. No displacement tracking (the list is
        invalid anyway)."""
        for i in range(n):
            if self.state.active[i] == 1:
                v = self.kicked(i, h, kicks)
                self.state.velocity[i] = v
                self.state.position[i] = self.wrap(self.state.position[i] + dt * v)

    @ti.func
    def _widen(self, nl: ti.template(), i, x, lo, hi, m2):
        """A chunk's displacement bounds widened by slot i, now at x (against ``nl.x_ref``)."""
        d = nl.displacement_image(x - nl.x_ref[i])
        return ti.min(lo, d), ti.max(hi, d), ti.max(m2, d.dot(d))

    @ti.func
    def kick_drift_tracked_func(self, nl: ti.template(), h: ti.template(), dt: ti.template(),
                                skip_if_flagged: ti.template(), kicks: ti.template() = 1):
        """As :meth:`kick_drift` over the sorted active slots, and accumulate the displacement
        bounds of each slab of ``nl`` (a :class:`~taichi_shock.engine.verlet.VerletList`).
        With ``skip_if_flagged`` nothing moves once ``nl.flag`` is set."""
        for c in range(nl.nchunks[None]):
            go = True
            if ti.static(skip_if_flagged):
                go = nl.flag[None] == 0
            if go:
                self.kick_drift_chunk(nl, h, dt, c, kicks)

    @ti.func
    def kick_drift_chunk(self, nl: ti.template(), h: ti.template(), dt: ti.template(), c,
                         kicks: ti.template() = 1):
        """:meth:`kick_drift_tracked_func` for chunk ``c`` alone (one thread): its bounds
        into the list's chunk-bound set 0 (also the start of ``DEMEngine.run``'s pooled
        launch)."""
        lo = ti.Vector([1e30, 1e30, 1e30], dt=self.state.dtype)
        hi = ti.Vector([-1e30, -1e30, -1e30], dt=self.state.dtype)
        m2 = ti.cast(0.0, self.state.dtype)
        for i in range(nl.chunk_start[c], nl.chunk_start[c + 1]):
            if self.state.active[i] == 1:
                v = self.kicked(i, h, kicks)
                self.state.velocity[i] = v
                x = self.wrap(self.state.position[i] + dt * v)
                self.state.position[i] = x
                lo, hi, m2 = self._widen(nl, i, x, lo, hi, m2)
        nl.track_chunk(c, lo, hi, m2, 0)

    @ti.kernel
    def kick_drift_tracked(self, nl: ti.template(), h: ti.template(), dt: ti.template(),
                           kicks: ti.template()):
        self.kick_drift_tracked_func(nl, h, dt, False, kicks)

    @ti.func
    def force_kick_drift_func(self, nl: ti.template(), forces: ti.template(), csr: ti.template(),
                              h: ti.template(), dt: ti.template(), x_in: ti.template(),
                              v_in: ti.template(), x_out: ti.template(), v_out: ti.template(),
                              stepped):
        """One fused pass over the sorted active slots (chunks of ``nl``), unless ``nl.flag``
        is set: f = contact force from (x_in, v_in) (not stored); v_out = v_in + h f;
        x_out = wrap(x_in + dt v_out); the displacement bounds as in the tracked drift.

        Reading one buffer pair and writing the other keeps every particle's force computed
        from the old positions and velocities of its neighbours, whatever the thread order,
        so the arithmetic per particle is that of a force pass followed by a kick-drift pass.
        Slots in chunks are active (the sort puts holes after them). The displacement
        bounds into set 0, measured or (``stepped``) of the steps, as in
        :meth:`force_kick_drift_chunk`."""
        for c in range(nl.nchunks[None]):
            if nl.flag[None] == 0:
                self.force_kick_drift_chunk(nl, forces, csr, h, dt, c, x_in, v_in, x_out, v_out,
                                            0, stepped)

    @ti.func
    def _advance(self, forces: ti.template(), csr: ti.template(), h: ti.template(),
                 dt: ti.template(), i, x_in: ti.template(), v_in: ti.template(),
                 x_out: ti.template(), v_out: ti.template(), still: ti.template(), keep):
        """Slot i's fused step: f from its row (not stored), v_out = v_in + h f,
        x_out = wrap(x_in + s) with the step s = dt v_out; returns (x_in, x_out, s, touched),
        touched 1 when f != 0. With ``still`` (the pooled kernel's) the store of v_out is
        left out when f = 0 and ``keep`` (the particle had f = 0 in the pass before too):
        then v_out already holds this velocity (see :meth:`force_kick_drift_chunk`).
        Inlined: the callers' two loops (measured and stepped bounds) differ only in what
        they bound, and keep their branch outside the loop."""
        xi = x_in[i]
        f = forces.row_force(i, xi, x_in, v_in, csr)
        v = v_in[i] + h * f
        touched = 1
        if ti.static(still):
            touched = ti.select(ti.abs(f).max() > 0, 1, 0)
            if touched == 1 or keep == 0:
                v_out[i] = v
        else:
            v_out[i] = v
        s = dt * v
        x = self.wrap(xi + s)
        x_out[i] = x
        return xi, x, s, touched

    @ti.func
    def force_kick_drift_chunk(self, nl: ti.template(), forces: ti.template(),
                               csr: ti.template(), h: ti.template(), dt: ti.template(), c,
                               x_in: ti.template(), v_in: ti.template(), x_out: ti.template(),
                               v_out: ti.template(), par, stepped, still: ti.template() = False,
                               prev_still=0):
        """:meth:`force_kick_drift_func` for chunk ``c`` alone (one thread), its displacement
        bounds into the list's chunk-bound set ``par``: of the displacements since the build,
        measured against the build positions (``stepped`` 0), or (``stepped`` 1) of this
        pass's steps dt v, padded for rounding, which reads no build positions: the check
        adds them to the bounds of the pass before (``VerletList.check_body``).

        The force itself is not stored: only the kick uses it, and whoever ends a run of
        fused passes computes the forces of the final positions anyway (``DEMEngine.run``);
        not writing 24 bytes per particle per pass was 3-4 % at 1e6 particles.

        ``still`` (a (2, chunks) u64 field, the pooled kernel's; False elsewhere): bit k of
        ``still[par, c]`` is set when slot chunk_start[c] + k had a force this pass. With
        ``prev_still`` 1 the bits of the pass before (``still[1 - par, c]``) are valid, and a
        slot without a force in either pass skips its velocity store: v_out was written
        two passes ago (or skipped by the same rule) with the velocity of the pass before,
        which equals this one, since neither pass changed it (v + h 0 = v). The buffers
        then hold the same values as with every store made. A launch's first pass has no
        valid bits (the second buffers' content is unknown), so it stores every slot."""
        lo = ti.Vector([1e30, 1e30, 1e30], dt=self.state.dtype)
        hi = ti.Vector([-1e30, -1e30, -1e30], dt=self.state.dtype)
        m2 = ti.cast(0.0, self.state.dtype)
        c0 = nl.chunk_start[c]
        # the slots that must store their velocity: those with a force in the pass before,
        # or all of them when its bits are not valid
        before = ~ti.cast(0, ti.u64)
        bits = ti.cast(0, ti.u64)
        if ti.static(still):
            if prev_still != 0:
                before = still[1 - par, c]
        if stepped == 0:
            for i in range(c0, nl.chunk_start[c + 1]):
                k = ti.cast(i - c0, ti.u64)
                _xi, x, _s, t = self._advance(forces, csr, h, dt, i, x_in, v_in, x_out, v_out,
                                              still, 1 - ((before >> k) & 1))
                bits |= ti.cast(t, ti.u64) << k
                lo, hi, m2 = self._widen(nl, i, x, lo, hi, m2)
            nl.track_chunk(c, lo, hi, m2, par)
        else:
            # the largest coordinate magnitude: known on periodic axes (positions are wrapped)
            reach = ti.cast(ti.static(self.wrapped_reach), self.state.dtype)
            for i in range(c0, nl.chunk_start[c + 1]):
                k = ti.cast(i - c0, ti.u64)
                xi, x, s, t = self._advance(forces, csr, h, dt, i, x_in, v_in, x_out, v_out,
                                            still, 1 - ((before >> k) & 1))
                bits |= ti.cast(t, ti.u64) << k
                lo = ti.min(lo, s)
                hi = ti.max(hi, s)
                m2 = ti.max(m2, s.dot(s))
                for a in ti.static(range(3)):
                    if ti.static(not self.periodic[a]):
                        reach = ti.max(reach, ti.max(ti.abs(xi[a]), ti.abs(x[a])))
            # the stored position moved by dt v up to the rounding of the new position and
            # of a wrap: 2 u reach an axis, u the unit roundoff (the compiler may also
            # evaluate x_new - x_old as dt v)
            pad = ti.static(2.0 * unit_roundoff(self.state.dtype))
            e = pad * (reach + ti.sqrt(m2))
            r = (ti.sqrt(m2) + 2.0 * e) * (1.0 + pad)
            nl.track_chunk(c, lo - e, hi + e, r * r, par)
        if ti.static(still):
            still[par, c] = bits

    @ti.kernel
    def copy_back(self, n: ti.i32, x_from: ti.template(), v_from: ti.template()):
        """state.position / velocity [0, n) = the second buffers."""
        for i in range(n):
            self.copy_slot(i, x_from, v_from)

    @ti.func
    def copy_slot(self, i, x_from: ti.template(), v_from: ti.template()):
        self.state.position[i] = x_from[i]
        self.state.velocity[i] = v_from[i]
