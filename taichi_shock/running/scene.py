"""Scene files: TOML in SI units -> validated, frozen dataclasses.

One schema (``SCHEMA``) drives loading, validation and the key-by-key reference in
``docs/scenes.md`` (``taichi-shock scene-doc`` regenerates it). A scene is validated once,
completely: every problem is collected and reported together, each naming its key, and
:class:`SceneError` carries the list. Nothing downstream reads TOML.
"""

from __future__ import annotations

import difflib
import math
import sys
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from taichi_shock.running.scene_schema import (  # noqa: F401 (re-exported)
    MAX_INFLOW_PHI0,
    NAME_CHARACTERS,
    SCHEMA,
    F,
    Key,
    SceneError,
    name_problem,
)


def _config(table: str):
    """A frozen dataclass for one table of the scene whose fields' defaults are the
    :data:`SCHEMA`'s: the schema is the one place a default is stated (the class lists the
    fields with their types; fields and keys must match one to one)."""

    def make(cls):
        keys = {k.name: k for k in SCHEMA[table]}
        fields_ = list(cls.__annotations__)
        if set(fields_) != set(keys):
            raise TypeError(f"{cls.__name__} fields {sorted(fields_)} do not match the "
                            f"[{table}] keys {sorted(keys)}")
        for name in fields_:
            setattr(cls, name, keys[name].default)
        return dataclass(frozen=True)(cls)

    return make


@_config("scene")
class SceneMeta:
    name: str
    description: str


@_config("domain")
class DomainConfig:
    upstream_d: float
    downstream_d: float
    width_d: float

    @property
    def length_d(self) -> float:
        return self.upstream_d + self.downstream_d

    @property
    def x_in(self) -> float:
        return -self.upstream_d

    @property
    def x_out(self) -> float:
        return self.downstream_d


@_config("particles")
class ParticleConfig:
    diameter_m: float
    youngs_modulus_pa: float
    poisson_ratio: float
    density_kg_m3: float
    restitution: float


@_config("gas")
class GasConfig:
    kinematic_viscosity_m2_s: float
    density_ratio: float
    sound_speed_m_s: float
    gamma: float
    delta: float
    mach: float
    phi0: float
    model: str
    coupling_interval_flow_throughs: float
    coupling_interval_steps: int | None
    coupling_settle_fraction: float
    coupling_sample_steps: int
    coupling_relaxation: float
    coupling_tolerance: float
    coupling_slab_d: float
    coupling_steady_tolerance: float
    coupling_contact_stress: bool
    coupling_anchor_fraction: float

    @property
    def coupled(self) -> bool:
        return self.model == "coupled"


@_config("forces")
class ForcesConfig:
    quasi_steady: bool
    pressure_gradient: bool
    inviscid_unsteady: bool
    kernel_sound_speed_ratio: float

    @property
    def any(self) -> bool:
        return self.quasi_steady or self.pressure_gradient or self.inviscid_unsteady


@_config("numerics")
class NumericsConfig:
    dt_s: float | None
    dt_contact_fraction: float
    impact_speed_m_s: float | None
    steps: int | None
    flow_throughs: float
    warmup_flow_throughs: float
    arch: str
    precision: str
    seed: int
    neighbor_skin_d: float
    capacity_factor: float
    max_overlap_d: float


@_config("voronoi")
class VoronoiConfig:
    interval: int
    backend: str
    refresh: str
    tolerance_d: float
    slab_d: float
    reach_d: float
    full_every: int


@_config("inflow")
class InflowConfig:
    batch_width_d: float
    mc_sweeps: int


@_config("output")
class OutputConfig:
    dir: str | None
    snapshot_interval: int
    stats_interval: int
    checkpoint_interval: int
    vtk: bool
    images: bool
    force_components: bool
    progress: bool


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
        "Generated from `taichi_shock/running/scene_schema.py` by `taichi-shock scene-doc`; a test "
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
