"""Scene files: TOML in SI units -> validated, frozen dataclasses.

One schema (``SCHEMA``) drives loading, validation and the key-by-key reference in
``docs/scenes.md`` (``taichi-shock scene-doc`` regenerates it). A scene is validated once,
completely: every problem is collected and reported together, each naming its key, and
:class:`SceneError` carries the list. Nothing downstream reads TOML.
"""

from __future__ import annotations

import difflib
import math
import re
import sys
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MAX_INFLOW_PHI0 = 0.30
"""Largest pre-shock volume fraction the inflow inserter supports."""

NAME_CHARACTERS = "A-Z a-z 0-9 . _ -"
_NAME_RE = re.compile(r"[A-Za-z0-9._-]{1,100}")


def name_problem(name: str, key: str = "scene.name") -> str | None:
    """Why ``name`` cannot be a folder name (a plain file name of :data:`NAME_CHARACTERS`,
    1 to 100 of them, not ``.`` or ``..``), or None when it can."""
    if _NAME_RE.fullmatch(name) and name not in (".", ".."):
        return None
    if not name:
        why = "is empty"
    elif name in (".", ".."):
        why = "is not a folder name"
    elif len(name) > 100:
        why = f"is {len(name)} characters long"
    else:
        bad = sorted({c for c in name if not re.fullmatch(r"[A-Za-z0-9._-]", c)})
        why = "holds " + " ".join(repr(c) for c in bad)
    return (f"{key}: {name!r} {why}; it names the run's folder, so it must be a plain file "
            f"name of 1 to 100 characters among {NAME_CHARACTERS}, not . or ..")


class SceneError(ValueError):
    """An invalid scene. ``problems`` holds one line per problem, each naming its key."""

    def __init__(self, problems: list[str], source: str = "<scene>"):
        self.problems = list(problems)
        self.source = source
        super().__init__(f"{source}: {len(problems)} problem(s):\n" + "\n".join(problems))


@dataclass(frozen=True)
class Key:
    """One scene key: its type, unit, default, allowed range and meaning."""

    name: str
    type: type | tuple[type, ...]
    default: Any
    doc: str
    unit: str = "-"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    optional: bool = False  # default None allowed

    def range_text(self) -> str:
        if self.choices is not None:
            return " | ".join(repr(c) if isinstance(c, str) else str(c) for c in self.choices)
        if self.lo is None and self.hi is None:
            return "any"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        lb = "(" if (self.lo_open or self.lo is None) else "["
        rb = ")" if (self.hi_open or self.hi is None) else "]"
        return f"{lb}{lo}, {hi}{rb}"


def _k(name, type_, default, doc, unit="-", **kw) -> Key:
    return Key(name, type_, default, doc, unit, **kw)


F = (int, float)  # TOML integers are accepted where a float is expected

