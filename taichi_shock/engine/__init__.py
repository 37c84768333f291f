"""The DEM engine: particle state, neighbour search, contact forces, integration, schedule."""
