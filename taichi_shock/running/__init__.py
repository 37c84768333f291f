"""Running a scene: scene file and validation, Simulation and its step, the runner, sweeps."""
