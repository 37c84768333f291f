"""Scene files embedded in the package (``taichi-shock run`` with no argument runs default.toml)."""
