"""One isolated particle crossing the shock: the force history and impulses of the gas model.

``taichi-shock particle [--case 1|2|3] [--frozen] [--json] [--out DIR] [--duration T]``

The particle lives in a :class:`~taichi_shock.engine.state.ParticleState` of capacity 1
and is pushed by the engine's own :class:`~taichi_shock.physics.forces.GasForces` kernels,
stepped in the engine's order (docs/architecture.md): half kick + drift, force = 0 (no
contacts), ``GasForces.apply()``, half kick.
It starts at x = -1 (its front one radius before the shock, so the shock reaches it at
t = 0.5 / u0) with v = u0; with ``frozen`` it is held at v = u0 (x = x0 + u0 t) and the forces
are recorded, not applied. ``phi_v = 0`` means isolated here (``unset_phi_v = "isolated"``).

Gas states are those of the paper's cases (Table III; rho_p/rho0 = 100, gamma = 1.4,
M_g0 = 1, d = 100 um, nu_g = 0.05 cm^2/s): 1: phi0 = 0.1, delta = 1; 2: phi0 = 0.05,
delta = 1; 3: phi0 = 0.1, delta = 0.

The time step defaults to :data:`DEFAULT_DT` = 0.002 d/a0 (500 steps per shock crossing), not
the contact-limited engine step: the pressure-gradient impulse, a point-value sum, converges as
(u0 dt)^2 (2e-6 relative at this dt, 1e-3 at the engine's dt of case 1); the inviscid-unsteady
impulse is exact at any dt. The default duration, :data:`DEFAULT_DURATION` = 20 d/a0, lets the
inviscid forces die out (the kernel decays as exp(-2 t): below 1e-15 of its peak).
"""

import argparse
import contextlib
import json
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import taichi as ti

CASES: dict[int, dict[str, float]] = {
    1: {"phi0": 0.10, "delta": 1.0},
    2: {"phi0": 0.05, "delta": 1.0},
    3: {"phi0": 0.10, "delta": 0.0},
}
DEFAULT_DT = 0.002
"""Time step of the single-particle problem, d/a0."""
DEFAULT_DURATION = 20.0
"""Integration time, d/a0, from the start (the shock reaches the particle at t = 0.5)."""
START_X = -1.0
"""Initial centre position: the particle's front is one radius upstream of the shock."""

RELAX_REFERENCE_TIME = 2.0
"""Time (d/a0) after which the slip is measured for the relaxation distance: the inviscid
forces have decayed by then (their kernel as exp(-2 t))."""

HISTORY_COLUMNS = ("t", "x", "vx", "psi", "f_total", "f_qs", "f_pg", "f_iu")
"""Columns of the force history (x components, engine units: force = acceleration)."""


def case_scene(case: int):
    """The default scene with the gas of the paper's case ``case`` (1, 2 or 3)."""
    from taichi_shock.running.scene import default_scene

    if case not in CASES:
        raise ValueError(f"case must be one of {sorted(CASES)}, got {case!r}")
    c = CASES[case]
    return default_scene().with_overrides(
        {"gas.phi0": c["phi0"], "gas.delta": c["delta"], "scene.name": f"particle-case{case}"})


def case_parameters(case: int, dt: float = DEFAULT_DT):
    """NondimParameters of case ``case`` with the single-particle time step ``dt``."""
    from taichi_shock.physics.units import nondimensionalize

    return replace(nondimensionalize(case_scene(case)), dt=float(dt))