SCHEMA: dict[str, list[Key]] = {
    "scene": [
        _k("name", str, "scene", "Name of the scene, used as a folder name (runs/<name>, a "
           "sweep's OUT/<name>): a plain file name of 1 to 100 characters among A-Z a-z 0-9 "
           "and . _ -, not . or .."),
        _k("description", str, "", "Free text, copied into the outputs."),
    ],
    "domain": [
        _k("upstream_d", F, 50.0, "Length upstream of the shock: the inflow plane is at "
           "x = -upstream_d.", "d", lo=0, lo_open=True, hi=1e5),
        _k("downstream_d", F, 150.0, "Length downstream of the shock: the outflow plane is "
           "at x = +downstream_d.", "d", lo=0, lo_open=True, hi=1e5),
        _k("width_d", F, 30.0, "Transverse width in y and in z (both periodic), centred on 0.",
           "d", lo=0, lo_open=True, hi=1e4),
    ],
    "particles": [
        _k("diameter_m", F, 100e-6, "Particle diameter d (all particles are identical).",
           "m", lo=0, lo_open=True, hi=1.0),
        _k("youngs_modulus_pa", F, 70e9, "Young's modulus Y.", "Pa", lo=0, lo_open=True,
           hi=1e13),
        _k("poisson_ratio", F, 0.35, "Poisson ratio nu.", "-", lo=-1, hi=0.5, lo_open=True,
           hi_open=True),
        _k("density_kg_m3", F, 2700.0, "Particle material density rho_p.", "kg/m^3", lo=0,
           lo_open=True, hi=1e5),
        _k("restitution", F, 0.7, "Normal coefficient of restitution e of the Hertz "
           "spring-dashpot (LIGGGHTS gran model hertz); e = 1 is undamped.", "-",
           lo=0, lo_open=True, hi=1),
    ],
    "gas": [
        _k("kinematic_viscosity_m2_s", F, 5e-6, "Gas kinematic viscosity nu_g (constant; "
           "0.05 cm^2/s in the paper).", "m^2/s", lo=0, lo_open=True, hi=1.0),
        _k("density_ratio", F, 100.0, "rho_p / rho0, particle over pre-shock gas density.",
           "-", lo=0, lo_open=True, hi=1e6),
        _k("sound_speed_m_s", F, 343.11, "Pre-shock gas sound speed a0.", "m/s", lo=0,
           lo_open=True, hi=1e5),
        _k("gamma", F, 1.4, "Gas ratio of specific heats.", "-", lo=1, lo_open=True, hi=5/3),
        _k("delta", F, 1.0, "c / c_p, particle over gas specific heat (0: no heat exchange).",
           "-", lo=0, hi=1e3),
        _k("mach", F, 1.0, "Pure-gas Mach number M_g0 = u0/a0 of the incoming flow; u0 is "
           "the lab-frame shock speed.", "-", lo=0, lo_open=True, hi=50),
        _k("phi0", F, 0.1, "Pre-shock particle volume fraction.", "-", lo=0, lo_open=True,
           hi=0.5),
        _k("model", str, "frozen", "Gas model: 'frozen' (the paper's: pre-shock gas upstream "
           "of x = 0, the multiphase equilibrium downstream) or 'coupled' (a steady 1D gas "
           "made consistent with the particles' slab-averaged fluxes by a fixed-point "
           "iteration during the run; docs/model.md, \"Two-way coupled gas\").",
           choices=("frozen", "coupled")),
        _k("coupling_interval_flow_throughs", F, 0.5, "Coupled gas: length of one "
           "fixed-point window (particle fluxes averaged, then the gas updated), in "
           "flow-through times of the domain.", "-", lo=0, lo_open=True, hi=1e3),
        _k("coupling_interval_steps", int, None, "Coupled gas: window length in steps "
           "(overrides coupling_interval_flow_throughs).", "steps", lo=1, hi=1e10,
           optional=True),
        _k("coupling_settle_fraction", F, 0.5, "Coupled gas: leading fraction of each window "
           "left out of the flux average (the particles' response to the last gas update).",
           "-", lo=0, hi=1, hi_open=True),
        _k("coupling_sample_steps", int, 20, "Coupled gas: particle slab fluxes are sampled "
           "every N steps inside the averaged part of a window.", "steps", lo=1, hi=1e9),
        _k("coupling_relaxation", F, 0.5, "Coupled gas: under-relaxation omega of the stored "
           "fluxes, F <- F + omega (F_new - F) (the first update takes F_new).", "-", lo=0,
           lo_open=True, hi=1),
        _k("coupling_tolerance", F, 1e-3, "Coupled gas: converged when the largest relative "
           "change of the gas velocity over the slabs in one update is below this (keep it "
           "above the DEM noise, about 1e-3).", "-", lo=0, lo_open=True, hi=1),
        _k("coupling_slab_d", F, 5.0, "Coupled gas: width of the slabs on which particle "
           "fluxes are averaged and the gas is solved; upstream_d and downstream_d must be "
           "multiples of it (x = 0 is a slab edge).", "d", lo=0.5, hi=100),
    ],
    "forces": [
        _k("quasi_steady", bool, True, "Quasi-steady drag (Faxen, Rowe, Wen-Yu; eq 18)."),
        _k("pressure_gradient", bool, True, "Pressure-gradient force (eq 19)."),
        _k("inviscid_unsteady", bool, True, "Inviscid-unsteady force (eq 20, recursive "
           "convolution)."),
        _k("kernel_sound_speed_ratio", F, 1.0, "a / a0: the sound speed that sets the "
           "inviscid-unsteady kernel's time scale R/a.", "-", lo=0, lo_open=True, hi=100),
    ],
    "numerics": [
        _k("dt_s", F, None, "Time step. When absent, dt = dt_contact_fraction * t_c(v_impact).",
           "s", lo=0, lo_open=True, hi=1.0, optional=True),
        _k("dt_contact_fraction", F, 0.1, "dt as a fraction of the Hertz contact time at the "
           "fastest expected impact speed.", "-", lo=0, lo_open=True, hi=0.2),
        _k("impact_speed_m_s", F, None, "Fastest expected impact speed v_impact; default: the "
           "velocity jump u0 - u1 across the shock.", "m/s", lo=0, lo_open=True, hi=1e5,
           optional=True),
        _k("steps", int, None, "Run length in steps (overrides flow_throughs).", "-", lo=1,
           hi=1e10, optional=True),
        _k("flow_throughs", F, 4.0, "Run length in flow-through times of the domain (the time "
           "a particle takes from the inflow to the outflow plane at the equilibrium speeds).",
           "-", lo=0, lo_open=True, hi=1e4),
        _k("warmup_flow_throughs", F, 1.0, "Flow-through times before statistics are sampled.",
           "-", lo=0, hi=1e4),
        _k("arch", str, "auto", "Taichi backend: auto picks cuda when present, else cpu.",
           choices=("auto", "cpu", "cuda")),
        _k("precision", str, "f64", "Floating-point precision of the particle state.",
           choices=("f64", "f32")),
        _k("seed", int, 12345, "Seed of every random stream (insertion, initial state).", "-",
           lo=0, hi=2**63 - 1),
        _k("neighbor_skin_d", F, 0.3, "Verlet skin: the list holds pairs closer than 1 + skin "
           "and is rebuilt when the rigorous relative-displacement bound reaches the skin "
           "(0.3: fastest of 0.1/0.2/0.3 on full-size case 1, docs/performance.md).", "d",
           lo=0, lo_open=True, hi=2),
        _k("capacity_factor", F, 1.5, "Particle storage as a multiple of the expected count; "
           "grown on overflow (by 1.5x, the engines rebuilt over the larger storage).", "-",
           lo=1, hi=10),
        _k("max_overlap_d", F, 0.2, "Health check: the run stops (exit 1, summary.json "
           "status failed) when a contact overlap deeper than this is met, or a position or "
           "velocity is not finite; checked every 16 steps and before every output. Normal "
           "runs reach 0.01-0.065 d; a deeper contact was under-resolved by dt or the "
           "particles are too soft (taichi_shock/engine/health.py).", "d", lo=0,
           lo_open=True, hi=1),
    ],
    "voronoi": [
        _k("interval", int, 30, "Refresh each particle's Voronoi volume fraction every N "
           "steps (30: profiles within 2 % of N = 10; docs/refresh_interval.md).", "steps",
           lo=1, hi=1e9),
        _k("backend", str, "auto", "Tessellation backend: 'voro++' (host, pyvoro2), 'taichi' "
           "(kernels, CPU or CUDA), or 'auto' (the faster one that passes its self-check).",
           choices=("auto", "voro++", "taichi")),
        _k("refresh", str, "adaptive", "Which cells a refresh rebuilds: 'full' (all), or "
           "'adaptive' (only the x slabs whose particles moved relative to each other by more "
           "than tolerance_d since their cells were built; a common translation costs "
           "nothing; docs/refresh_interval.md).", choices=("adaptive", "full")),
        _k("tolerance_d", F, 0.02, "Adaptive refresh: relative displacement that makes a slab "
           "stale; a kept cell's volume is off by at most about 3 * tolerance_d relative.",
           "d", lo=1e-6, hi=0.1),
        _k("slab_d", F, 2.0, "Adaptive refresh: width of the x slabs.", "d", lo=0.5, hi=50),
        _k("reach_d", F, 2.0, "Adaptive refresh: particles within this x distance of a slab "
           "(in slabs, rounded up) count towards its relative displacement.",
           "d", lo=1, hi=100),
        _k("full_every", int, 100, "Adaptive refresh: every this many refreshes rebuild all "
           "cells anyway.", "refreshes", lo=1, hi=1e9),
    ],
    "inflow": [
        _k("batch_width_d", F, 5.0, "Width of each batch of particles generated upstream of "
           "the inflow plane.", "d", lo=1, hi=100),
        _k("mc_sweeps", int, 60, "Hard-sphere Monte Carlo sweeps that equilibrate each batch "
           "against the particles already placed (60 converges g(contact) at phi0 <= 0.1; "
           "use about 100 at phi0 >= 0.25, docs/boundaries.md).", "-", lo=0, hi=10000),
    ],
    "output": [
        _k("dir", str, None, "Output folder; default runs/<name>. The CLI's --out wins.",
           optional=True),
        _k("snapshot_interval", int, 0, "Particle snapshots (HDF5, and VTK when vtk = true) "
           "every N steps; 0 = none.", "steps", lo=0, hi=1e10),
        _k("stats_interval", int, 200, "Statistics samples every N steps during sampling.",
           "steps", lo=0, hi=1e10),
        _k("checkpoint_interval", int, 0, "Checkpoints every N steps; 0 = none.", "steps",
           lo=0, hi=1e10),
        _k("vtk", bool, False, "Also write .vtp snapshots in a .pvd series for ParaView."),
        _k("images", bool, False, "Also write PNG pseudocolor slices at each snapshot."),
        _k("force_components", bool, False, "Store each particle's force components (qs, pg, "
           "iu, contact) in the snapshots."),
        _k("progress", bool, True, "Show a progress bar on long runs."),
    ],
}


