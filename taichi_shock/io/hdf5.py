"""The run file ``RUN_DIR/run.h5``: its format and the writer (an observer of the run).

Layout: ``docs/output.md`` (the contract of docs/architecture.md, extended). Everything is in
engine units (:mod:`taichi_shock.physics.units`).

Crash safety (SIGKILL, an exception, a node going away while the OS survives)
-----------------------------------------------------------------------------
HDF5 is not journalled: a file whose metadata was half written when the process died can be
unreadable. The writer keeps the on-disk file equal to its state at the last flush:

* the default (earliest) file format with ``fs_strategy="none"``: superblock v2, which has no
  "file is open for writing" flag (libver='latest' / SWMR write the v3 superblock, whose flag
  makes a killed file unopenable without ``h5clear``), and freed file space is never reused,
  so nothing the last flush left on disk is ever overwritten by later data;
* metadata-cache evictions are disabled: dirty metadata reaches the file only in ``flush()``;
* appended datasets are chunked and uncompressed (a chunk never moves);
* two-phase commit: each append writes its rows and flushes, then advances a counter
  attribute (``/samples`` attrs ``count``, ``rows``; ``/ledger`` attr ``count``; a snapshot
  group's ``complete``) and flushes again. Readers trust the counters, not the dataset
  lengths, so rows of an append that was interrupted are ignored.

Every public write method flushes before it returns; a run killed at any moment leaves a file
that :func:`~taichi_shock.io.run_reader.read_run` (and plain ``h5py.File``) opens, holding
every record written before the last completed call. ``tests/test_io.py`` checks this by
SIGKILLing a writing subprocess.

A full disk (ENOSPC, EDQUOT, a file-size limit's EFBIG): HDF5 does not survive a write that
fails half way through a flush (objects already on disk may then point at space that was
never written). So before each public write the writer reserves the space it may need
(``posix_fallocate`` of the bytes it is about to add, plus every chunk it may allocate and
a metadata margin, :data:`RESERVE_MARGIN`) beyond the file's current end; when the disk
cannot give it, the OSError is raised before HDF5 writes anything and the file stays as
of its last flush (a checkpoint taken before stays consistent with it, and ``--resume``
continues). The reserved tail is zeros past HDF5's end of allocation, which readers
ignore.

Resume: open with ``resume=True`` and call :meth:`HDF5Writer.truncate_after` with the
checkpoint's step (and optionally the counts recorded in the checkpoint).
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT = "taichi_shock-run"
VERSION = 1
RUN_FILE = "run.h5"

SAMPLE_CHUNK_ROWS = 16384
"""Rows per chunk of the per-particle sample datasets (16384 x 3 x f32 = 192 KiB)."""
INDEX_CHUNK_ROWS = 1024
"""Rows per chunk of the per-sample and ledger datasets."""
RESERVE_MARGIN = 1 << 18
"""Bytes reserved beyond each write's own for HDF5's metadata (see the module docstring)."""

LEDGER_COLUMNS = ("step", "inserted", "deleted", "active")
GAS_SCALARS = (("iteration", np.int64), ("step", np.int64), ("residual", np.float64),
               ("shift", np.float64))
GAS_FIELDS = ("u", "rho", "p", "T", "phi")
"""``/gas/profiles`` (coupled gas): one row per fixed-point update, the scalars and the gas
fields on the slab centres ``/gas/x``."""
SNAPSHOT_REQUIRED = ("position", "velocity", "phi_v", "pid")
SNAPSHOT_OPTIONAL = ("f_qs", "f_pg", "f_iu", "f_contact")
UNIT_ATTRS = ("length_m", "velocity_m_s", "time_s", "mass_kg", "gas_density_kg_m3",
              "force_n", "pressure_pa")


class RunFileError(RuntimeError):
    """run.h5 is missing, not a taichi_shock run file, or inconsistent with a request."""


def run_file_path(path: str | os.PathLike) -> Path:
    """``RUN_DIR`` or ``RUN_DIR/run.h5`` -> the run file path."""
    p = Path(path)
    if p.suffix in (".h5", ".hdf5"):
        return p
    return p / RUN_FILE


def snapshot_name(step: int) -> str:
    return f"{int(step):010d}"


def _attr_value(v: Any) -> Any:
    """A value HDF5 attributes can hold (None -> skipped by the caller)."""
    if isinstance(v, (bool, np.bool_)):
        return np.bool_(v)
    if isinstance(v, (int, np.integer)):
        return np.int64(v)
    if isinstance(v, (float, np.floating)):
        return np.float64(v)
    if isinstance(v, str):
        return v
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return str(v)


def _set_attrs(obj: h5py.HLObject, values: dict[str, Any]) -> None:
    for k, v in values.items():
        if v is None:
            continue
        obj.attrs[k] = _attr_value(v)


def _disable_metadata_evictions(f: h5py.File) -> None:
    """Keep dirty metadata in memory until flush (see module docstring)."""
    cfg = f.id.get_mdc_config()
    cfg.evictions_enabled = False
    cfg.incr_mode = 0  # H5C_incr__off
    cfg.flash_incr_mode = 0  # H5C_flash_incr__off
    cfg.decr_mode = 0  # H5C_decr__off
    f.id.set_mdc_config(cfg)


class HDF5Writer:
    """Writes one run file. Construct once per run; every write method flushes.

    ``path``: the run directory (``run.h5`` is created inside) or a ``.h5`` path.
    ``scene``: a :class:`~taichi_shock.running.scene.Scene`; ``params``: its
    :class:`~taichi_shock.physics.units.NondimParameters` (used for ``/domain``, ``/units``,
    ``/shock``, ``/params`` and to keep samples inside [x_in, x_out]).
    ``resume``: open an existing file (and keep what it holds); otherwise a new file
    replaces any old one.
    """

    def __init__(self, path: str | os.PathLike, scene: Any, params: Any, resume: bool = False):
        self.path = run_file_path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.x_in = float(params.x_in)
        self.x_out = float(params.x_out)
        self._fd = None
        if resume and self.path.exists():
            try:
                self._f = h5py.File(self.path, "r+")
            except OSError as exc:
                raise RunFileError(f"{self.path}: cannot open to resume: {exc}") from None
            if self._f.attrs.get("format") != FORMAT:
                self._f.close()
                raise RunFileError(f"{self.path}: not a {FORMAT} file")
            _disable_metadata_evictions(self._f)
            self._init_appendables()  # a file from an older writer may lack a group
        else:
            self._f = h5py.File(self.path, "w", fs_strategy="none", track_order=False)
            _disable_metadata_evictions(self._f)
            self._fd = os.open(self.path, os.O_RDWR)
            self._reserve(0)
            self._write_header(scene, params)
            self._init_appendables()
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDWR)
        self._reserve(0)
        self.flush()

    def _reserve(self, nbytes: int, chunks: int = 0) -> None:
        """Make sure the disk holds 2 ``nbytes`` + ``chunks`` (the chunks an append may
        allocate) + a margin beyond HDF5's current end of file (OSError ENOSPC / EDQUOT /
        EFBIG when it cannot, before HDF5 writes anything)."""
        if self._fd is None:
            return
        extra = int(chunks)
        end = int(self._f.id.get_filesize())  # HDF5's end of allocation, not our tail
        want = end + 2 * int(nbytes) + extra + RESERVE_MARGIN
        try:
            os.posix_fallocate(self._fd, 0, want)
        except OSError as exc:
            if exc.errno in (errno.EOPNOTSUPP, errno.EINVAL):  # no fallocate: write zeros
                size = os.fstat(self._fd).st_size
                if size < want:
                    os.pwrite(self._fd, bytes(want - size), size)
            else:
                raise OSError(exc.errno, exc.strerror, str(self.path)) from None

    # ------------------------------------------------------------------ header
    def _write_header(self, scene: Any, params: Any) -> None:
        f = self._f
        f.attrs["format"] = FORMAT
        f.attrs["version"] = np.int64(VERSION)
        self._write_scene(f.create_group("scene"), scene)
        _set_attrs(f.create_group("domain"), {
            "x_in": float(params.x_in), "x_out": float(params.x_out),
            "width": float(params.width), "shock_x": 0.0})
        sc = params.scales
        _set_attrs(f.create_group("units"), {k: float(getattr(sc, k)) for k in UNIT_ATTRS})
        _set_attrs(f.create_group("shock"), params.shock.to_dict())
        p = {"dt": params.dt, "dt_s": params.dt_s, "rho_p": params.rho_p, "nu_g": params.nu_g,
             "kernel_rate": params.kernel_rate, "phi0": params.phi0,
             "impact_speed": params.impact_speed,
             "flow_through_time": params.flow_through_time}
        for k in ("u0", "u1", "rho0", "rho1", "p0", "p1"):
            p[f"gas_{k}"] = getattr(params.gas, k)
        _set_attrs(f.create_group("params"), p)
        f.create_group("snapshots")
        f.create_group("timings")

    @staticmethod
    def _write_scene(g: h5py.Group, scene: Any) -> None:
        g.attrs["toml"] = scene.to_toml()
        g.attrs["name"] = scene.name
        g.attrs["source_text"] = getattr(scene, "source_text", "") or ""
        for table, values in scene.to_dict().items():
            for k, v in values.items():
                if v is not None:
                    g.attrs[f"{table}.{k}"] = _attr_value(v)
                elif f"{table}.{k}" in g.attrs:  # a key unset since (a rewritten header)
                    del g.attrs[f"{table}.{k}"]

    def set_scene(self, scene: Any) -> None:
        """Replace the header's scene (a resumed run made longer: only its length differs)."""
        self._write_scene(self._f["scene"], scene)
        self._f.flush()

    def _init_appendables(self) -> None:
        f = self._f
        if "samples" not in f:
            s = f.create_group("samples")
            s.create_dataset("step", (0,), np.int64, maxshape=(None,),
                             chunks=(INDEX_CHUNK_ROWS,))
            s.create_dataset("time", (0,), np.float64, maxshape=(None,),
                             chunks=(INDEX_CHUNK_ROWS,))
            s.create_dataset("offset", data=np.zeros(1, np.int64), maxshape=(None,),
                             chunks=(INDEX_CHUNK_ROWS,))
            s.create_dataset("position", (0, 3), np.float32, maxshape=(None, 3),
                             chunks=(SAMPLE_CHUNK_ROWS, 3))
            s.create_dataset("velocity", (0, 3), np.float32, maxshape=(None, 3),
                             chunks=(SAMPLE_CHUNK_ROWS, 3))
            s.create_dataset("phi_v", (0,), np.float32, maxshape=(None,),
                             chunks=(SAMPLE_CHUNK_ROWS,))
            s.attrs["count"] = np.int64(0)
            s.attrs["rows"] = np.int64(0)
        if "ledger" not in f:
            g = f.create_group("ledger")
            for c in LEDGER_COLUMNS:
                g.create_dataset(c, (0,), np.int64, maxshape=(None,), chunks=(INDEX_CHUNK_ROWS,))
            g.attrs["count"] = np.int64(0)
        for name in ("snapshots", "timings"):
            if name not in f:
                f.create_group(name)

    # ------------------------------------------------------------------ appends
    @property
    def n_samples(self) -> int:
        return int(self._f["samples"].attrs["count"])

    @property
    def n_ledger(self) -> int:
        return int(self._f["ledger"].attrs["count"])

    def snapshot_steps(self) -> list[int]:
        """Steps of the complete snapshots in the file, ascending."""
        g = self._f["snapshots"]
        return sorted(int(g[k].attrs["step"]) for k in g if g[k].attrs.get("complete", False))

    def counts(self) -> dict[str, Any]:
        """What the file holds; store it in a checkpoint's meta to check a resume."""
        out = {"samples": self.n_samples, "sample_rows": int(self._f["samples"].attrs["rows"]),
               "ledger": self.n_ledger, "snapshots": self.snapshot_steps()}
        if "gas" in self._f:
            out["gas_profiles"] = self.n_gas_profiles
        return out

    @property
    def n_gas_profiles(self) -> int:
        return int(self._f["gas"].attrs["count"]) if "gas" in self._f else 0

    def append_gas_profile(self, iteration: int, step: int, residual: float, shift: float,
                           x: np.ndarray, fields: dict[str, np.ndarray],
                           model: str = "coupled") -> None:
        """Append one coupled-gas update to ``/gas/profiles`` (created at the first call with
        the slab centres ``x`` as ``/gas/x``); ``fields`` holds :data:`GAS_FIELDS`."""
        x = np.asarray(x, dtype=np.float64)
        nx = len(x)
        self._reserve(8 * (len(GAS_FIELDS) * nx + 4) + 64,
                      chunks=(len(GAS_FIELDS) * nx + len(GAS_SCALARS)) * 8 * 64)
        if "gas" not in self._f:
            g = self._f.create_group("gas")
            g.attrs["model"] = model
            g.attrs["count"] = np.int64(0)
            g.create_dataset("x", data=x)
            pr = g.create_group("profiles")
            for name, dt in GAS_SCALARS:
                pr.create_dataset(name, (0,), dt, maxshape=(None,), chunks=(64,))
            for name in GAS_FIELDS:
                pr.create_dataset(name, (0, nx), np.float64, maxshape=(None, nx),
                                  chunks=(64, nx))
        g = self._f["gas"]
        if g["x"].shape != (nx,):
            raise RunFileError(f"gas profile on {nx} slabs, the run file's on {g['x'].shape[0]}")
        pr = g["profiles"]
        count = int(g.attrs["count"])
        if count and int(pr["step"][count - 1]) >= int(step):
            raise RunFileError(f"gas profile at step {step} is not after the last one "
                               f"({int(pr['step'][count - 1])}); truncate_after() on resume")
        for (name, dt), v in zip(GAS_SCALARS, (iteration, step, residual, shift), strict=True):
            _write_rows(pr[name], count, np.array([v], dt))
        for name in GAS_FIELDS:
            _write_rows(pr[name], count, np.asarray(fields[name], np.float64).reshape(1, nx))
        self._f.flush()
        g.attrs["count"] = np.int64(count + 1)
        self._f.flush()

    def append_sample(self, step: int, time: float, position: np.ndarray,
                      velocity: np.ndarray, phi_v: np.ndarray) -> int:
        """Append one statistics sample; particles outside [x_in, x_out] are left out.
        Returns the number of particle rows written."""
        position = np.asarray(position).reshape(-1, 3)
        velocity = np.asarray(velocity).reshape(-1, 3)
        phi_v = np.asarray(phi_v).reshape(-1)
        if not (len(position) == len(velocity) == len(phi_v)):
            raise ValueError("position, velocity and phi_v must have the same length, got "
                             f"{len(position)}, {len(velocity)}, {len(phi_v)}")
        inside = (position[:, 0] >= self.x_in) & (position[:, 0] <= self.x_out)
        position, velocity, phi_v = position[inside], velocity[inside], phi_v[inside]
        self._reserve(len(position) * 28 + 64,
                      chunks=SAMPLE_CHUNK_ROWS * 28 + 3 * INDEX_CHUNK_ROWS * 8)
        s = self._f["samples"]
        count, rows = int(s.attrs["count"]), int(s.attrs["rows"])
        if count and int(s["step"][count - 1]) >= int(step):
            raise RunFileError(f"sample at step {step} is not after the last one "
                               f"({int(s['step'][count - 1])}); truncate_after() on resume")
        k = len(position)
        _write_rows(s["step"], count, np.array([step], np.int64))
        _write_rows(s["time"], count, np.array([time], np.float64))
        _write_rows(s["offset"], count + 1, np.array([rows + k], np.int64))
        _write_rows(s["position"], rows, position.astype(np.float32))
        _write_rows(s["velocity"], rows, velocity.astype(np.float32))
        _write_rows(s["phi_v"], rows, phi_v.astype(np.float32))
        self._f.flush()
        s.attrs["count"] = np.int64(count + 1)
        s.attrs["rows"] = np.int64(rows + k)
        self._f.flush()
        return k

    def append_ledger(self, step: int, inserted: int, deleted: int, active: int) -> None:
        """Append one ledger row (particles inserted and deleted since the last row)."""
        self._reserve(64, chunks=len(LEDGER_COLUMNS) * INDEX_CHUNK_ROWS * 8)
        g = self._f["ledger"]
        count = int(g.attrs["count"])
        for c, v in zip(LEDGER_COLUMNS, (step, inserted, deleted, active), strict=True):
            _write_rows(g[c], count, np.array([v], np.int64))
        self._f.flush()
        g.attrs["count"] = np.int64(count + 1)
        self._f.flush()

    def write_snapshot(self, step: int, time: float, arrays: dict[str, np.ndarray]) -> None:
        """Store a particle snapshot (``arrays`` as from ``ParticleState.to_numpy()``:
        position, velocity, phi_v, pid or id; optional f_qs, f_pg, f_iu, f_contact)."""
        arrays = dict(arrays)
        if "pid" not in arrays and "id" in arrays:
            arrays["pid"] = arrays["id"]
        missing = [k for k in SNAPSHOT_REQUIRED if k not in arrays]
        if missing:
            raise ValueError(f"snapshot arrays lack {missing}")
        self._reserve(sum(np.asarray(a).nbytes for a in arrays.values()))
        g = self._f["snapshots"]
        name = snapshot_name(step)
        if name in g:
            del g[name]
        s = g.create_group(name)
        s.attrs["step"] = np.int64(step)
        s.attrs["time"] = np.float64(time)
        s.attrs["complete"] = np.bool_(False)
        n = len(arrays["position"])
        for k in SNAPSHOT_REQUIRED + SNAPSHOT_OPTIONAL:
            if k not in arrays:
                continue
            a = np.asarray(arrays[k])
            a = a.astype(np.int64) if k == "pid" else a.astype(np.float64)
            if len(a) != n:
                raise ValueError(f"snapshot array {k} has {len(a)} rows, position has {n}")
            s.create_dataset(k, data=a)
        self._f.flush()
        s.attrs["complete"] = np.bool_(True)
        self._f.flush()

    def set_timings(self, timings: dict[str, float]) -> None:
        """Replace ``/timings`` attrs (seconds per phase, plus anything numeric)."""
        self._reserve(8 * len(timings) + 4096)
        g = self._f["timings"]
        for k in list(g.attrs):
            del g.attrs[k]
        _set_attrs(g, dict(timings))
        self._f.flush()

    # ------------------------------------------------------------------ resume
    def truncate_after(self, step: int, expected: dict[str, Any] | None = None) -> dict:
        """Drop every sample, ledger row and snapshot with a step after ``step`` (and any
        uncommitted tail), so a run resumed from a checkpoint at ``step`` neither repeats
        nor misses records. With ``expected`` (the :meth:`counts` stored in that
        checkpoint), raise :class:`RunFileError` if what remains differs from it."""
        step = int(step)
        s = self._f["samples"]
        count = int(s.attrs["count"])
        steps = s["step"][:count]
        keep = int(np.searchsorted(steps, step, side="right"))
        rows = int(s["offset"][keep])
        for k in ("step", "time"):
            s[k].resize((keep,))
        s["offset"].resize((keep + 1,))
        for k in ("position", "velocity"):
            s[k].resize((rows, 3))
        s["phi_v"].resize((rows,))
        s.attrs["count"] = np.int64(keep)
        s.attrs["rows"] = np.int64(rows)
        g = self._f["ledger"]
        count = int(g.attrs["count"])
        lkeep = int(np.searchsorted(g["step"][:count], step, side="right"))
        for c in LEDGER_COLUMNS:
            g[c].resize((lkeep,))
        g.attrs["count"] = np.int64(lkeep)
        if "gas" in self._f:
            g = self._f["gas"]
            pr = g["profiles"]
            gcount = int(g.attrs["count"])
            gkeep = int(np.searchsorted(pr["step"][:gcount], step, side="right"))
            for name, _ in GAS_SCALARS:
                pr[name].resize((gkeep,))
            for name in GAS_FIELDS:
                pr[name].resize((gkeep, pr[name].shape[1]))
            g.attrs["count"] = np.int64(gkeep)
        snaps = self._f["snapshots"]
        for name in list(snaps):
            grp = snaps[name]
            if int(grp.attrs.get("step", -1)) > step or not grp.attrs.get("complete", False):
                del snaps[name]
        self._f.flush()
        now = self.counts()
        if expected is not None:
            diff = {k: (expected[k], now[k]) for k in expected if k in now
                    and expected[k] != now[k]}
            if diff:
                raise RunFileError(
                    f"{self.path}: after truncating to step {step} the run file does not "
                    f"match the checkpoint (expected, found): {diff}")
        return now

    # ------------------------------------------------------------------ lifetime
    def flush(self) -> None:
        if self._f:
            self._f.flush()

    def close(self) -> None:
        try:
            if self._f:
                self._f.flush()
                self._f.close()
        finally:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    @property
    def closed(self) -> bool:
        return not bool(self._f)

    def __enter__(self) -> HDF5Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _write_rows(ds: h5py.Dataset, start: int, rows: np.ndarray) -> None:
    """Write ``rows`` at ``start`` (growing the dataset as needed; uncommitted rows beyond
    ``start`` left by an interrupted append are overwritten)."""
    end = start + len(rows)
    if ds.shape[0] != end:
        ds.resize((end,) + ds.shape[1:])
    if len(rows):
        ds[start:end] = rows
