"""VTK output for ParaView, through PyVista.

``RUN_DIR/vtk/``:

* ``particles_<step:010d>.vtp``: PolyData, one vertex per particle at its position; point
  data ``phi_v`` (Voronoi volume fraction), ``velocity`` (3), ``id`` (int64), plus
  ``f_qs``, ``f_pg``, ``f_iu``, ``f_contact`` when the snapshot has them.
* ``particles.pvd``: the time series (ParaView: File > Open particles.pvd), one DataSet per
  snapshot with ``timestep`` = engine time.
* ``phi_xz_<step:010d>.vti`` and ``phi_xz.pvd``: ImageData of the x-z field of phi_v (mean
  over y in bins of ``bin_d``; :func:`taichi_shock.io.fields.phi_xz_field`), one cell per
  bin, cell data ``phi_v`` (NaN where a bin is empty) and ``count``; y collapsed to 0.

Every file is written to a temporary name in the same folder and renamed, so ParaView (or a
crash) never sees a half-written file; the .pvd is rewritten whole after each snapshot.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from taichi_shock.io.fields import PhiField, phi_xz_field

POINT_ARRAYS = ("phi_v", "velocity", "f_qs", "f_pg", "f_iu", "f_contact")


def _pv():
    import pyvista as pv

    return pv


def particles_polydata(arrays: dict[str, np.ndarray]):
    """A ``pyvista.PolyData`` of the particles (points + vertex cells + point data)."""
    pv = _pv()
    pos = np.ascontiguousarray(np.asarray(arrays["position"], dtype=np.float64).reshape(-1, 3))
    n = len(pos)
    cells = np.column_stack([np.ones(n, np.int64), np.arange(n, dtype=np.int64)]).ravel()
    mesh = pv.PolyData(pos, verts=cells) if n else pv.PolyData()
    for k in POINT_ARRAYS:
        if k in arrays and n:
            mesh.point_data[k] = np.ascontiguousarray(arrays[k], dtype=np.float64)
    ids = arrays.get("pid", arrays.get("id"))
    if ids is not None and n:
        mesh.point_data["id"] = np.ascontiguousarray(ids, dtype=np.int64)
    return mesh


def phi_field_image(field: PhiField):
    """A ``pyvista.ImageData`` in the x-z plane (y collapsed) with cell data phi_v, count."""
    pv = _pv()
    nz, nx = field.phi.shape
    img = pv.ImageData(dimensions=(nx + 1, 1, nz + 1),
                       spacing=(field.dx, 1.0, field.dz),
                       origin=(float(field.x_edges[0]), 0.0, float(field.z_edges[0])))
    img.cell_data["phi_v"] = field.phi.ravel()  # x fastest, then z: VTK cell order
    img.cell_data["count"] = field.count.ravel().astype(np.int64)
    return img


def _save_atomic(mesh: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}-tmp{os.getpid()}{path.suffix}")
    try:
        mesh.save(str(tmp), binary=True)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_vtp(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Write one particle snapshot as .vtp (atomically)."""
    p = Path(path)
    _save_atomic(particles_polydata(arrays), p)
    return p


def write_vti(path: str | os.PathLike, field: PhiField) -> Path:
    """Write an x-z phi field as .vti (atomically)."""
    p = Path(path)
    _save_atomic(phi_field_image(field), p)
    return p


class PVDSeries:
    """A ParaView .pvd collection: (time, file) entries, rewritten atomically on each add.

    Entry files are named ``<prefix>_<step:010d>.<ext>`` beside the .pvd; the step is read
    back from that name, so an existing series can be reopened (``resume=True``)."""

    def __init__(self, pvd_path: str | os.PathLike, resume: bool = False):
        self.path = Path(pvd_path)
        self.entries: dict[int, tuple[float, str]] = {}
        if resume and self.path.exists():
            self.entries = read_pvd(self.path)

    def add(self, step: int, time: float, file: str | os.PathLike) -> None:
        rel = os.path.relpath(Path(file), self.path.parent)
        self.entries[int(step)] = (float(time), Path(rel).as_posix())
        self.write()

    def truncate_after(self, step: int, delete_files: bool = True) -> None:
        for s in [s for s in self.entries if s > int(step)]:
            _, rel = self.entries.pop(s)
            if delete_files:
                (self.path.parent / rel).unlink(missing_ok=True)
        self.write()

    def write(self) -> None:
        root = ET.Element("VTKFile", type="Collection", version="0.1",
                          byte_order="LittleEndian")
        coll = ET.SubElement(root, "Collection")
        for _step, (time, rel) in sorted(self.entries.items()):
            ET.SubElement(coll, "DataSet", timestep=repr(time), group="", part="0", file=rel)
        ET.indent(root)
        text = '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)


_STEP_IN_NAME = re.compile(r"_(\d{10})\.\w+$")


def read_pvd(path: str | os.PathLike) -> dict[int, tuple[float, str]]:
    """{step: (time, relative file)} of a .pvd written by :class:`PVDSeries`."""
    root = ET.parse(path).getroot()
    out = {}
    for ds in root.iter("DataSet"):
        rel = ds.get("file", "")
        m = _STEP_IN_NAME.search(rel)
        if m:
            out[int(m.group(1))] = (float(ds.get("timestep", "0")), rel)
    return out


def write_vtk_snapshot(vtk_dir: str | os.PathLike, step: int, time: float,
                       arrays: dict[str, np.ndarray], domain: Any, phi_field: bool = True,
                       bin_d: float = 1.0) -> Path:
    """Stateless form of :class:`VTKWriter`: write the .vtp (and .vti) of one snapshot into
    ``vtk_dir`` and add it to the .pvd series there (read back from disk each call)."""
    d = Path(vtk_dir)
    vtp = write_vtp(d / f"particles_{int(step):010d}.vtp", arrays)
    PVDSeries(d / "particles.pvd", resume=True).add(step, time, vtp)
    if phi_field:
        field = phi_xz_field(arrays["position"], arrays["phi_v"], domain, bin_d)
        vti = write_vti(d / f"phi_xz_{int(step):010d}.vti", field)
        PVDSeries(d / "phi_xz.pvd", resume=True).add(step, time, vti)
    return vtp


class VTKWriter:
    """Observer: writes particle .vtp (and the x-z phi .vti) series under ``RUN_DIR/vtk``.

    Call :meth:`write_snapshot` at each snapshot trigger with the same arrays as
    :meth:`HDF5Writer.write_snapshot`. ``domain``: ``NondimParameters`` or ``/domain`` attrs.
    """

    def __init__(self, run_dir: str | os.PathLike, domain: Any, resume: bool = False,
                 phi_field: bool = True, bin_d: float = 1.0):
        self.dir = Path(run_dir) / "vtk"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.domain = domain
        self.bin_d = float(bin_d)
        self.particles = PVDSeries(self.dir / "particles.pvd", resume=resume)
        self.phi = PVDSeries(self.dir / "phi_xz.pvd", resume=resume) if phi_field else None

    def write_snapshot(self, step: int, time: float, arrays: dict[str, np.ndarray]) -> None:
        vtp = write_vtp(self.dir / f"particles_{int(step):010d}.vtp", arrays)
        self.particles.add(step, time, vtp)
        if self.phi is not None:
            field = phi_xz_field(arrays["position"], arrays["phi_v"], self.domain, self.bin_d)
            vti = write_vti(self.dir / f"phi_xz_{int(step):010d}.vti", field)
            self.phi.add(step, time, vti)

    def truncate_after(self, step: int) -> None:
        self.particles.truncate_after(step)
        if self.phi is not None:
            self.phi.truncate_after(step)
