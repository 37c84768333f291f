"""taichi_shock: soft-sphere DEM of a planar shock through a granular bed, in Taichi.

Implements Stewart, Balachandar & McGrath, "Soft-sphere simulations of a planar shock
interaction with a granular bed", Phys. Rev. Fluids 3, 034308 (2018).

Importing the package does not initialise Taichi; :func:`taichi_shock.backend.init_taichi`
(called by the CLI and by :class:`~taichi_shock.simulation.Simulation`) does.
"""

from .scene import Scene, SceneError, default_scene, load_scene, loads_scene
from .shock import MultiphaseShock

__version__ = "0.1.0"

__all__ = ["Scene", "SceneError", "MultiphaseShock", "default_scene", "load_scene",
           "loads_scene", "__version__"]
