"""Reading the run file ``RUN_DIR/run.h5`` back as NumPy arrays, without Taichi.

The layout is in ``docs/output.md``; :mod:`taichi_shock.io.hdf5` writes it. Readers trust
the writer's commit counters, not the dataset lengths (rows of an interrupted append are
ignored), so a file of a killed run reads as of its last completed write.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from taichi_shock.io.hdf5 import (
    FORMAT,
    GAS_FIELDS,
    GAS_SCALARS,
    LEDGER_COLUMNS,
    RunFileError,
    run_file_path,
)


@dataclass
class Samples:
    """Concatenated statistics samples; sample ``l`` is rows ``offset[l]:offset[l+1]``."""

    step: np.ndarray
    time: np.ndarray
    offset: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    phi_v: np.ndarray

    def __len__(self) -> int:
        return len(self.step)

    def sample(self, l: int) -> dict[str, np.ndarray]:
        a, b = int(self.offset[l]), int(self.offset[l + 1])
        return {"step": int(self.step[l]), "time": float(self.time[l]),
                "position": self.position[a:b], "velocity": self.velocity[a:b],
                "phi_v": self.phi_v[a:b]}


@dataclass
class RunData:
    """Everything in a run file as plain Python and NumPy (no h5py objects, no Taichi)."""

    path: Path
    format: str
    version: int
    scene_toml: str
    scene: dict[str, Any]
    domain: dict[str, float]
    units: dict[str, float]
    shock: dict[str, float]
    params: dict[str, float]
    samples: Samples
    ledger: dict[str, np.ndarray]
    snapshot_steps: list[int]
    snapshots: dict[int, dict[str, Any]] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    statistics: dict[str, Any] = field(default_factory=dict)
    gas: dict[str, Any] = field(default_factory=dict)
    """The coupled gas (``/gas``): ``model``, ``x`` (slab centres) and per update
    ``iteration``, ``step``, ``residual``, ``shift`` and ``u``, ``rho``, ``p``, ``T``, ``phi``
    (rows: updates); empty for a frozen run."""


def read_gas_group(g: h5py.Group) -> dict[str, Any]:
    """The committed rows of ``/gas`` as NumPy arrays."""
    count = int(g.attrs.get("count", 0))
    model = g.attrs.get("model", "coupled")
    out: dict[str, Any] = {"model": model.decode() if isinstance(model, bytes) else str(model),
                           "x": g["x"][()]}
    pr = g["profiles"]
    for name, _ in GAS_SCALARS:
        out[name] = pr[name][:count]
    for name in GAS_FIELDS:
        out[name] = pr[name][:count]
    return out


def _attrs(obj: h5py.HLObject | None) -> dict[str, Any]:
    if obj is None:
        return {}
    out = {}
    for k, v in obj.attrs.items():
        if isinstance(v, bytes):
            v = v.decode("utf-8")
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def _open(path: str | os.PathLike) -> h5py.File:
    p = run_file_path(path)
    if not p.exists():
        raise RunFileError(f"{p}: no run file")
    try:
        f = h5py.File(p, "r")
    except BlockingIOError:
        # A run is writing it (HDF5 file lock). The writer keeps the file on disk equal to its
        # last flush, so reading without the lock sees that state.
        try:
            f = h5py.File(p, "r", locking=False)
        except OSError as exc:
            raise RunFileError(f"{p}: cannot open as HDF5 (being written?): {exc}") from None
    except OSError as exc:
        raise RunFileError(f"{p}: cannot open as HDF5: {exc}") from None
    fmt = f.attrs.get("format")
    if fmt != FORMAT:
        f.close()
        raise RunFileError(f"{p}: not a {FORMAT} file (format attr {fmt!r})")
    return f


def _complete_snapshots(f: h5py.File) -> dict[int, str]:
    g = f.get("snapshots")
    if g is None:
        return {}
    out = {}
    for name in g:
        grp = g[name]
        if grp.attrs.get("complete", True):  # files without the flag: all complete
            out[int(grp.attrs.get("step", int(name)))] = name
    return dict(sorted(out.items()))


def _read_snapshot_group(grp: h5py.Group) -> dict[str, Any]:
    out: dict[str, Any] = {"step": int(grp.attrs["step"]), "time": float(grp.attrs["time"])}
    for k in grp:
        out[k] = grp[k][()]
    return out


def list_snapshots(path: str | os.PathLike) -> list[int]:
    """Steps of the complete snapshots in a run file, ascending."""
    with _open(path) as f:
        return list(_complete_snapshots(f))


def read_snapshot(path: str | os.PathLike, step: int | None = None) -> dict[str, Any]:
    """One snapshot as NumPy arrays (``step`` None: the last). Keys: step, time, position,
    velocity, phi_v, pid and any force components."""
    with _open(path) as f:
        snaps = _complete_snapshots(f)
        if not snaps:
            raise RunFileError(f"{run_file_path(path)}: no snapshots "
                               "(set output.snapshot_interval in the scene)")
        if step is None:
            step = list(snaps)[-1]
        if int(step) not in snaps:
            raise RunFileError(f"{run_file_path(path)}: no snapshot at step {step}; "
                               f"available: {_steps_text(list(snaps))}")
        return _read_snapshot_group(f["snapshots"][snaps[int(step)]])


def _steps_text(steps: list[int]) -> str:
    if len(steps) <= 12:
        return ", ".join(map(str, steps))
    return ", ".join(map(str, steps[:5])) + f", ... ({len(steps)} in all), " + \
        ", ".join(map(str, steps[-3:]))


def read_samples_group(g: h5py.Group, rows: bool = True, dtype=None) -> Samples:
    """The committed records of a ``/samples`` group (its ``count`` attribute; see the module
    docstring), so a file left by a killed run reads as of its last flush. ``rows=False``
    reads only the index (step, time, offset); ``dtype`` converts the particle rows. The one
    reader of ``/samples``: :func:`read_run` and the analysis both use it."""
    offset = np.asarray(g["offset"][...], dtype=np.int64)
    count = int(g.attrs.get("count", len(offset) - 1))
    offset = offset[: count + 1]
    n_rows = int(offset[-1]) if len(offset) else 0

    def rows_of(name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
        if not rows:
            return np.zeros((0,) + shape_tail, dtype or np.float32)
        a = g[name][:n_rows]
        return a if dtype is None else np.asarray(a, dtype=dtype)

    step = g["step"][:count] if "step" in g else np.arange(count)
    time = g["time"][:count] if "time" in g else np.arange(count, dtype=float)
    return Samples(step=step, time=time, offset=offset, position=rows_of("position", (3,)),
                   velocity=rows_of("velocity", (3,)), phi_v=rows_of("phi_v", ()))


def read_run(path: str | os.PathLike, snapshots: str | list[int] = "all",
             samples: bool = True) -> RunData:
    """Read a run file (``RUN_DIR`` or its ``run.h5``) into :class:`RunData`.

    ``snapshots``: "all", "last", "none" or a list of steps. ``samples=False`` skips the
    per-particle sample arrays (their index, step/time/offset, is still read). Only
    committed records are returned (see the module docstring), so a file left by a killed
    run reads as of its last flush.
    """
    with _open(path) as f:
        smp = read_samples_group(f["samples"], rows=samples)
        lg = f["ledger"]
        lcount = int(lg.attrs.get("count", len(lg["step"])))
        ledger = {c: lg[c][:lcount] for c in LEDGER_COLUMNS}
        snaps = _complete_snapshots(f)
        if snapshots == "all":
            wanted = list(snaps)
        elif snapshots == "last":
            wanted = list(snaps)[-1:]
        elif snapshots == "none":
            wanted = []
        else:
            wanted = [int(k) for k in snapshots]
            bad = [k for k in wanted if k not in snaps]
            if bad:
                raise RunFileError(f"{run_file_path(path)}: no snapshot at steps {bad}")
        snap_data = {k: _read_snapshot_group(f["snapshots"][snaps[k]]) for k in wanted}
        scene_attrs = _attrs(f.get("scene"))
        stats: dict[str, Any] = {}
        if "statistics" in f:
            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset):
                    stats[name] = obj[()]
            f["statistics"].visititems(visit)
            stats.update({f"@{k}": v for k, v in _attrs(f["statistics"]).items()})
        return RunData(
            path=run_file_path(path),
            format=str(f.attrs["format"]),
            version=int(f.attrs["version"]),
            scene_toml=str(scene_attrs.pop("toml", "")),
            scene=scene_attrs,
            domain=_attrs(f.get("domain")),
            units=_attrs(f.get("units")),
            shock=_attrs(f.get("shock")),
            params=_attrs(f.get("params")),
            samples=smp,
            ledger=ledger,
            snapshot_steps=list(snaps),
            snapshots=snap_data,
            timings=_attrs(f.get("timings")),
            statistics=stats,
            gas=read_gas_group(f["gas"]) if "gas" in f else {},
        )


def domain_of(run: RunData | dict[str, Any]) -> dict[str, float]:
    """The ``/domain`` attrs as floats (x_in, x_out, width, shock_x)."""
    d = run.domain if isinstance(run, RunData) else run
    out = {k: float(d[k]) for k in ("x_in", "x_out", "width")}
    out["shock_x"] = float(d.get("shock_x", 0.0))
    if not all(math.isfinite(v) for v in out.values()):
        raise RunFileError(f"domain attrs are not finite: {out}")
    return out