@dataclass(frozen=True)
class SceneMeta:
    name: str = "scene"
    description: str = ""


@dataclass(frozen=True)
class DomainConfig:
    upstream_d: float = 50.0
    downstream_d: float = 150.0
    width_d: float = 30.0

    @property
    def length_d(self) -> float:
        return self.upstream_d + self.downstream_d

    @property
    def x_in(self) -> float:
        return -self.upstream_d

    @property
    def x_out(self) -> float:
        return self.downstream_d


@dataclass(frozen=True)
class ParticleConfig:
    diameter_m: float = 100e-6
    youngs_modulus_pa: float = 70e9
    poisson_ratio: float = 0.35
    density_kg_m3: float = 2700.0
    restitution: float = 0.7


@dataclass(frozen=True)
class GasConfig:
    kinematic_viscosity_m2_s: float = 5e-6
    density_ratio: float = 100.0
    sound_speed_m_s: float = 343.11
    gamma: float = 1.4
    delta: float = 1.0
    mach: float = 1.0
    phi0: float = 0.1
    model: str = "frozen"
    coupling_interval_flow_throughs: float = 0.5
    coupling_interval_steps: int | None = None
    coupling_settle_fraction: float = 0.5
    coupling_sample_steps: int = 20
    coupling_relaxation: float = 0.5
    coupling_tolerance: float = 1e-3
    coupling_slab_d: float = 5.0

    @property
    def coupled(self) -> bool:
        return self.model == "coupled"


