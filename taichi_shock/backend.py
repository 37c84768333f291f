"""The one place that initialises Taichi (entry points and test fixtures call it).

Never at import: ``import taichi_shock`` has no side effects on Taichi.
"""

from __future__ import annotations

import contextlib
import os
import sys

import taichi as ti

_current: dict[str, object] = {}


class BackendError(ValueError):
    """A bad Taichi setting (arch, precision, CPU threads), named with its allowed values."""

ARCHES = ("auto", "cpu", "cuda")
PRECISIONS = ("f64", "f32")


def cuda_available() -> bool:
    """True when Taichi can run on CUDA here (checked without initialising a runtime)."""
    try:
        from taichi._lib import core as _ti_core

        return bool(_ti_core.with_cuda()) and _has_cuda_device()
    except Exception:  # pragma: no cover - depends on the wheel
        return False


def _has_cuda_device() -> bool:
    if os.environ.get("TAICHI_SHOCK_NO_CUDA"):
        return False
    for lib in ("libcuda.so.1", "libcuda.so"):
        try:
            import ctypes

            cuda = ctypes.CDLL(lib)
            count = ctypes.c_int(0)
            if cuda.cuInit(0) == 0 and cuda.cuDeviceGetCount(ctypes.byref(count)) == 0:
                return count.value > 0
        except OSError:
            continue
    return False


def available_arches() -> list[str]:
    """Concrete arches this machine can run: always 'cpu', plus 'cuda' with a GPU."""
    return ["cpu"] + (["cuda"] if cuda_available() else [])


def resolve_arch(arch: str) -> str:
    if arch not in ARCHES:
        raise BackendError(f"arch must be one of {ARCHES}, got {arch!r}")
    if arch == "auto":
        return "cuda" if cuda_available() else "cpu"
    if arch == "cuda" and not cuda_available():
        raise RuntimeError("arch 'cuda' requested but no CUDA device is available here")
    return arch


def init_taichi(arch: str = "auto", precision: str = "f64", threads: int | None = None,
                debug: bool = False, force: bool = False) -> str:
    """Initialise Taichi once for (arch, precision); returns the concrete arch.

    Calling again with the same settings is a no-op; other settings reset Taichi (every
    existing field and kernel is then invalid).
    """
    if precision not in PRECISIONS:
        raise BackendError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    concrete = resolve_arch(arch)
    if threads is None and os.environ.get("TAICHI_SHOCK_THREADS"):
        raw = os.environ["TAICHI_SHOCK_THREADS"]
        try:
            threads = int(raw)
        except ValueError:
            raise BackendError(f"TAICHI_SHOCK_THREADS must be an integer >= 1, got {raw!r}") \
                from None
        if threads < 1:
            raise BackendError(f"TAICHI_SHOCK_THREADS must be an integer >= 1, got {raw!r}")
    if threads is not None and int(threads) < 1:
        raise BackendError(f"threads must be >= 1 (CPU threads), got {threads}")
    key = {"arch": concrete, "precision": precision, "threads": threads, "debug": debug}
    if _current == key and not force:
        return concrete
    if _current:
        ti.reset()
    fp = ti.f64 if precision == "f64" else ti.f32
    kwargs = dict(arch=getattr(ti, concrete), default_fp=fp, default_ip=ti.i32,
                  debug=debug, log_level=ti.WARN, offline_cache=True)
    if threads is not None and concrete == "cpu":
        kwargs["cpu_max_num_threads"] = int(threads)
    if concrete == "cuda":
        # a share of the card; parallel test workers (pytest-xdist) split it between them
        workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1))
        kwargs["device_memory_fraction"] = 0.8 / workers
    # ti.init prints "[Taichi] Starting on arch=..." on stdout: on stderr it cannot spoil
    # the commands' machine-readable stdout (--json)
    with contextlib.redirect_stdout(sys.stderr):
        ti.init(**kwargs)
    _current.clear()
    _current.update(key)
    return concrete


def current() -> dict[str, object]:
    """Settings of the live Taichi runtime ({} before init)."""
    return dict(_current)


def runtime_on_cpu() -> bool:
    """True when the live Taichi runtime runs on the CPU (serial kernels are cheap there;
    on a GPU the callers take a parallel or host path instead)."""
    return ti.lang.impl.current_cfg().arch == ti.cpu


def dtype_of(precision: str):
    return ti.f64 if precision == "f64" else ti.f32
