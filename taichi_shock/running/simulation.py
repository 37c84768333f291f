"""Simulation: scene -> engine. Owns the particle state, the DEM engine, the gas forces, the
open boundaries and the observers; the order of one step lives in :meth:`Simulation.step`.

    scene = taichi_shock.load_scene("scenes/case1_reduced_e0.7.toml")
    sim = Simulation(scene)
    sim.run(1000)
    arrays = sim.snapshot()          # NumPy copies of the active particles

One step (velocity Verlet as LIGGGHTS ``nve/sphere``, see docs/architecture.md):

1. half kick + drift, wrap y and z                    (DEMEngine.first_half)
2. outflow removal, inflow insertion, compaction       (OutflowRemover, InflowInserter)
3. neighbour check, contact forces                     (DEMEngine.compute_forces)
4. gas forces + inviscid-unsteady history              (GasForces.apply, one launch)
5. ledger check (every step; the active count comes from the gas kernel of step 4 when there
   are gas forces, else from ``state.n_active``); half kick   (DEMEngine.second_half)
6. observers on their triggers (Voronoi refresh first, then samplers/writers)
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


class Simulation:
    """The engine for one scene. Taichi is initialised here (arch and precision of the scene
    unless overridden; ``threads`` and ``cpus`` as in :func:`~taichi_shock.engine.backend.init_taichi`,
    e.g. ``cpus=[0]``: one thread pinned to CPU 0, the fastest for small scenes)."""

    def __init__(self, scene: Scene, *, arch: str | None = None, precision: str | None = None,
                 threads: int | None = None, capacity: int | None = None, cpus=None):
        import taichi as ti

        from taichi_shock.domain.inflow import InflowInserter
        from taichi_shock.domain.ledger import ParticleLedger
        from taichi_shock.domain.outflow import OutflowRemover
        from taichi_shock.engine.dem import DEMEngine
        from taichi_shock.engine.geometry import Box
        from taichi_shock.engine.state import ParticleState
        from taichi_shock.physics.forces import GasForces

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
        self.dem = DEMEngine(self.state, p.contact, self.box, p.dt,
                             skin=scene.numerics.neighbor_skin_d)
        self.gas = GasForces(self.state, p, scene.forces) if scene.forces.any else None
        self.inflow = InflowInserter(
            x_in=p.x_in, width=w, phi0=p.phi0, u0=p.gas.u0,
            batch_width=scene.inflow.batch_width_d, mc_sweeps=scene.inflow.mc_sweeps,
            rng=self.rng, mc_backend="taichi" if self.arch == "cpu" else "numpy")
        # batch deletions, looked for every 8th step (docs/boundaries.md)
        self.outflow = OutflowRemover(p.x_out, slack=1.5, check_every=8)
        self.ledger = ParticleLedger()
        vc = scene.voronoi
        self.voronoi = VoronoiVolumeFraction(make_backend(vc.backend), p.x_in, p.x_out, w,
                                             outside_value=p.phi0, policy=vc.refresh,
                                             tolerance_d=vc.tolerance_d, slab_d=vc.slab_d,
                                             reach_d=vc.reach_d, full_every=vc.full_every)
        self.timer = PhaseTimer(sync=ti.sync if self.arch == "cuda" else None)
        self.observers: list[Observer] = []
        self.step_count = 0
        self.particle_steps = 0  # particle-steps advanced by this object (throughput)
        self.phase = "warm-up"
        self.time = 0.0
        self.last_voronoi_step = -1
        self._voronoi_exact = False
        self.add_observer("voronoi", Periodic(scene.voronoi.interval), Simulation.refresh_voronoi)
        self._initialised = False
        self._t_created = time.perf_counter()
        self._wall_before = 0.0  # wall seconds of earlier legs of a resumed run
        self._builds_before = 0  # neighbour list builds of earlier legs

    # ---------------------------------------------------------------- set-up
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
        self.state.add(pos, vel)
        if self.gas is not None:
            self.gas.prime()  # iu history starts now, also for particles placed behind the shock
        self.ledger.record_inserted(len(pos))
        self.dem.invalidate()
        self.refresh_voronoi()
        self.ledger.check(self.state, self.compute_forces())
        self._initialised = True

    def add_observer(self, name: str, trigger: Trigger, fn: Callable[[Simulation], None]) -> None:
        self.observers.append(Observer(name, trigger, fn))

    # ---------------------------------------------------------------- the step
    def compute_forces(self) -> int | None:
        """Contact then gas forces. Returns the active count the gas kernel made from the
        ``active`` flags (for the ledger check), None without gas forces."""
        with self.timer("dem"):
            self.dem.compute_forces()
        if self.gas is None:
            return None
        with self.timer("gas"):
            return self.gas.apply()

    def step(self) -> None:
        """Advance one time step. The order of operations is documented in the module."""
        if not self._initialised:
            self.initialise()
        with self.timer("dem"):
            self.dem.first_half()
        with self.timer("boundaries"):
            self.update_boundaries(check=False)
        active = self.compute_forces()
        with self.timer("boundaries"):
            # The ledger check of this step, on the slots as the boundaries (and a rebuild's
            # sort) left them; the count comes from the gas kernel when there is one.
            self.ledger.check(self.state, active)
        with self.timer("dem"):
            self.dem.second_half()
        self.step_count += 1
        self.particle_steps += self.state.n
        self.time += self.params.dt
        for obs in self.observers:
            if obs.trigger(self.step_count):
                with self.timer("voronoi" if obs.name == "voronoi" else "observers"):
                    obs.fn(self)

    def update_boundaries(self, check: bool = True) -> None:
        """Step 2; ``check=False`` leaves the ledger check to the caller (step() makes it
        after the forces, with the active count the gas kernel returns)."""
        removed = self.outflow.apply(self.state, self.step_count)
        pos, vel = self.inflow.advance(self.params.dt, self.state)
        if removed:
            self.state.compact()
        if len(pos):
            self.state.add(pos, vel)
        if removed or len(pos):
            self.dem.invalidate()
        self.ledger.record(inserted=len(pos), deleted=removed)
        if check:
            self.ledger.check(self.state)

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
        for _ in range(int(steps)):
            self.step()
            if callback is not None:
                callback(self)

    # ---------------------------------------------------------------- views
    def snapshot(self, fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """NumPy copies of the active particles' fields (engine units): all of them, or
        only ``fields`` (e.g. ``("position", "velocity", "phi_v")``)."""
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
        self.state.compact()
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
        }
        # Rebuild neighbour lists here as a resumed run will, so both continue identically.
        self.dem.invalidate()
        return arrays, meta

    def load_state_dict(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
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
        self.dem.invalidate()
        self._initialised = True
        self.ledger.check(self.state)
