"""The scene's keys: each one's type, default, unit, allowed range and meaning, stated once.

:data:`SCHEMA` drives loading and validation (:mod:`taichi_shock.running.scene`), the
dataclasses' defaults, and the key reference ``docs/scenes.md`` (``taichi-shock scene-doc``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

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
        _k("coupling_contact_stress", bool, True, "Coupled gas: the particles' momentum "
           "and energy fluxes include the contact stress and the contact energy flux of "
           "each slab (per-particle virial of the touching pairs); false: kinetic fluxes "
           "only."),
        _k("coupling_anchor_fraction", F, 0.5, "Coupled gas at M_g0 = 1: the fraction of its "
           "velocity jump the gas has made at x = 0, where each update shifts the wave (its "
           "position is otherwise free); 0.5 holds the half jump there. A small fraction "
           "(0.05) puts the whole wave downstream of x = 0, so that the upstream_d in front "
           "of it need not hold half of it.", "-", lo=0, lo_open=True, hi=1, hi_open=True),
        _k("coupling_steady_tolerance", F, 0.15, "Coupled gas: a window updates the gas only "
           "when the particles' mean mass flux is the same at every slab within this relative "
           "deviation (the flux invariants the gas is solved from hold only in a steady "
           "state); other windows are skipped and counted. A steady bed's windows sit at "
           "their sampling noise (5-10 % on 64-164 slabs of 8 d x 8 d), a forming bed's at "
           "0.4-0.8. 1 turns the gate off.", "-",
           lo=0, lo_open=True, hi=1),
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
