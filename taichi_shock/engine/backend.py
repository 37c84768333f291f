"""The one place that initialises Taichi (entry points and test fixtures call it).

Never at import: ``import taichi_shock`` has no side effects on Taichi.
"""

from __future__ import annotations

import contextlib
import os
import sys

import taichi as ti

_current: dict[str, object] = {}
_after_init: list = []  # callables run after every (re)initialisation (after_init)
_affinity_before: set[int] | None = None  # the calling thread's CPUs before init pinned it


class BackendError(ValueError):
    """A bad Taichi setting (arch, precision, CPU threads or CPUs), named with its allowed
    values."""

ARCHES = ("auto", "cpu", "cuda")
PRECISIONS = ("f64", "f32")
COMPILE_MODES = ("full", "fast")
"""How Taichi compiles (``TAICHI_SHOCK_COMPILE``): ``full`` (the default) runs Taichi's own
IR optimisations before LLVM's; ``fast`` leaves them out (``advanced_optimization=False``).
On the CPU the bench engine's kernels compiled in 4.8-6.1 s instead of 30-37 s, and ran the
bench workload 0.8-1.6x as fast (medians 1.03 at 1e5 particles, 1.20 at 1e4: the difference
is below this VM's noise between processes), to the same bits; the kernels of the rest of a
step agree to rounding (``tests/test_compile_modes.py``). The test suite compiles fast
(tests/conftest.py); long runs keep full, whose kernels the offline cache keeps after the
first run."""


cuda_problem: str | None = None
"""Why the last :func:`cuda_available` said no (None: it said yes, or was not asked)."""


def cuda_available() -> bool:
    """True when Taichi can run on CUDA here (checked without initialising a runtime); when
    not, :data:`cuda_problem` says why."""
    global cuda_problem
    try:
        from taichi._lib import core as _ti_core

        if not _ti_core.with_cuda():
            cuda_problem = "Taichi reports no CUDA (a build without it, or no driver library)"
            return False
        ok = _has_cuda_device()
        cuda_problem = None if ok else (
            "TAICHI_SHOCK_NO_CUDA is set" if os.environ.get("TAICHI_SHOCK_NO_CUDA")
            else "no CUDA device (libcuda not loadable, or cuInit or the device count failed)")
        return ok
    except Exception as exc:  # pragma: no cover - depends on the wheel
        cuda_problem = f"{type(exc).__name__}: {exc}"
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


def cpu_list(raw: str) -> set[int]:
    """The CPU numbers of a Linux CPU list (``"0"``, ``"0,2"``, ``"0-3"``, ``"0-1,4"``, as
    in /proc's ``Cpus_allowed_list``); ValueError when it is not one."""
    cpus: set[int] = set()
    for part in raw.replace(" ", "").split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def parse_cpus(raw: str, name: str = "TAICHI_SHOCK_CPUS") -> tuple[int, ...]:
    """CPU numbers from a Linux CPU list (:func:`cpu_list`), sorted; each must be one this
    process may run on."""
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    try:
        cpus = cpu_list(raw)
    except ValueError:
        cpus = set()
    if not cpus:
        raise BackendError(f"{name} must be a CPU list such as '0' or '0-1' of the CPUs "
                           f"{_cpu_list(allowed)}, got {raw!r}")
    return check_cpus(cpus, name)


def check_cpus(cpus, name: str = "cpus") -> tuple[int, ...]:
    """``cpus`` as a sorted tuple, if this process may run on each of them (Linux only)."""
    if not hasattr(os, "sched_setaffinity"):
        raise BackendError(f"{name} needs Linux (os.sched_setaffinity); leave it unset here")
    allowed = os.sched_getaffinity(0) | (_affinity_before or set())
    cpus = tuple(sorted(int(c) for c in cpus))
    bad = [c for c in cpus if c not in allowed]
    if not cpus or bad:
        raise BackendError(f"{name} must name CPUs among {_cpu_list(sorted(allowed))} "
                           f"(this process's), got {list(cpus)}")
    return cpus


def _cpu_list(cpus) -> str:
    return ",".join(str(c) for c in cpus) or "(none)"


def _pin(cpus: tuple[int, ...] | None) -> None:
    """Pin the calling thread to ``cpus`` before ti.init, so that Taichi's CPU thread pool,
    created by ti.init, inherits them; ``None`` restores what an earlier pin replaced."""
    global _affinity_before
    if cpus:
        if _affinity_before is None:
            _affinity_before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
    elif _affinity_before is not None:
        os.sched_setaffinity(0, _affinity_before)
        _affinity_before = None


