"""taichi_shock: soft-sphere DEM of a planar shock through a granular bed, in Taichi.

Implements Stewart, Balachandar & McGrath, "Soft-sphere simulations of a planar shock
interaction with a granular bed", Phys. Rev. Fluids 3, 034308 (2018).

The public API, in the order of a run::

    import taichi_shock as ts
    scene = ts.load_scene("scenes/case1_reduced_e0.7.toml")   # validated Scene
    summary = ts.run_scene(scene, "runs/c1")                  # run, outputs, analysis
    run = ts.read_run("runs/c1/run.h5")                       # NumPy, no Taichi

or step by step with ``sim = ts.Simulation(scene); sim.run(1000); sim.snapshot()``.
Importing the package neither imports nor initialises Taichi; building a
:class:`Simulation` (or :func:`taichi_shock.engine.backend.init_taichi`) does.
"""

from taichi_shock.physics.shock import MultiphaseShock
from taichi_shock.running.scene import Scene, SceneError, default_scene, load_scene, loads_scene

__version__ = "0.1.0"

_LAZY = {
    "Simulation": "taichi_shock.running.simulation",
    "run_scene": "taichi_shock.running.runner",
    "read_run": "taichi_shock.io.run_reader",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'taichi_shock' has no attribute {name!r}")


__all__ = ["Scene", "SceneError", "MultiphaseShock", "Simulation", "default_scene",
           "load_scene", "loads_scene", "read_run", "run_scene", "__version__"]