@dataclass
class ForceHistory:
    """The recorded history (arrays of length steps + 1) and the problem it came from."""

    data: dict[str, np.ndarray]
    params: object
    frozen: bool
    meta: dict = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]

    def impulse(self, component: str) -> float:
        """Int f dt over the history (trapezoid over the steps: for the total force this is
        exactly the velocity change velocity Verlet gave the particle)."""
        f, t = self.data[component], self.data["t"]
        return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(t)))

    def impulses(self) -> dict[str, float]:
        """Non-dimensional impulses, units m_p a0."""
        return {"impulse_pg": self.impulse("f_pg"), "impulse_iu": self.impulse("f_iu"),
                "impulse_qs": self.impulse("f_qs"), "impulse_total": self.impulse("f_total")}

    def closed_forms(self) -> dict[str, float]:
        """Impulses of a particle frozen at v = u0 (docs/model.md)."""
        from taichi_shock.physics.forces.gas import GasConstants
        from taichi_shock.physics.forces.inviscid_unsteady import inviscid_unsteady_impulse
        from taichi_shock.physics.forces.pressure_gradient import pressure_gradient_impulse

        g = GasConstants.from_params(self.params)
        return {"frozen_closed_form_pg": pressure_gradient_impulse(g),
                "frozen_closed_form_iu": inviscid_unsteady_impulse(g)}

    def relaxation_distance(self, fraction: float, t_ref: float = RELAX_REFERENCE_TIME) -> float:
        """x (d behind the shock) where the slip v - u1 first falls below ``fraction`` of its
        value at ``t_ref`` (after the inviscid phase); NaN when it stays above inside the
        history."""
        t, x, v = self.data["t"], self.data["x"], self.data["vx"]
        u1 = float(self.params.gas.u1)
        k = int(np.searchsorted(t, t_ref))
        if k >= len(t) or v[k] == u1:
            return math.nan
        below = np.nonzero((t > t_ref) & ((v - u1) / (v[k] - u1) < fraction))[0]
        return float(x[below[0]]) if len(below) else math.nan

    def write_csv(self, path: Path) -> None:
        cols = np.column_stack([self.data[c] for c in HISTORY_COLUMNS])
        np.savetxt(path, cols, delimiter=",", header=",".join(HISTORY_COLUMNS), comments="",
                   fmt="%.12e")


@ti.data_oriented
class SingleParticle:
    """One particle, the engine's gas-force kernels, the engine's step order."""

    def __init__(self, params, config=None, *, frozen: bool = False,
                 unset_phi_v: str = "isolated", x0: float = START_X,
                 v0: float | None = None, phi_v: float = 0.0):
        from taichi_shock.engine.state import ParticleState
        from taichi_shock.physics.forces import GasForces

        self.params = params
        self.frozen = bool(frozen)
        self.dt = float(params.dt)
        self.u0 = float(params.gas.u0)
        v0 = self.u0 if v0 is None else float(v0)
        self.state = ParticleState(1, ti.f64, force_components=True)
        self.state.add(np.array([[x0, 0.0, 0.0]]), np.array([[v0, 0.0, 0.0]]))
        if phi_v:
            self.state.phi_v.fill(phi_v)
        self.gas = GasForces(self.state, params, config, unset_phi_v=unset_phi_v)
        self.gas.prime()

    def run(self, duration: float = DEFAULT_DURATION) -> ForceHistory:
        if not (duration > 0.0 and math.isfinite(duration)):
            raise ValueError(f"duration must be > 0, got {duration!r}")
        steps = int(math.ceil(duration / self.dt - 1e-9))
        buf = ti.ndarray(ti.f64, shape=(steps + 1, len(HISTORY_COLUMNS)))
        s, dt = self.state, self.dt
        # Step 0: forces of the initial state (as Simulation.initialise does).
        self._clear_force(s)
        self.gas.apply()
        self._record(s, buf, 0, 0.0)
        for k in range(1, steps + 1):
            if self.frozen:
                self._drift_frozen(s, dt, self.u0)
                self.gas.apply()
            else:
                self._first_half(s, dt)
                self.gas.apply()
                self._second_half(s, dt)
            self._record(s, buf, k, k * dt)
        a = buf.to_numpy()
        data = {c: a[:, j].copy() for j, c in enumerate(HISTORY_COLUMNS)}
        return ForceHistory(data, self.params, self.frozen,
                            {"dt": dt, "duration": steps * dt, "steps": steps})

    @ti.kernel
    def _clear_force(self, s: ti.template()):
        s.force[0] = ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def _first_half(self, s: ti.template(), dt: ti.f64):
        s.velocity[0] += 0.5 * dt * s.force[0]
        s.position[0] += dt * s.velocity[0]
        s.force[0] = ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def _second_half(self, s: ti.template(), dt: ti.f64):
        s.velocity[0] += 0.5 * dt * s.force[0]

    @ti.kernel
    def _drift_frozen(self, s: ti.template(), dt: ti.f64, u0: ti.f64):
        s.velocity[0] = ti.Vector([u0, 0.0, 0.0])
        s.position[0] += dt * s.velocity[0]
        s.force[0] = ti.Vector([0.0, 0.0, 0.0])

    @ti.kernel
    def _record(self, s: ti.template(), buf: ti.types.ndarray(), k: ti.i32, t: ti.f64):
        x = s.position[0][0]
        buf[k, 0] = t
        buf[k, 1] = x
        buf[k, 2] = s.velocity[0][0]
        buf[k, 3] = ti.min(ti.max(x + 0.5, 0.0), 1.0)
        buf[k, 4] = s.force[0][0]
        buf[k, 5] = s.f_qs[0][0]
        buf[k, 6] = s.f_pg[0][0]
        buf[k, 7] = s.f_iu[0][0]


