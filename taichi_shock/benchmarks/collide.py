"""``taichi-shock collide``: two Table-I particles in a head-on collision.

Two aluminium spheres (d = 100 um, Y = 70 GPa, nu = 0.35, rho = 2700 kg/m^3) approach along
x at relative speed V, starting a small gap apart; the engine (DEMEngine, same kernels as
every run) integrates until they separate. Reported:

- ``e_eff``: -(relative normal velocity after) / (before), after the contact has ended;
- ``contact_time_s``: number of steps ending with an overlap, times dt (resolution dt);
- ``max_overlap_d``: the largest overlap seen at the end of a step, in diameters.

``tools/liggghts_collide.py`` runs the same collision (same positions, velocities, dt) in
LIGGGHTS with the same definitions.
"""

import argparse
import json
import sys

import numpy as np

from taichi_shock.benchmarks.bench import TIME_UNIT_S, VELOCITY_UNIT, table1_contact

DEFAULT_DT_S = 5e-10
"""Time step of the collision test: about t_c / 380 at 10 m/s, t_c / 600 at 1 m/s (KE error at
e = 1 below 1e-6)."""


def initial_pair(speed_m_s: float, dt_s: float, x_center_d: float = 0.0):
    """Positions (d) and velocities (m/s) of the pair: contact begins after about 2.5 steps."""
    gap = 2.5 * speed_m_s * dt_s / TIME_UNIT_S / VELOCITY_UNIT  # in d
    half = 0.5 + 0.5 * gap
    x = np.array([[x_center_d - half, 0.0, 0.0], [x_center_d + half, 0.0, 0.0]])
    v = np.array([[0.5 * speed_m_s, 0.0, 0.0], [-0.5 * speed_m_s, 0.0, 0.0]])
    return x, v


class Collider:
    """One engine for repeated head-on collisions (same kernels, any e and speed)."""

    def __init__(self, arch: str = "auto", precision: str = "f64", x_center_d: float = 0.0,
                 dt_s: float = DEFAULT_DT_S):
        from taichi_shock.engine.backend import init_taichi

        self.arch = init_taichi(arch, precision)
        import taichi as ti

        from taichi_shock.engine.dem import DEMEngine
        from taichi_shock.engine.geometry import Box
        from taichi_shock.engine.state import ParticleState

        self.precision = precision
        self.x_center_d = float(x_center_d)
        self.dt_s = float(dt_s)
        self.state = ParticleState(2, dtype=ti.f64 if precision == "f64" else ti.f32)
        box = Box((x_center_d - 4.0, -2.0, -2.0), (x_center_d + 4.0, 2.0, 2.0),
                  (False, False, False))
        self.engine = DEMEngine(self.state, table1_contact(1.0), box,
                                dt=self.dt_s / TIME_UNIT_S, skin=0.1)
        # (max overlap, steps ending in contact, contact started, contact ended)
        self.track = ti.field(ti.f64, 4)
        state = self.state
        track = self.track

        @ti.kernel
        def record():
            d = state.position[1] - state.position[0]
            overlap = 1.0 - ti.cast(d.norm(), ti.f64)
            if overlap > 0.0:
                track[0] = ti.max(track[0], overlap)
                track[1] += 1.0
                track[2] = 1.0
            elif track[2] > 0.0:
                track[3] = 1.0

        self._record = record

    def run(self, restitution: float, speed_m_s: float, max_steps: int = 1_000_000) -> dict:
        x0, v0 = initial_pair(speed_m_s, self.dt_s, self.x_center_d)
        state, engine = self.state, self.engine
        state.load_numpy({"position": x0, "velocity": v0 / VELOCITY_UNIT})
        engine.set_contact(table1_contact(restitution))
        engine.invalidate()
        engine.compute_forces()
        self.track.fill(0.0)
        steps = 0
        while True:
            for _ in range(64):
                engine.step()
                self._record()
            steps += 64
            t = self.track.to_numpy()
            if t[2] > 0.0 and t[3] > 0.0:
                break
            if steps >= max_steps:
                raise RuntimeError(f"no separation within {max_steps} steps")
        max_overlap, in_contact = float(t[0]), int(round(float(t[1])))
        v = state.velocity.to_numpy()[:2].astype(np.float64) * VELOCITY_UNIT
        ke0 = 0.5 * float((v0**2).sum())
        ke1 = 0.5 * float((v**2).sum())
        return {
            "arch": self.arch,
            "precision": self.precision,
            "restitution": restitution,
            "speed_m_s": speed_m_s,
            "dt_s": self.dt_s,
            "x_center_d": self.x_center_d,
            "e_eff": -(v[0, 0] - v[1, 0]) / (v0[0, 0] - v0[1, 0]),
            "contact_time_s": in_contact * self.dt_s,
            "contact_steps": in_contact,
            "max_overlap_d": max_overlap,
            "kinetic_energy_ratio": ke1 / ke0,
            "hertz_contact_time_s": hertz_time(speed_m_s),
        }


def collide(restitution: float, speed_m_s: float, dt_s: float = DEFAULT_DT_S,
            arch: str = "auto", precision: str = "f64", x_center_d: float = 0.0) -> dict:
    """Run one head-on collision; returns e_eff, contact_time_s, max_overlap_d and more."""
    return Collider(arch, precision, x_center_d, dt_s).run(restitution, speed_m_s)


def hertz_time(speed_m_s: float) -> float:
    from taichi_shock.benchmarks.bench import DENSITY, DIAMETER_M, POISSON, YOUNGS_PA
    from taichi_shock.physics.contact import hertz_contact_time_s

    return hertz_contact_time_s(DIAMETER_M, YOUNGS_PA, POISSON, DENSITY, speed_m_s)


def register(subparsers) -> None:
    p = subparsers.add_parser("collide", help="head-on collision of two Table-I particles")
    p.add_argument("--e", type=float, required=True, help="target restitution e in (0, 1]")
    p.add_argument("--speed", type=float, required=True, help="relative speed V (m/s)")
    p.add_argument("--dt", type=float, default=DEFAULT_DT_S, help="time step in s (5e-10)")
    p.add_argument("--x", type=float, default=0.0, help="x of the contact point in d (0)")
    p.add_argument("--arch", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--precision", default="f64", choices=("f64", "f32"))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_collide)


def cmd_collide(args: argparse.Namespace) -> int:
    bad = []
    if not 0.0 < args.e <= 1.0:
        bad.append(f"--e must be in (0, 1] (the target restitution), got {args.e:g}")
    if not args.speed > 0.0:
        bad.append(f"--speed must be > 0 (m/s), got {args.speed:g}")
    if not args.dt > 0.0:
        bad.append(f"--dt must be > 0 (s), got {args.dt:g}")
    if bad:
        for message in bad:
            print(f"taichi-shock collide: {message}", file=sys.stderr)
        return 2
    try:
        r = collide(args.e, args.speed, args.dt, args.arch, args.precision, args.x)
    except RuntimeError as exc:
        print(f"taichi-shock collide: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"collide: e = {r['restitution']:g}, V = {r['speed_m_s']:g} m/s, "
          f"dt = {r['dt_s']:g} s, arch {r['arch']} {r['precision']}")
    print(f"  e_eff            {r['e_eff']:.6f}")
    print(f"  contact_time_s   {r['contact_time_s']:.4e}   "
          f"(Hertz elastic {r['hertz_contact_time_s']:.4e})")
    print(f"  max_overlap_d    {r['max_overlap_d']:.4e}")
    return 0