@dataclass(frozen=True)
class ForcesConfig:
    quasi_steady: bool = True
    pressure_gradient: bool = True
    inviscid_unsteady: bool = True
    kernel_sound_speed_ratio: float = 1.0

    @property
    def any(self) -> bool:
        return self.quasi_steady or self.pressure_gradient or self.inviscid_unsteady


@dataclass(frozen=True)
class NumericsConfig:
    dt_s: float | None = None
    dt_contact_fraction: float = 0.1
    impact_speed_m_s: float | None = None
    steps: int | None = None
    flow_throughs: float = 4.0
    warmup_flow_throughs: float = 1.0
    arch: str = "auto"
    precision: str = "f64"
    seed: int = 12345
    neighbor_skin_d: float = 0.3
    capacity_factor: float = 1.5
    max_overlap_d: float = 0.2


@dataclass(frozen=True)
class VoronoiConfig:
    interval: int = 30
    backend: str = "auto"
    refresh: str = "adaptive"
    tolerance_d: float = 0.02
    slab_d: float = 2.0
    reach_d: float = 2.0
    full_every: int = 100


@dataclass(frozen=True)
class InflowConfig:
    batch_width_d: float = 5.0
    mc_sweeps: int = 60


@dataclass(frozen=True)
class OutputConfig:
    dir: str | None = None
    snapshot_interval: int = 0
    stats_interval: int = 200
    checkpoint_interval: int = 0
    vtk: bool = False
    images: bool = False
    force_components: bool = False
    progress: bool = True


