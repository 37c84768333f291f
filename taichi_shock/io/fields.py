"""The x-z field of Voronoi volume fraction: per-particle phi_v averaged over y in x-z bins.

This is the quantity the paper's Figs 4-6 show ("Voronoi volume fraction projected onto the
x-z plane"). NumPy only; shared by the VTK image writer and the PNG renderer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from taichi_shock.engine.geometry import wrap_interval


@dataclass
class PhiField:
    """Mean phi_v of the particles whose centres fall in each x-z bin (all y).

    ``phi`` and ``count`` have shape (nz, nx); bins with no particle hold NaN in ``phi``.
    """

    phi: np.ndarray
    count: np.ndarray
    x_edges: np.ndarray
    z_edges: np.ndarray

    @property
    def dx(self) -> float:
        return float(self.x_edges[1] - self.x_edges[0])

    @property
    def dz(self) -> float:
        return float(self.z_edges[1] - self.z_edges[0])


def domain_dict(domain: Any) -> dict[str, float]:
    """x_in, x_out, width from a dict (``/domain`` attrs) or an object with those attributes
    (``NondimParameters``)."""
    if isinstance(domain, dict):
        get = domain.__getitem__
    else:
        def get(k: str) -> Any:
            return getattr(domain, k)
    out = {k: float(get(k)) for k in ("x_in", "x_out", "width")}
    try:
        out["shock_x"] = float(get("shock_x"))
    except (KeyError, AttributeError):
        out["shock_x"] = 0.0
    return out


def phi_xz_field(position: np.ndarray, phi_v: np.ndarray, domain: Any,
                 bin_d: float = 1.0) -> PhiField:
    """Bin ``phi_v`` over x in [x_in, x_out] and z in [-width/2, width/2] with square bins of
    about ``bin_d`` (adjusted so whole bins tile the domain), averaging over y. Particles
    outside [x_in, x_out] are left out; z is wrapped into the periodic box."""
    dom = domain_dict(domain)
    x0, x1, w = dom["x_in"], dom["x_out"], dom["width"]
    nx = max(1, int(round((x1 - x0) / bin_d)))
    nz = max(1, int(round(w / bin_d)))
    x_edges = np.linspace(x0, x1, nx + 1)
    z_edges = np.linspace(-w / 2, w / 2, nz + 1)
    pos = np.asarray(position, dtype=np.float64).reshape(-1, 3)
    phi = np.asarray(phi_v, dtype=np.float64).reshape(-1)
    inside = (pos[:, 0] >= x0) & (pos[:, 0] <= x1)
    x = pos[inside, 0]
    z = wrap_interval(pos[inside, 2], -w / 2, w / 2)
    ix = np.clip(((x - x0) / (x1 - x0) * nx).astype(np.int64), 0, nx - 1)
    iz = np.clip(((z + w / 2) / w * nz).astype(np.int64), 0, nz - 1)
    flat = iz * nx + ix
    count = np.bincount(flat, minlength=nx * nz).reshape(nz, nx)
    total = np.bincount(flat, weights=phi[inside], minlength=nx * nz).reshape(nz, nx)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return PhiField(mean, count, x_edges, z_edges)
