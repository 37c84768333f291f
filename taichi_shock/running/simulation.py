"""Simulation: scene -> engine. Owns the particle state, the DEM engine, the gas forces, the
open boundaries and the observers; the order of one step lives in :meth:`Simulation.step`.

    scene = taichi_shock.load_scene("scenes/case1_reduced_e0.7.toml")
    sim = Simulation(scene)
    sim.run(1000)
    arrays = sim.snapshot()          # NumPy copies of the active particles

One step (velocity Verlet as LIGGGHTS ``nve/sphere``, see docs/architecture.md):

1. half kick + drift, wrap y and z (the previous step's second half kick first when it was
   left to this pass)                                  (DEMEngine.first_half)
2. outflow removal, inflow insertion, compaction       (OutflowRemover, InflowInserter)
3. neighbour check, contact forces, then in the same pass the gas forces and the
   inviscid-unsteady history                           (DEMEngine.compute_forces with the
                                                        gas laws of FusedGasForces.particle)
4. ledger check (every step; the active count comes from the pass of step 3 when there
   are gas forces, else from ``state.n_active``)
5. half kick (DEMEngine.second_half), or left to the next step's first pass when nothing
   reads velocities at this step (``step(settle=False)``, as ``run`` does; ``settle()``)
6. health check (every ``HealthCheck.EVERY`` steps and on every step an observer runs:
   non-finite positions or velocities, or a contact overlap beyond
   ``numerics.max_overlap_d``, raise :class:`~taichi_shock.engine.health.SimulationHealthError`
   before any observer sees the state; :mod:`taichi_shock.engine.health`)
7. observers on their triggers (Voronoi refresh first, then samplers/writers)

``fused=False`` keeps the reference: the gas forces in a launch of their own
(``GasForces.apply``) and both half kicks as passes of their own, every step.

Particle storage grows when an insertion would overflow it (by :data:`GROWTH`, at least to
what is needed): the state is copied into a larger :class:`ParticleState` and the engines
over it are rebuilt (their kernels compile once more); nothing is dropped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from taichi_shock.domain.voronoi.backends import make_backend
from taichi_shock.domain.voronoi.refresh import VoronoiVolumeFraction
from taichi_shock.engine.backend import dtype_of, init_taichi
from taichi_shock.engine.geometry import SPHERE_VOLUME as PARTICLE_VOLUME
from taichi_shock.physics.units import NondimParameters, nondimensionalize
from taichi_shock.running.scene import Scene
from taichi_shock.running.triggers import Periodic, Trigger

PHASES = ("dem", "gas", "boundaries", "voronoi", "observers")

GROWTH = 1.5
"""Factor by which particle storage grows when an insertion would overflow it."""


@dataclass
class PhaseTimer:
    """Wall seconds per phase of the step (synchronising the device when asked).

    Phases nest without double counting: time spent in an inner phase (a sampler's full
    Voronoi refresh inside "observers") counts for the inner phase only, so the phases and
    ``other_s`` add up to the wall time."""

    sync: Callable[[], None] | None = None
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    _stack: list = field(default_factory=list)

    @contextmanager
    def __call__(self, phase: str):
        t0 = time.perf_counter()
        self._stack.append(0.0)  # seconds of phases nested in this one
        try:
            yield
        finally:
            if self.sync is not None:
                self.sync()
            total = time.perf_counter() - t0
            inner = self._stack.pop()
            self.seconds[phase] = self.seconds.get(phase, 0.0) + total - inner
            if self._stack:
                self._stack[-1] += total


@dataclass
class Observer:
    """A callable run after a step when its trigger fires: ``fn(sim)``."""

    name: str
    trigger: Trigger
    fn: Callable[[Simulation], None]
    positions_only: bool = False
    """The observer reads positions only (the Voronoi refresh): a step it runs on may leave
    its second half-kick to the next step's first pass (:meth:`Simulation.step`)."""