def compile_mode(mode: str | None = None) -> str:
    """``mode``, else the environment's ``TAICHI_SHOCK_COMPILE``, else ``full``; checked
    against :data:`COMPILE_MODES`."""
    env = mode is None
    if env:
        mode = os.environ.get("TAICHI_SHOCK_COMPILE") or "full"
    if mode not in COMPILE_MODES:
        name = "TAICHI_SHOCK_COMPILE" if env else "compile"
        raise BackendError(f"{name} must be one of {COMPILE_MODES}, got {mode!r}")
    return mode


def init_taichi(arch: str = "auto", precision: str = "f64", threads: int | None = None,
                debug: bool = False, force: bool = False, cpus=None,
                compile: str | None = None) -> str:
    """Initialise Taichi once for (arch, precision); returns the concrete arch.

    Calling again with the same settings is a no-op; other settings reset Taichi (every
    existing field and kernel is then invalid).

    ``cpus`` (or the environment's ``TAICHI_SHOCK_CPUS``, a CPU list such as ``0`` or
    ``0-1``) pins the calling thread, and with it Taichi's CPU thread pool, to those CPUs,
    and defaults ``threads`` to their number (Linux). On a VM whose idle vCPUs halt,
    each parallel loop wakes a pool thread on another vCPU; one thread pinned beside the
    calling thread hands over on its own CPU instead, which made the default scene's step
    1.4-2.2x faster on the development VM (docs/performance.md, "Simulation step
    overhead").
    The pin lasts as long as this runtime: a later init without ``cpus`` restores the
    calling thread's CPUs. Concurrent runs (``taichi-shock sweep``) keep every vCPU busy,
    so there it bought nothing (measured), and their runs are not pinned.

    ``compile`` (or ``TAICHI_SHOCK_COMPILE``): ``full`` or ``fast``, see
    :data:`COMPILE_MODES`.
    """
    if precision not in PRECISIONS:
        raise BackendError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    mode = compile_mode(compile)
    concrete = resolve_arch(arch)
    if cpus is None and os.environ.get("TAICHI_SHOCK_CPUS"):
        cpus = parse_cpus(os.environ["TAICHI_SHOCK_CPUS"])
    elif cpus is not None:
        cpus = check_cpus(cpus)
    if cpus and threads is None and not os.environ.get("TAICHI_SHOCK_THREADS"):
        threads = len(cpus)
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
    key = {"arch": concrete, "precision": precision, "threads": threads, "debug": debug,
           "cpus": cpus or None, "compile": mode}
    if _current == key and not force:
        return concrete
    if _current:
        ti.reset()
    _pin(cpus or None)
    fp = ti.f64 if precision == "f64" else ti.f32
    kwargs = dict(arch=getattr(ti, concrete), default_fp=fp, default_ip=ti.i32,
                  debug=debug, log_level=ti.WARN, offline_cache=True,
                  advanced_optimization=mode == "full")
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
    for fn in _after_init:
        fn()
    return concrete


def after_init(fn) -> None:
    """Run ``fn()`` after every initialisation of Taichi by :func:`init_taichi` (and now,
    when Taichi is initialised already): for fields the kernels read as globals, such as
    the drag's power table (:mod:`taichi_shock.physics.forces.rowe_power`), which a reset
    invalidates."""
    _after_init.append(fn)
    if _current:
        fn()


def current() -> dict[str, object]:
    """Settings of the live Taichi runtime ({} before init)."""
    return dict(_current)


def cpu_settings() -> dict[str, object]:
    """The live CPU runtime's thread count and pinned CPUs (None: not pinned), for run
    summaries; {} on a GPU or before init."""
    cfg = ti.lang.impl.current_cfg()
    if not _current or cfg.arch not in (ti.x64, ti.arm64):
        return {}
    cpus = _current.get("cpus")
    return {"cpu_threads": int(cfg.cpu_max_num_threads),
            "cpus": list(cpus) if cpus else None}


def compile_settings() -> dict[str, object]:
    """The live runtime's compile mode (:data:`COMPILE_MODES`) for run and bench summaries:
    timings taken in ``fast`` are not those of ``full``; {} before init."""
    return {"taichi_compile": _current["compile"]} if _current else {}


def runtime_on_cpu() -> bool:
    """True when the live Taichi runtime runs on the CPU (serial kernels are cheap there;
    on a GPU the callers take a parallel or host path instead)."""
    return ti.lang.impl.current_cfg().arch == ti.cpu


def dtype_of(precision: str):
    return ti.f64 if precision == "f64" else ti.f32
