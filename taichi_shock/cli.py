"""The ``taichi-shock`` command line: thin over the Python API.

Each command lives beside the code it drives and exposes ``register(subparsers)``, which
adds its parser and sets ``func(args) -> int``. This module only lists them. Exit codes:
0 success, 2 invalid input (scene, arguments), 1 a failure while running.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

# Taichi prints a banner on stdout when imported; keep stdout machine-readable (--json).
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

# (command, module that registers it)
COMMANDS: list[tuple[str, str]] = [
    ("validate", "taichi_shock.cli"),
    ("shock", "taichi_shock.cli"),
    ("scene-doc", "taichi_shock.cli"),
    ("run", "taichi_shock.running.runner"),
    ("collide", "taichi_shock.benchmarks.collide"),
    ("bench", "taichi_shock.benchmarks.bench"),
    ("particle", "taichi_shock.physics.forces.single_particle"),
    ("threegamma", "taichi_shock.analysis.three_gamma"),
    ("analyze", "taichi_shock.analysis.run_analysis"),
    ("render", "taichi_shock.io.images"),
    ("sweep", "taichi_shock.running.sweep"),
    ("status", "taichi_shock.running.sweep"),
]


class ArgumentParser(argparse.ArgumentParser):
    """argparse that exits 2 with a one-line message (its default too), never 1."""

    def error(self, message: str):  # noqa: D401
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="taichi-shock",
        description="Soft-sphere DEM of a planar shock through a granular bed "
        "(Stewart, Balachandar & McGrath 2018).",
    )
    from taichi_shock import __version__

    parser.add_argument("--version", action="version", version=f"taichi-shock {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ArgumentParser)
    done = set()
    for name, module in COMMANDS:
        if module in done:
            continue
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:  # a command whose module is not there yet
            p = sub.add_parser(name, help=f"(unavailable: {exc})")
            p.set_defaults(func=_unavailable(name, str(exc)))
            continue
        if module == "taichi_shock.cli":
            _register_own(sub)
        elif hasattr(mod, "register"):
            mod.register(sub)
        else:
            p = sub.add_parser(name, help="(unavailable: not implemented yet)")
            p.set_defaults(func=_unavailable(name, f"{module} has no register()"))
        done.add(module)
    return parser


def _unavailable(name: str, why: str):
    def run(args) -> int:
        print(f"taichi-shock {name}: not available in this build: {why}", file=sys.stderr)
        return 1

    return run


def _register_own(sub) -> None:
    p = sub.add_parser("validate", help="check a scene file; exit 0 if valid, 2 if not")
    p.add_argument("scene", help="scene TOML file")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("shock", help="post-shock state from the multiphase shock relations")
    p.add_argument("--phi0", type=float, required=True, help="pre-shock volume fraction")
    p.add_argument("--delta", type=float, required=True, help="c / c_p")
    p.add_argument("--rho-ratio", type=float, default=100.0, help="rho_p / rho0 (100)")
    p.add_argument("--gamma", type=float, default=1.4, help="gas gamma (1.4)")
    p.add_argument("--mach", type=float, default=1.0, help="pure-gas Mach number M_g0 (1)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_shock)

    p = sub.add_parser("scene-doc", help="print the scene key reference (docs/scenes.md)")
    p.set_defaults(func=cmd_scene_doc)


def cmd_validate(args) -> int:
    from taichi_shock.running.scene import SceneError, load_scene

    try:
        scene = load_scene(args.scene)
    except SceneError as exc:
        for line in exc.problems:
            print(f"{exc.source}: {line}", file=sys.stderr)
        return 2
    print(f"{args.scene}: valid scene '{scene.name}'")
    return 0


def cmd_shock(args) -> int:
    from taichi_shock.physics.shock import MultiphaseShock, ShockError

    try:
        s = MultiphaseShock.solve(args.phi0, args.delta, args.rho_ratio, args.gamma, args.mach)
    except ShockError as exc:
        print(f"taichi-shock shock: {exc}", file=sys.stderr)
        return 2
    d = s.to_dict()
    if args.json:
        print(json.dumps(d))
        return 0
    rows = [
        ("Ms", "mixture shock Mach number", s.Ms, ".4f"),
        ("gamma_mix", "mixture gamma", s.gamma_mix, ".5f"),
        ("eta0", "mass loading", s.eta0, ".4f"),
        ("ue_u0", "ue / u0", s.ue_u0, ".4f"),
        ("phie", "post-shock volume fraction", s.phie, ".4f"),
        ("rhoe_rho0", "rho_e / rho0", s.rhoe_rho0, ".4f"),
        ("pe_p0", "p_e / p0", s.pe_p0, ".4f"),
        ("rho_p_rhoe", "rho_p / rho_e", s.rho_p_rhoe, ".3f"),
    ]
    print(f"multiphase shock: phi0 = {s.phi0:g}, delta = {s.delta:g}, rho_p/rho0 = "
          f"{s.rho_ratio:g}, gamma = {s.gamma:g}, M_g0 = {s.mach:g}")
    for key, label, value, fmt in rows:
        print(f"  {key:<11} {value:{fmt}}   {label}")
    return 0


def cmd_scene_doc(args) -> int:
    from taichi_shock.running.scene import schema_markdown

    print(schema_markdown())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from taichi_shock.engine.backend import BackendError

    try:
        return int(args.func(args) or 0)
    except BackendError as exc:  # e.g. TAICHI_SHOCK_THREADS=0: one line, not a traceback
        print(f"taichi-shock {args.command}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or unwritable disk, in any command: one line, exit 1
        from taichi_shock.running.runner import quiet_unraisable, storage_error

        if not storage_error(exc):
            raise
        quiet_unraisable()
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"taichi-shock {args.command}: cannot write: {where}{exc.strerror or exc}",
              file=sys.stderr)
        return 1


def console() -> None:
    """The ``taichi-shock`` command: :func:`main` with SIGTERM and SIGHUP turned into
    ``SystemExit(128 + signal)`` (files close, the status is the signal's), then ignored
    while the interpreter tears down, so a repeated SIGTERM cannot turn a decided status
    (a run stopped with its checkpoint) into a kill."""
    from taichi_shock.running.signals import exit_on_stop_signals

    with exit_on_stop_signals(then_ignore=True):
        status = main()
    sys.exit(status)


if __name__ == "__main__":  # pragma: no cover
    console()