class Simulation:
    """The engine for one scene. Taichi is initialised here (arch and precision of the scene
    unless overridden; ``threads`` and ``cpus`` as in
    :func:`~taichi_shock.engine.backend.init_taichi`, e.g. ``cpus=[0]``: one thread pinned to
    CPU 0, the fastest for small scenes). ``health=False`` leaves the health check out (and
    the contact pass's overlap tracking: the engine's kernels as before it).

    ``profile``: the phase timers synchronise the device at the end of every phase, so that
    each phase's seconds are its own (on a GPU: a host round trip per phase and step; off by
    default, the phases' seconds are then launch times there). ``schedule``: the DEM
    engine's launches (:func:`~taichi_shock.engine.schedule.resolve_schedule`: "auto",
    "plain" — on the CPU exactly the launches a GPU takes — or "pooled").
    ``fused`` (default True): the gas laws in the contact pass and a step's last half kick
    in the next step's first pass; False: the step-by-step reference (the same results to
    rounding, ``tests/test_fused_step.py``). ``inflow_backend``: the inflow's Monte Carlo
    (:data:`~taichi_shock.domain.hard_spheres.MC_BACKENDS`; "auto": the serial "taichi"
    kernel on the CPU, the parallel "taichi-parallel" checkerboard on a GPU)."""

    def __init__(self, scene: Scene, *, arch: str | None = None, precision: str | None = None,
                 threads: int | None = None, capacity: int | None = None, cpus=None,
                 health: bool = True, profile: bool = False, schedule: str = "auto",
                 inflow_backend: str = "auto", fused: bool = True):
        import taichi as ti

        from taichi_shock.domain.inflow import InflowInserter
        from taichi_shock.domain.ledger import ParticleLedger
        from taichi_shock.domain.outflow import OutflowRemover
        from taichi_shock.engine.geometry import Box
        from taichi_shock.engine.state import ParticleState

        self.scene = scene
        self.params: NondimParameters = nondimensionalize(scene)
        p = self.params
        self.arch = init_taichi(arch or scene.numerics.arch,
                                precision or scene.numerics.precision, threads, cpus=cpus)
        self.precision = precision or scene.numerics.precision
        self.rng = np.random.default_rng(scene.numerics.seed)
        self.capacity = capacity or self.expected_capacity()
        self.state = ParticleState(self.capacity, dtype_of(self.precision),
                                   force_components=scene.output.force_components)
        w = p.width
        buffer = 2.0 * scene.inflow.batch_width_d + 2.0
        self.box = Box(lower=(p.x_in - buffer, -w / 2, -w / 2), upper=(p.x_out + 2.0, w / 2, w / 2),
                       periodic=(False, True, True))
        self._health_on = bool(health)
        self.schedule = schedule
        self.fused = bool(fused)
        self._kick_pending = False  # the last step's second half-kick is left to the next
        self.max_overlap_d = scene.numerics.max_overlap_d
        self.capacity_grown = 0  # times the storage grew
        self.coupling = None  # the two-way coupled gas (running/coupling.py), if the scene's
        if scene.gas.coupled:
            from taichi_shock.physics.forces.gas import GasTable
            from taichi_shock.running.coupling import GasCoupling

            table = GasTable(self.box.lower[0], self.box.upper[0], dtype=dtype_of(self.precision))
            self.coupling = GasCoupling(scene, p, table)
        self._build_engines()
        self.inflow = InflowInserter(
            x_in=p.x_in, width=w, phi0=p.phi0, u0=p.gas.u0,
            batch_width=scene.inflow.batch_width_d, mc_sweeps=scene.inflow.mc_sweeps,
            rng=self.rng, mc_backend=(inflow_backend if inflow_backend != "auto" else
                                      "taichi" if self.arch == "cpu" else "taichi-parallel"))
        # batch deletions, looked for every 8th step (docs/boundaries.md)
        self.outflow = OutflowRemover(p.x_out, slack=1.5, check_every=8)
        self.ledger = ParticleLedger()
        vc = scene.voronoi
        self.voronoi = VoronoiVolumeFraction(make_backend(vc.backend), p.x_in, p.x_out, w,
                                             outside_value=p.phi0, policy=vc.refresh,
                                             tolerance_d=vc.tolerance_d, slab_d=vc.slab_d,
                                             reach_d=vc.reach_d, full_every=vc.full_every)
        self.profile = bool(profile)
        self.timer = PhaseTimer(sync=ti.sync if self.profile and self.arch != "cpu" else None)
        self.observers: list[Observer] = []
        self.step_count = 0
        self.particle_steps = 0  # particle-steps advanced by this object (throughput)
        self.phase = "warm-up"
        self.time = 0.0
        self.last_voronoi_step = -1
        self._voronoi_exact = False
        self.add_observer("voronoi", Periodic(scene.voronoi.interval), Simulation.refresh_voronoi,
                          positions_only=True)
        if self.coupling is not None:
            self.add_observer("gas_coupling", self.coupling.trigger, self.coupling)
        self._initialised = False
        self._t_created = time.perf_counter()
        self._wall_before = 0.0  # wall seconds of earlier legs of a resumed run
        self._builds_before = 0  # neighbour list builds of earlier legs

    # ---------------------------------------------------------------- set-up
    def _build_engines(self) -> None:
        """The DEM engine, gas forces and health check over ``self.state``."""
        from taichi_shock.engine.dem import DEMEngine
        from taichi_shock.engine.health import HealthCheck
        from taichi_shock.physics.forces import GasForces

        p, scene = self.params, self.scene
        table = self.coupling.table if self.coupling is not None else None
        self.gas = (GasForces(self.state, p, scene.forces, table=table) if scene.forces.any
                    else None)
        # fused: the gas laws run in the contact pass, after each particle's contacts
        extra = (self.gas.fused.in_pass(self.state.dtype)
                 if self.fused and self.gas is not None else None)
        # the contact pass keeps its running maximum overlap for the health check
        self.dem = DEMEngine(self.state, p.contact, self.box, p.dt,
                             skin=scene.numerics.neighbor_skin_d, track_overlap=self._health_on,
                             schedule=self.schedule, extra_forces=extra)
        self.health = (HealthCheck(self.state, self.dem.forces.max_overlap_seen)
                       if self._health_on else None)

    def grow(self, needed: int, exact: bool = False) -> None:
        """Make room for at least ``needed`` particles: copy the state into larger storage
        (``GROWTH`` times the current, or ``needed`` plus a margin; ``exact``: ``needed``)
        and rebuild the engines over it. Slots, ids and every per-particle field are kept."""
        from taichi_shock.engine.state import ParticleState

        if needed <= self.capacity:
            return
        new_cap = int(needed) if exact else max(int(math.ceil(GROWTH * self.capacity)),
                                                 int(needed) + 64)
        old = self.state
        arrays = old.to_numpy(only_active=False)
        state = ParticleState(new_cap, old.dtype, force_components=old.force_components)
        state.load_numpy(arrays, next_id=old.next_id)
        self._builds_before += self.dem.rebuilds
        self.state = state
        self.capacity = new_cap
        self.capacity_grown += 1
        self._build_engines()  # its list is built on the next compute_forces()

    def _add_particles(self, pos: np.ndarray, vel: np.ndarray) -> None:
        if self.state.n + len(pos) > self.capacity:
            self.grow(self.state.n + len(pos))
        self.state.add(pos, vel)

    def expected_capacity(self) -> int:
        """Particles the domain holds at most (downstream at phie), times the safety factor."""
        p, s = self.params, self.scene
        area = p.width**2
        up = (s.domain.upstream_d + 2 * s.inflow.batch_width_d + 2) * area * p.phi0
        down = s.domain.downstream_d * area * max(p.shock.phie, p.phi0) * 1.05
        return int(math.ceil(s.numerics.capacity_factor * (up + down) / PARTICLE_VOLUME)) + 64

    def initialise(self) -> None:
        """Fill the domain at phi0 moving at u0 (the shock meets a uniform bed at t = 0)."""
        if self._initialised:
            return
        pos, vel = self.inflow.initial_fill(self.params.x_in, self.params.x_out)
        self._add_particles(pos, vel)
        if self.gas is not None:
            self.gas.prime()  # iu history starts now, also for particles placed behind the shock
        self.ledger.record_inserted(len(pos))
        self.dem.invalidate()
        self.refresh_voronoi()
        self.ledger.check(self.state, self.compute_forces())
        self._initialised = True
        self.check_health()

    def add_observer(self, name: str, trigger: Trigger, fn: Callable[[Simulation], None],
                     positions_only: bool = False) -> None:
        """Call ``fn(sim)`` after every step ``trigger`` fires on (the state settled: every
        half-kick done, unless ``positions_only`` says it reads positions only)."""
        self.observers.append(Observer(name, trigger, fn, positions_only))

    # ---------------------------------------------------------------- the step
    def compute_forces(self) -> int | None:
        """Contact then gas forces (fused: the gas laws in the contact pass). Returns the
        active count the gas laws' pass made from the ``active`` flags (for the ledger
        check), None without gas forces."""
        with self.timer("dem"):
            active = self.dem.compute_forces()
        if self.gas is None or self.fused:
            return active
        with self.timer("gas"):
            return self.gas.apply()

    def step(self, settle: bool = True) -> None:
        """Advance one time step. The order of operations is documented in the module.

        ``settle=False`` (what :meth:`run` and the runner do between host events) may leave
        the step's second half-kick to the next step, which does it in its first pass with
        the same two additions (``v += dt/2 f`` twice): one pass over the particles fewer a
        step. It never does so on a step the health check or an observer that reads more
        than positions runs on; :meth:`settle` does the kick left (``snapshot`` and
        ``state_dict`` call it)."""
        if not self._initialised:
            self.initialise()
        with self.timer("dem"):
            self.dem.first_half(2 if self._kick_pending else 1)
        self._kick_pending = False
        with self.timer("boundaries"):
            self.update_boundaries(check=False)
        active = self.compute_forces()
        with self.timer("boundaries"):
            # The ledger check of this step, on the slots as the boundaries (and a rebuild's
            # sort) left them; the count comes from the gas laws' pass when there are any.
            self.ledger.check(self.state, active)
        k = self.step_count + 1
        due = [obs for obs in self.observers if obs.trigger(k)]
        health = self.health is not None and (k % self._health_every() == 0 or bool(due))
        if settle or not self.fused or health or not all(o.positions_only for o in due):
            with self.timer("dem"):
                self.dem.second_half()
        else:
            self._kick_pending = True
        self.step_count = k
        self.particle_steps += self.state.n
        self.time += self.params.dt
        if health:
            with self.timer("dem"):
                self.check_health()
        for obs in due:
            with self.timer("voronoi" if obs.name == "voronoi" else "observers"):
                obs.fn(self)

    def settle(self) -> None:
        """Do a second half-kick that :meth:`step` left to the next step (velocities at the
        full step); nothing when none is left."""
        if self._kick_pending:
            with self.timer("dem"):
                self.dem.second_half()
            self._kick_pending = False

    def update_boundaries(self, check: bool = True) -> None:
        """Step 2; ``check=False`` leaves the ledger check to the caller (step() makes it
        after the forces, with the active count the gas kernel returns)."""
        removed = self.outflow.apply(self.state, self.step_count)
        pos, vel = self.inflow.advance(self.params.dt, self.state)
        if removed:
            self.dem.compact()  # stable, in parallel
        if len(pos):
            self._add_particles(pos, vel)
        if removed or len(pos):
            self.dem.invalidate()
        self.ledger.record(inserted=len(pos), deleted=removed)
        if check:
            self.ledger.check(self.state)

    # ---------------------------------------------------------------- health
    @staticmethod
    def _health_every() -> int:
        from taichi_shock.engine.health import HealthCheck

        return HealthCheck.EVERY

    def check_health(self):
        """Run the health check now (:mod:`taichi_shock.engine.health`); raise
        :class:`~taichi_shock.engine.health.SimulationHealthError` naming the step, a
        particle id and the likely cause when the state fails it. Returns the report (None
        when the check is off)."""
        from taichi_shock.engine.health import SimulationHealthError, worst_overlap_pair

        if self.health is None:
            return None
        rep = self.health.check(self.step_count)
        if rep.bad_slot >= 0:
            i = rep.bad_slot
            pid = int(self.state.pid[i])
            x = np.array([float(c) for c in self.state.position[i]])
            v = np.array([float(c) for c in self.state.velocity[i]])
            what = "position" if not np.isfinite(x).all() else "velocity"
            raise SimulationHealthError(
                self.step_count, pid, "non-finite", float("nan"),
                f"non-finite {what} (x = {_vec(x)}, v = {_vec(v)} in d, a0)",
                self._likely_cause(rep))
        if rep.max_overlap > self.max_overlap_d:
            a = self.state.to_numpy(only_active=True, fields=("position", "velocity", "pid"))
            pid, now = worst_overlap_pair(a["position"], a["pid"], self.params.width)
            if pid >= 0:
                named = f"this particle is in the deepest contact now, {now:.3g} d"
            else:  # the pair has passed through each other: name the fastest particle
                speed = np.nan_to_num(np.linalg.norm(a["velocity"], axis=1), nan=np.inf)
                k = int(np.argmax(speed))
                pid = int(a["pid"][k])
                named = (f"no contact now; this is the fastest particle, "
                         f"{speed[k] * self.params.scales.velocity_m_s:.4g} m/s")
            since = self.health.last.step if self.health.last is not None else 0
            raise SimulationHealthError(
                self.step_count, pid, "overlap", rep.max_overlap,
                f"a contact overlap of {rep.max_overlap:.3g} d was met between steps {since} "
                f"and {self.step_count}, beyond numerics.max_overlap_d = "
                f"{self.max_overlap_d:g} d ({named})", self._likely_cause(rep))
        self.health.last = rep
        return rep

    def _likely_cause(self, rep) -> str:
        """The time step against the Hertz contact time at the relative speed met."""
        from taichi_shock.engine.health import STEPS_PER_CONTACT_MIN, hertz_impact_speed

        p, n = self.params, self.scene.numerics
        a0 = p.scales.velocity_m_s
        how = "from the overlap met"
        v = hertz_impact_speed(rep.max_overlap, p.contact)
        if not math.isfinite(v) and self.health.last is not None:
            last = self.health.last
            v = hertz_impact_speed(last.max_overlap, p.contact)
            how = f"from the overlap met before step {last.step}"
            if not (math.isfinite(v) and v > 0) and last.max_speed > 0:
                v, how = 2.0 * last.max_speed, f"twice the largest speed at step {last.step}"
        designed = (f"numerics.impact_speed_m_s = {n.impact_speed_m_s:g} m/s"
                    if n.impact_speed_m_s else f"u0 - u1 = {p.impact_speed * a0:.4g} m/s")
        fix = ("lower numerics.dt_s (or numerics.dt_contact_fraction), or set "
               "numerics.impact_speed_m_s to the fastest impacts")
        if not (math.isfinite(v) and v > 0):
            return (f"the time step dt = {p.dt_s:.3g} s is likely too large for the impacts "
                    f"met (it was chosen for impacts at {designed}), or the state was loaded "
                    f"from a bad restart; {fix}")
        t_c = p.contact.contact_time(v)
        steps = t_c / p.dt
        tc_s = t_c * p.scales.time_s
        if steps < STEPS_PER_CONTACT_MIN:
            return (f"the time step: impacts at about {v * a0:.4g} m/s ({how}) last "
                    f"t_c = {tc_s:.3g} s, only {steps:.2g} steps of dt = {p.dt_s:.3g} s (a "
                    f"contact needs at least {STEPS_PER_CONTACT_MIN:g}; dt was chosen for "
                    f"impacts at {designed}); {fix}")
        return (f"impacts at about {v * a0:.4g} m/s ({how}; t_c = {tc_s:.3g} s = "
                f"{steps:.3g} steps, resolved) press the particles deeper than the limit: "
                "they are too soft for these impacts (particles.youngs_modulus_pa), or "
                "raise numerics.max_overlap_d")

    def refresh_voronoi(self, full: bool = False) -> None:
        self.voronoi.refresh(self.state, full=full)
        self.last_voronoi_step = self.step_count
        self._voronoi_exact = full or self.voronoi.policy == "full"

    def ensure_fresh_voronoi(self) -> None:
        """Samplers call this: every cell's phi_v computed at this very step (an adaptive
        refresh keeps some cells from earlier steps; statistics of phi_v must not)."""
        if self.last_voronoi_step != self.step_count or not self._voronoi_exact:
            with self.timer("voronoi"):
                self.refresh_voronoi(full=True)

    def run(self, steps: int, callback: Callable[[Simulation], None] | None = None) -> None:
        """Advance ``steps`` steps; ``callback(sim)`` after each (e.g. a progress bar)."""
        if not self._initialised:
            self.initialise()
        steps = int(steps)
        try:
            for i in range(steps):
                self.step(settle=i == steps - 1)
                if callback is not None:
                    callback(self)
        finally:
            self.settle()

    # ---------------------------------------------------------------- views
    def snapshot(self, fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """NumPy copies of the active particles' fields (engine units): all of them, or
        only ``fields`` (e.g. ``("position", "velocity", "phi_v")``)."""
        self.settle()
        return self.state.to_numpy(only_active=True, fields=fields)

    def in_domain(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        x = arrays["position"][:, 0]
        return (x >= self.params.x_in) & (x <= self.params.x_out)

    @property
    def steps_per_flow_through(self) -> int:
        return int(math.ceil(self.params.flow_through_time / self.params.dt))

    def planned_steps(self) -> tuple[int, int]:
        """(total steps, warm-up steps) from the scene's run length."""
        n = self.scene.numerics
        total = n.steps if n.steps is not None else int(
            math.ceil(n.flow_throughs * self.steps_per_flow_through))
        if n.steps is not None:
            warm = min(total - 1, int(round(n.warmup_flow_throughs
                                            * self.steps_per_flow_through)))
        else:
            warm = int(round(n.warmup_flow_throughs * self.steps_per_flow_through))
        return total, max(0, warm)

    def timings(self) -> dict[str, float]:
        t = {f"{k}_s": v for k, v in self.timer.seconds.items()}
        wall = self._wall_before + time.perf_counter() - self._t_created
        t["wall_s"] = wall
        t["other_s"] = wall - sum(self.timer.seconds.values())  # set-up, compilation, Python
        t["particle_steps"] = self.particle_steps
        t["voronoi_calls"] = self.voronoi.calls
        t["voronoi_backend"] = getattr(self.voronoi.backend, "name", "?")
        t["voronoi_fallback"] = getattr(self.voronoi.backend, "fallback_reason", None)
        st = self.voronoi.stats()
        t["voronoi_refresh"] = st["policy"]
        t["voronoi_built_fraction"] = st["built_fraction"]
        t["voronoi_s_per_call"] = self.voronoi.seconds / max(1, self.voronoi.calls)
        t["voronoi_full_refreshes"] = st["full_refreshes"]
        # inside the phases: the inflow's Monte Carlo batches (the initial fill's, then those
        # of boundaries_s), the neighbour list builds (dem_s)
        t["inflow_s"] = self.inflow.seconds
        t["inflow_batches"] = self.inflow.batches
        t["inflow_mc_backend"] = self.inflow.mc_backend
        t["list_builds"] = self._builds_before + self.dem.rebuilds
        return t

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> tuple[dict[str, np.ndarray], dict]:
        """Everything needed to continue bit for bit: arrays and JSON-able metadata."""
        self.settle()
        self.dem.compact()  # parallel, the same slots as the state's serial compaction
        arrays = self.state.to_numpy(only_active=False)
        meta = {
            "step": self.step_count,
            "time": self.time,
            "next_id": self.state.next_id,
            "last_voronoi_step": self.last_voronoi_step,
            "voronoi": self.voronoi.state_dict(),
            "rng": self.rng.bit_generator.state,
            "ledger": self.ledger.as_dict(),
            "inflow": self.inflow.state_dict(),
            "timings": self.timer.seconds,
            "wall_s": self._wall_before + time.perf_counter() - self._t_created,
            "particle_steps": self.particle_steps,
            "list_builds": self._builds_before + self.dem.rebuilds,
            "capacity": self.capacity,
        }
        if self.coupling is not None:
            meta["gas_coupling"] = self.coupling.state_dict()
        # Rebuild neighbour lists here as a resumed run will, so both continue identically.
        self.dem.invalidate()
        return arrays, meta

    def load_state_dict(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        n = len(arrays["position"])
        self.grow(max(n, int(meta.get("capacity", 0))), exact=True)  # storage that grew
        self.state.load_numpy(arrays, next_id=int(meta["next_id"]))
        self.step_count = int(meta["step"])
        self.time = float(meta["time"])
        self.last_voronoi_step = int(meta["last_voronoi_step"])
        self.voronoi.load_state_dict(meta.get("voronoi"))
        self.rng.bit_generator.state = meta["rng"]
        self.ledger.load_dict(meta["ledger"])
        self.inflow.load_state_dict(meta["inflow"])
        self.timer.seconds.update(meta.get("timings", {}))
        self._wall_before = float(meta.get("wall_s", 0.0))
        self._builds_before = int(meta.get("list_builds", 0)) - self.dem.rebuilds
        self.particle_steps = int(meta.get("particle_steps", 0))
        if self.coupling is not None and "gas_coupling" in meta:
            self.coupling.load_state_dict(meta["gas_coupling"])
        self.dem.invalidate()
        self._initialised = True
        self.ledger.check(self.state)
        self.check_health()  # a bad restart stops here


def _vec(a: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(c):.4g}" for c in a) + ")"