_TABLES: dict[str, type] = {
    "scene": SceneMeta,
    "domain": DomainConfig,
    "particles": ParticleConfig,
    "gas": GasConfig,
    "forces": ForcesConfig,
    "numerics": NumericsConfig,
    "voronoi": VoronoiConfig,
    "inflow": InflowConfig,
    "output": OutputConfig,
}


@dataclass(frozen=True)
class Scene:
    """A validated scene, SI units as in the file. Immutable; use :func:`dataclasses.replace`
    (or :meth:`with_overrides`) to derive variants."""

    scene: SceneMeta = field(default_factory=SceneMeta)
    domain: DomainConfig = field(default_factory=DomainConfig)
    particles: ParticleConfig = field(default_factory=ParticleConfig)
    gas: GasConfig = field(default_factory=GasConfig)
    forces: ForcesConfig = field(default_factory=ForcesConfig)
    numerics: NumericsConfig = field(default_factory=NumericsConfig)
    voronoi: VoronoiConfig = field(default_factory=VoronoiConfig)
    inflow: InflowConfig = field(default_factory=InflowConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    source_text: str = field(default="", compare=False, repr=False)

    @property
    def name(self) -> str:
        return self.scene.name

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {
            t: {f.name: getattr(getattr(self, t), f.name) for f in fields(_TABLES[t])}
            for t in _TABLES
        }

    def to_toml(self) -> str:
        """The full scene, every key explicit, as TOML text (None values omitted)."""
        out = []
        for table, values in self.to_dict().items():
            out.append(f"[{table}]")
            for k, v in values.items():
                if v is None:
                    continue
                out.append(f"{k} = {_toml_value(v)}")
            out.append("")
        return "\n".join(out)

    def with_overrides(self, overrides: dict[str, Any]) -> Scene:
        """A new, re-validated scene with ``{"table.key": value}`` overrides applied."""
        data = self.to_dict()
        for dotted, value in overrides.items():
            table, _, key = dotted.partition(".")
            if table not in data or key not in data[table]:
                raise SceneError([f"{dotted}: unknown key{_suggest(dotted, _all_keys())}"])
            data[table][key] = value
        data = {t: {k: v for k, v in d.items() if v is not None} for t, d in data.items()}
        return scene_from_dict(data, source=f"{self.name} (overridden)")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _all_keys() -> list[str]:
    return [f"{t}.{k.name}" for t, keys in SCHEMA.items() for k in keys]


def _suggest(word: str, candidates: list[str]) -> str:
    m = difflib.get_close_matches(word, candidates, n=1, cutoff=0.5)
    return f" (did you mean '{m[0]}'?)" if m else ""


def _type_name(t: type | tuple[type, ...]) -> str:
    if t == F:
        return "number"
    return {str: "string", int: "integer", bool: "boolean"}.get(t, str(t))


def _check_value(path: str, key: Key, value: Any, problems: list[str]) -> Any:
    t = key.type
    ok = isinstance(value, t) and not (isinstance(value, bool) and t is not bool)
    if not ok:
        problems.append(
            f"{path}: expected {_type_name(t)}, got {type(value).__name__} {value!r}"
        )
        return key.default
    if t == F:
        value = float(value)
        if not math.isfinite(value):
            problems.append(f"{path}: must be finite, got {value!r}")
            return key.default
    if key.choices is not None and value not in key.choices:
        problems.append(f"{path}: {value!r} is not one of {key.range_text()}")
        return key.default
    if key.lo is not None or key.hi is not None:
        bad = (
            key.lo is not None and (value < key.lo or (key.lo_open and value == key.lo))
        ) or (key.hi is not None and (value > key.hi or (key.hi_open and value == key.hi)))
        if bad:
            problems.append(f"{path}: {value!r} is outside the allowed range {key.range_text()}")
            return key.default
    return value


def scene_from_dict(data: dict[str, Any], source: str = "<scene>") -> Scene:
    """Validate a parsed scene (nested dicts as from TOML) into a :class:`Scene`."""
    problems: list[str] = []
    tables: dict[str, Any] = {}
    known_tables = list(SCHEMA)
    for tname in data:
        if tname not in SCHEMA:
            hint = _suggest(tname, known_tables + _all_keys())
            problems.append(f"{tname}: unknown table{hint}; tables are {', '.join(SCHEMA)}")
        elif not isinstance(data[tname], dict):
            problems.append(f"{tname}: expected a table [{tname}], got {data[tname]!r}")
    for tname, keys in SCHEMA.items():
        given = data.get(tname, {})
        if not isinstance(given, dict):
            given = {}
        names = [k.name for k in keys]
        for kname in given:
            if kname not in names:
                cands = [f"{tname}.{n}" for n in names] + _all_keys()
                problems.append(
                    f"{tname}.{kname}: unknown key{_suggest(f'{tname}.{kname}', cands)}"
                )
        values = {}
        for key in keys:
            if key.name in given:
                v = given[key.name]
                values[key.name] = _check_value(f"{tname}.{key.name}", key, v, problems)
            else:
                values[key.name] = key.default
        tables[tname] = _TABLES[tname](**values)
    bad_name = name_problem(tables["scene"].name)
    if bad_name:
        problems.append(bad_name)
    scene = Scene(**tables)
    if not problems:
        problems.extend(_check_combinations(scene))
    if problems:
        raise SceneError(problems, source)
    return scene


def _check_combinations(scene: Scene) -> list[str]:
    """Checks that need several keys at once (physically impossible combinations)."""
    from taichi_shock.physics.contact import hertz_contact_time_s  # scalar physics, no Taichi state
    from taichi_shock.physics.shock import MultiphaseShock, ShockError

    problems: list[str] = []
    g, p, n, dom = scene.gas, scene.particles, scene.numerics, scene.domain
    if g.phi0 > MAX_INFLOW_PHI0:
        problems.append(
            f"gas.phi0: {g.phi0} exceeds {MAX_INFLOW_PHI0}, the largest volume fraction the "
            "inflow inserter supports as an equilibrium hard-sphere fluid"
        )
    try:
        shock = MultiphaseShock.solve(g.phi0, g.delta, g.density_ratio, g.gamma, g.mach)
    except ShockError as exc:
        problems.append(f"gas: no multiphase shock for these values: {exc}")
        return problems
    a0 = g.sound_speed_m_s
    v_imp = n.impact_speed_m_s or (shock.gas_states().u0 - shock.gas_states().u1) * a0
    t_c = hertz_contact_time_s(p.diameter_m, p.youngs_modulus_pa, p.poisson_ratio,
                               p.density_kg_m3, v_imp)
    if n.dt_s is not None and n.dt_s > 0.2 * t_c:
        problems.append(
            f"numerics.dt_s: {n.dt_s:.3g} s exceeds 0.2 x the Hertz contact time "
            f"{t_c:.3g} s at the fastest expected impact ({v_imp:.4g} m/s); "
            f"allowed range (0, {0.2 * t_c:.3g}]"
        )
    cell_d = 1.0 + n.neighbor_skin_d
    if dom.width_d < 3 * cell_d:
        problems.append(
            f"domain.width_d: {dom.width_d} d is narrower than three neighbour cells "
            f"(3 x {cell_d:g} d); allowed range [{3 * cell_d:g}, 1e4]"
        )
    if scene.inflow.batch_width_d > dom.upstream_d:
        problems.append(
            f"inflow.batch_width_d: {scene.inflow.batch_width_d} d is longer than the upstream "
            f"region domain.upstream_d = {dom.upstream_d} d"
        )
    if g.coupled:
        w = g.coupling_slab_d
        for key, length in (("upstream_d", dom.upstream_d), ("downstream_d", dom.downstream_d)):
            k = length / w
            if abs(k - round(k)) > 1e-9 or round(k) < 1:
                problems.append(
                    f"domain.{key}: {length} d is not a whole number of coupled-gas slabs "
                    f"(gas.coupling_slab_d = {w} d); x = 0 must be a slab edge")
        if g.mach < 1.0:
            problems.append(
                f"gas.mach: {g.mach} < 1; the coupled gas model needs M_g0 >= 1 (allowed "
                "range [1, 50] with gas.model = 'coupled')")
    if n.warmup_flow_throughs >= n.flow_throughs and n.steps is None:
        problems.append(
            f"numerics.warmup_flow_throughs: {n.warmup_flow_throughs} must be less than "
            f"numerics.flow_throughs = {n.flow_throughs}, or nothing is sampled"
        )
    return problems


def loads_scene(text: str, source: str = "<string>") -> Scene:
    """Parse and validate TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError([f"TOML syntax error: {exc}"], source) from None
    scene = scene_from_dict(data, source)
    return replace(scene, source_text=text)


def load_scene(path: str | Path | None = None) -> Scene:
    """Load a scene file; ``None`` loads the default scene embedded in the package."""
    if path is None:
        return default_scene()
    p = Path(path)
    if not p.exists():
        raise SceneError([f"{p}: no such scene file"], str(p))
    return loads_scene(p.read_text(encoding="utf-8"), source=str(p))


DEFAULT_SCENE = "default.toml"


def packaged_scenes() -> list[str]:
    return sorted(
        r.name for r in resources.files("taichi_shock.scenes").iterdir() if r.name.endswith(".toml")
    )


def default_scene() -> Scene:
    """The small scene embedded in the package, run by ``taichi-shock run`` with no argument."""
    text = resources.files("taichi_shock.scenes").joinpath(DEFAULT_SCENE).read_text("utf-8")
    return loads_scene(text, source=f"<package>/{DEFAULT_SCENE}")


def schema_markdown() -> str:
    """The key-by-key reference written to docs/scenes.md."""
    lines = [
        "# Scene files",
        "",
        "A scene is a TOML file in SI units. Every key is optional; absent keys take the "
        "defaults below (the paper's Tables I and II, case 1). The file is validated once, "
        "completely, when it is loaded: `taichi-shock validate SCENE` prints one line per "
        "problem, each naming its key, and exits 2. The engine converts to non-dimensional "
        "units (d, a0, d/a0, m_p; see `docs/model.md`) once, on load.",
        "",
        "`scene.name` names the run's folder (`runs/<name>`, a sweep's `OUT/<name>`): it "
        f"must be a plain file name of 1 to 100 characters among {NAME_CHARACTERS}, not "
        "`.` or `..` (no `/`, no spaces), and the scenes of one sweep need distinct names.",
        "",
        "Combination checks, run after every key is valid:",
        "",
        f"- `gas.phi0` at most {MAX_INFLOW_PHI0} (the inflow inserter's limit);",
        "- a multiphase shock must exist for the gas keys (Ms > 1, ue/u0 in (0, 1), phie < 1);",
        "- `numerics.dt_s` at most 0.2 x the Hertz contact time at the fastest expected impact "
        "(`numerics.impact_speed_m_s`, default u0 - u1);",
        "- `domain.width_d` at least three neighbour cells (3 x (1 + `numerics.neighbor_skin_d`));",
        "- `inflow.batch_width_d` at most `domain.upstream_d`;",
        "- `numerics.warmup_flow_throughs` below `numerics.flow_throughs` unless `steps` is set;",
        "- with `gas.model = \"coupled\"`: `domain.upstream_d` and `domain.downstream_d` whole "
        "multiples of `gas.coupling_slab_d`, and `gas.mach` at least 1.",
        "",
        "While it runs, a health check (`taichi_shock/engine/health.py`, every 16 steps "
        "and before every sample, snapshot and checkpoint) stops the run with exit 1 when a "
        "position or velocity is not finite or a contact overlap exceeds "
        "`numerics.max_overlap_d`: the message names the step, a particle id and the likely "
        "cause (dt against the Hertz contact time at the impact speed met); `summary.json` "
        "records `\"status\": \"failed\"` and the `\"reason\"`, the run file holds nothing "
        "from the bad state and the last good checkpoint is kept.",
        "",
        "Generated from `taichi_shock/running/scene.py` by `taichi-shock scene-doc`; a test "
        "keeps the two in step.",
        "",
    ]
    for table, keys in SCHEMA.items():
        lines += [f"## [{table}]", "", "| key | type | unit | default | allowed | meaning |",
                  "|---|---|---|---|---|---|"]
        for k in keys:
            default = "(none)" if k.default is None else _toml_value(k.default)
            lines.append(
                f"| `{k.name}` | {_type_name(k.type)} | {k.unit} | `{default}` | "
                f"{k.range_text()} | {k.doc} |"
            )
        lines.append("")
    return "\n".join(lines)