def simulate(case: int = 1, *, frozen: bool = False, duration: float = DEFAULT_DURATION,
             dt: float = DEFAULT_DT, unset_phi_v: str = "isolated",
             config=None) -> ForceHistory:
    """Run the single-particle problem of ``case`` (Taichi must be initialised)."""
    hist = SingleParticle(case_parameters(case, dt), config, frozen=frozen,
                          unset_phi_v=unset_phi_v).run(duration)
    hist.meta["case"] = case
    return hist


def drag_coefficient(hist: ForceHistory) -> np.ndarray:
    """C_D = F / (1/2 rho1 (u0 - u1)^2 pi R^2) of the total force, with the post-shock gas speed
    relative to a particle at rest in the lab frame (the paper's Fig. 3 normalisation):
    C_D = (4/3) rho_p |f| / (rho1 (u0 - u1)^2)."""
    g, rho_p = hist.params.gas, hist.params.rho_p
    return 4.0 / 3.0 * rho_p * np.abs(hist["f_total"]) / (g.rho1 * (g.u0 - g.u1) ** 2)


def plot_force_history(hist: ForceHistory, path: Path) -> None:
    """Two panels like the paper's Fig. 3: force components, and C_D of the total, vs time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_arrive = -(START_X + 0.5) / hist.params.gas.u0
    tt = hist["t"] - t_arrive
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 7.2), sharex=True)
    for key, label, style in (("f_total", "total", "k-"), ("f_pg", "pressure gradient", "C0--"),
                              ("f_iu", "inviscid unsteady", "C1-."),
                              ("f_qs", "quasi-steady", "C2:")):
        ax1.plot(tt, hist[key], style, lw=1.4, label=label)
    over = (hist["psi"] > 0.0) & (hist["psi"] < 1.0)
    if over.any():
        ax1.axvspan(tt[over][0], tt[over][-1], color="0.9", zorder=0, label="shock over particle")
    ax1.set_ylabel(r"$f_x$  [$m_p a_0^2 / d$]")
    case = hist.meta.get("case", "?")
    ax1.set_title(f"Shock over an isolated particle, case {case}"
                  + (" (frozen at $v = u_0$)" if hist.frozen else " (free)"))
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(tt, drag_coefficient(hist), "k-", lw=1.4)
    ax2.set_ylim(bottom=0.0)
    ax2.set_xlabel(r"$t\,a_0/d$ after the shock reaches the particle's front")
    ax2.set_ylabel(r"$C_D = F / (\frac{1}{2}\rho_1 (u_0-u_1)^2 \pi R^2)$")
    ax2.grid(alpha=0.3)
    ax2.set_xlim(-0.25, min(float(tt[-1]), 10.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI
def register(subparsers) -> None:
    p = subparsers.add_parser(
        "particle", help="one isolated particle crossing the shock: force history, impulses",
        description="One isolated particle (phi_v = 0) crosses the shock with the gas states of "
        "the paper's case; writes the force history (CSV), a figure like the paper's Fig. 3 "
        "and the impulses (JSON) to DIR.")
    p.add_argument("--case", type=int, choices=sorted(CASES), default=1,
                   help="1: phi0 = 0.1, delta = 1; 2: phi0 = 0.05, delta = 1; "
                   "3: phi0 = 0.1, delta = 0 (default 1)")
    p.add_argument("--frozen", action="store_true", help="hold the particle at v = u0")
    p.add_argument("--json", action="store_true",
                   help="print the impulses (units m_p a0) as one JSON object")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder (default runs/particle-case<N>[-frozen])")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION, metavar="T",
                   help=f"integration time in d/a0 (default {DEFAULT_DURATION:g})")
    p.add_argument("--dt", type=float, default=DEFAULT_DT,
                   help=f"time step in d/a0 (default {DEFAULT_DT:g})")
    p.add_argument("--volume-fraction", choices=("isolated", "continuity", "phi0"),
                   default="isolated", help="phi in the Wen-Yu factor: 0 (isolated, default), "
                   "phi0 u0 / max(v, u1) from continuity, or phi0")
    p.add_argument("--arch", choices=("auto", "cpu", "cuda"), default="auto",
                   help="Taichi backend (default auto)")
    p.set_defaults(func=cmd_particle)


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def cmd_particle(args: argparse.Namespace) -> int:
    from taichi_shock.engine.backend import init_taichi

    for name in ("duration", "dt"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0.0):
            print(f"taichi-shock particle: --{name} must be > 0, got {v!r}", file=sys.stderr)
            return 2
    if args.dt > args.duration:
        print("taichi-shock particle: --dt must not exceed --duration", file=sys.stderr)
        return 2
    if args.duration / args.dt > 5e7:
        print("taichi-shock particle: --duration / --dt exceeds 5e7 steps", file=sys.stderr)
        return 2
    try:
        with contextlib.redirect_stdout(sys.stderr):  # ti.init's "Starting on arch" line
            arch = init_taichi(args.arch, "f64")
    except RuntimeError as exc:
        print(f"taichi-shock particle: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(
        "runs", f"particle-case{args.case}" + ("-frozen" if args.frozen else ""))
    hist = simulate(args.case, frozen=args.frozen, duration=args.duration, dt=args.dt,
                    unset_phi_v=args.volume_fraction)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, fig_path, json_path = (out / "force_history.csv", out / "force_history.png",
                                     out / "impulses.json")
    hist.write_csv(csv_path)
    plot_force_history(hist, fig_path)
    g = hist.params.gas
    result = {
        "case": args.case, "frozen": bool(args.frozen), "arch": arch,
        "volume_fraction": args.volume_fraction,
        "duration": hist.meta["duration"], "dt": hist.meta["dt"], "steps": hist.meta["steps"],
        **hist.impulses(), **hist.closed_forms(),
        "final_velocity": float(hist["vx"][-1]), "u0": g.u0, "u1": g.u1,
        "relaxation_distance_d": None if args.frozen else {
            f"{f:g}": _finite_or_none(hist.relaxation_distance(f)) for f in (0.05, 0.01)},
        "files": [str(csv_path), str(fig_path), str(json_path)],
    }
    json_path.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"single particle, case {args.case}" + (" (frozen at v = u0)" if args.frozen else "")
          + f": {hist.meta['steps']} steps of {hist.meta['dt']:g} d/a0 on {arch}")
    for k in ("impulse_pg", "impulse_iu", "impulse_qs", "impulse_total"):
        print(f"  {k:<14} {result[k]: .6e}  m_p a0")
    if args.frozen:
        print(f"  closed forms   pg {result['frozen_closed_form_pg']: .6e}, "
              f"iu {result['frozen_closed_form_iu']: .6e}")
    print(f"  final velocity {result['final_velocity']:.6f} a0 (u0 = {g.u0:g}, u1 = {g.u1:.5f})")
    if not args.frozen:
        rd = result["relaxation_distance_d"]
        print("  slip v - u1 down to 5 % / 1 % of its value at t = 2 at x = "
              + " / ".join("not reached" if rd[k] is None else f"{rd[k]:.1f}"
                           for k in ("0.05", "0.01")) + " d behind the shock")
    print(f"  wrote {csv_path}, {fig_path}, {json_path}")
    return 0
