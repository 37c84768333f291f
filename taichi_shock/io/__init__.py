"""Run outputs: the HDF5 run file, VTK for ParaView, PNG slices, checkpoints.

Modules (none imports Taichi; ``docs/output.md`` describes every file):

* :mod:`~taichi_shock.io.hdf5`: :class:`HDF5Writer` (``RUN_DIR/run.h5``), :func:`read_run`
* :mod:`~taichi_shock.io.vtk`: ``.vtp`` particle snapshots and ``.vti`` x-z phi fields in
  ``.pvd`` series (PyVista)
* :mod:`~taichi_shock.io.images`: off-screen PNG pseudocolor slices; ``taichi-shock render``
* :mod:`~taichi_shock.io.checkpoint`: atomic, checksummed checkpoints
* :mod:`~taichi_shock.io.fields`: the x-z field of phi_v (mean over y, binned)

Names are imported lazily so that ``import taichi_shock.io`` stays cheap (PyVista and
matplotlib load only when used).
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

_EXPORTS = {
    "HDF5Writer": "hdf5", "read_run": "hdf5", "read_snapshot": "hdf5",
    "list_snapshots": "hdf5", "RunData": "hdf5", "RunFileError": "hdf5",
    "VTKWriter": "vtk", "PVDSeries": "vtk", "write_vtk_snapshot": "vtk", "write_vtp": "vtk",
    "write_vti": "vtk",
    "ImageWriter": "images", "render_snapshot": "images",
    "write_checkpoint": "checkpoint", "load_latest_checkpoint": "checkpoint",
    "read_checkpoint": "checkpoint", "Checkpoint": "checkpoint",
    "CheckpointError": "checkpoint", "rng_state": "checkpoint", "restore_rng": "checkpoint",
    "phi_xz_field": "fields", "PhiField": "fields",
}

__all__ = sorted(_EXPORTS) + ["truncate_outputs"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def truncate_outputs(run_dir: str | os.PathLike, step: int) -> None:
    """On resume from a checkpoint at ``step``: drop VTK series entries (and their files) and
    PNG slices written after ``step``, so the outputs match the run file after
    :meth:`HDF5Writer.truncate_after`. Missing folders are fine."""
    from taichi_shock.io.images import ImageWriter
    from taichi_shock.io.vtk import PVDSeries

    run_dir = Path(run_dir)
    for pvd in (run_dir / "vtk").glob("*.pvd"):
        PVDSeries(pvd, resume=True).truncate_after(step)
    ImageWriter(run_dir, domain=None).truncate_after(step)
