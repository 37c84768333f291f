"""Checkpoints: atomic, self-checking snapshots of everything a bitwise resume needs.

A checkpoint is one file ``ckpt_<step:010d>.tsck`` in a checkpoint folder
(``RUN_DIR/checkpoints`` by convention):

    MAGIC (8 bytes, b"TSCKPT1\\n")
    header length (8 bytes, little-endian unsigned)
    header: UTF-8 JSON {"format", "version", "step", "meta", "arrays": {name: [dtype,
            shape, offset, nbytes]}, "payload_bytes"}
    payload: each array's raw bytes (C order), back to back
    SHA-256 (32 bytes) of everything above

It is written to a temporary file in the same folder, flushed, fsynced and renamed over its
final name (then the folder is fsynced), so a checkpoint either exists whole or not at all;
a checkpoint damaged later (bit rot, a copy cut short) fails its checksum and is refused.
:func:`load_latest_checkpoint` then warns, naming the file, and falls back to the newest
checkpoint that passes.

``meta`` is any JSON-serialisable dict (floats round-trip exactly). Random generators go in
through :func:`rng_state` / :func:`restore_rng` (``bit_generator.state`` is a dict of ints).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = b"TSCKPT1\n"
FORMAT = "taichi_shock-checkpoint"
VERSION = 1
SUFFIX = ".tsck"
DIGEST_BYTES = 32
_NAME = re.compile(r"^ckpt_(\d{10})\.tsck$")


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be used (truncated, corrupted, wrong format)."""


@dataclass
class Checkpoint:
    """A verified checkpoint. Unpacks as ``arrays, meta = checkpoint``."""

    step: int
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    path: Path

    def __iter__(self):
        return iter((self.arrays, self.meta))


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    return Path(directory) / f"ckpt_{int(step):010d}{SUFFIX}"


def list_checkpoints(directory: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint file in ``directory``, ascending by step (temporary
    files of an interrupted write are not listed)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def encode_checkpoint(step: int, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint file (see the module docstring)."""
    table: dict[str, list[Any]] = {}
    chunks = []
    offset = 0
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.hasobject:
            raise TypeError(f"checkpoint array {name!r} has dtype object; store plain numbers")
        b = a.tobytes(order="C")
        table[str(name)] = [a.dtype.str, list(a.shape), offset, len(b)]
        chunks.append(b)
        offset += len(b)
    header = {"format": FORMAT, "version": VERSION, "step": int(step), "meta": meta,
              "arrays": table, "payload_bytes": offset}
    try:
        htext = json.dumps(header, allow_nan=True, sort_keys=True).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise TypeError(f"checkpoint meta must be JSON-serialisable: {exc}") from None
    body = b"".join([MAGIC, struct.pack("<Q", len(htext)), htext, *chunks])
    return body + hashlib.sha256(body).digest()


def decode_checkpoint(data: bytes, source: str = "<bytes>") -> tuple[int, dict, dict]:
    """Check and unpack checkpoint bytes -> (step, arrays, meta); :class:`CheckpointError`
    with a message saying what is wrong when the bytes are not a whole, intact checkpoint."""
    if len(data) < len(MAGIC) + 8 + DIGEST_BYTES:
        raise CheckpointError(f"{source}: truncated ({len(data)} bytes, too short for a "
                              "checkpoint)")
    if data[: len(MAGIC)] != MAGIC:
        raise CheckpointError(f"{source}: not a taichi_shock checkpoint (bad magic bytes)")
    (hlen,) = struct.unpack("<Q", data[len(MAGIC): len(MAGIC) + 8])
    hstart = len(MAGIC) + 8
    if hstart + hlen + DIGEST_BYTES > len(data):
        raise CheckpointError(f"{source}: truncated (header claims {hlen} bytes, file has "
                              f"{len(data)} in all)")
    try:
        header = json.loads(data[hstart: hstart + hlen].decode("utf-8"))
        payload_bytes = int(header["payload_bytes"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{source}: corrupted header ({exc})") from None
    expected = hstart + hlen + payload_bytes + DIGEST_BYTES
    if len(data) != expected:
        raise CheckpointError(f"{source}: truncated or extended: {len(data)} bytes, a whole "
                              f"checkpoint has {expected}")
    body, digest = data[:-DIGEST_BYTES], data[-DIGEST_BYTES:]
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{source}: corrupted (SHA-256 checksum mismatch)")
    if header.get("format") != FORMAT or int(header.get("version", -1)) > VERSION:
        raise CheckpointError(f"{source}: unsupported format {header.get('format')!r} "
                              f"version {header.get('version')!r}")
    pstart = hstart + hlen
    arrays = {}
    for name, (dtype, shape, off, nbytes) in header["arrays"].items():
        buf = data[pstart + off: pstart + off + nbytes]
        arrays[name] = np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape).copy()
    return int(header["step"]), arrays, header["meta"]


def write_checkpoint(directory: str | os.PathLike, step: int, arrays: dict[str, np.ndarray],
                     meta: dict[str, Any] | None = None, keep: int = 3) -> Path:
    """Write ``ckpt_<step>.tsck`` atomically into ``directory``; keep the newest ``keep``
    checkpoints (0 = keep all). Returns the path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    data = encode_checkpoint(step, arrays, meta or {})
    final = checkpoint_path(d, step)
    tmp = d / f".{final.name}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(d)
    for p in d.glob(f".ckpt_*{SUFFIX}.tmp-*"):  # left by a writer that was killed
        if p != tmp:
            p.unlink(missing_ok=True)
    if keep > 0:
        for _, old in list_checkpoints(d)[:-keep]:
            old.unlink(missing_ok=True)
    return final


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and verify one checkpoint file (:class:`CheckpointError` if it is damaged)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot read: {exc}") from None
    step, arrays, meta = decode_checkpoint(data, source=str(p))
    return Checkpoint(step, arrays, meta, p)


def load_latest_checkpoint(directory: str | os.PathLike) -> Checkpoint | None:
    """The newest checkpoint in ``directory`` that is whole and intact, or None when there is
    none at all. Each damaged one is refused with a warning naming the file; if every one is
    damaged, :class:`CheckpointError` lists them."""
    found = list_checkpoints(directory)
    problems = []
    for _step, p in reversed(found):
        try:
            return read_checkpoint(p)
        except CheckpointError as exc:
            problems.append(str(exc))
            warnings.warn(f"refusing checkpoint {exc}; trying an older one", stacklevel=2)
    if problems:
        raise CheckpointError(f"no usable checkpoint in {directory}:\n" + "\n".join(problems))
    return None


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """A JSON-serialisable copy of a NumPy Generator's state (for a checkpoint's meta)."""
    def plain(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(f"cannot serialise {type(o).__name__} in an RNG state")

    return json.loads(json.dumps(rng.bit_generator.state, default=plain))


def restore_rng(state: dict[str, Any]) -> np.random.Generator:
    """A Generator continuing exactly where the one passed to :func:`rng_state` was."""
    bg_cls = getattr(np.random, state["bit_generator"])
    bg = bg_cls()
    bg.state = state
    return np.random.Generator(bg)
