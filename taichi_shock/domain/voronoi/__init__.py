"""Voronoi volume fractions: backend interface, Voro++ on the host, Taichi backend, refresh."""
