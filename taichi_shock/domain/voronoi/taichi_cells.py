"""The Taichi Voronoi backend (CPU and CUDA): every particle's cell clipped on its own, in kernels.

:class:`TaichiVoronoi` sorts the points into a uniform search grid, runs
:func:`~taichi_shock.domain.voronoi.clip.build_cell` for each particle asked for (one cell per
thread), retries the failed cells with larger storage and takes any still failing from the
host backend (Voro++), so a particle never gets a wrong volume silently; the sum of all
volumes is checked against the domain volume as a final guard. :func:`auto_backend` picks it
where it passes its self-check against the host.

Threads (CPU): a loop iteration builds a run of consecutive cells in one of a few scratch
slots, taken with an atomic test-and-set; the runs are visited in a scattered order, because
the CPU backend gives each thread a contiguous range of iterations and the costly cells (a
dilute region) are contiguous in the grid order. On CUDA every iteration has its own slot.
"""

import math
import time

import numpy as np
import taichi as ti

from taichi_shock.domain.voronoi.backends import Bounds, check_walls, wrap_into
from taichi_shock.domain.voronoi.clip import F64, I32, INF, OK, STATUS_NAMES, build_cell
from taichi_shock.domain.voronoi.host import HostVoronoi
from taichi_shock.engine.backend import runtime_on_cpu

_CPU_BLOCK = 512  # measured: 512 workers ran on one thread, 1024 on two


@ti.kernel
def _cells_kernel(pos: ti.types.ndarray(dtype=F64, ndim=2),
                  cell_start: ti.types.ndarray(dtype=I32, ndim=1),
                  subset: ti.types.ndarray(dtype=I32, ndim=1),
                  count: I32, nw: I32, chunk: I32, stride: ti.i64,
                  fp: ti.types.ndarray(dtype=F64, ndim=1),
                  ip: ti.types.ndarray(dtype=I32, ndim=1),
                  planes: ti.template(), tris: ti.template(), verts: ti.template(),
                  cand: ti.template(), edges: ti.template(), nxt: ti.template(),
                  rml: ti.template(), etri: ti.template(), nv: ti.template(),
                  busy: ti.template(), pooled: ti.template(),
                  vol: ti.types.ndarray(dtype=F64, ndim=1),
                  status: ti.types.ndarray(dtype=I32, ndim=1),
                  diag: ti.types.ndarray(dtype=I32, ndim=2)):
    for b in range(nw):
        # iteration b builds a contiguous run of cells (cache friendly) in one scratch slot:
        # slot b, or (pooled, on the CPU) any free slot of a few, taken with an atomic
        # test-and-set and given back at the end, so that many short iterations balance
        # the threads' load without one slot per iteration. The runs go in a scattered order
        # (``stride`` coprime to nw): the CPU backend hands each thread a contiguous range
        # of iterations, and the costly cells (the dilute region, large cells with many
        # neighbours) are contiguous too.
        run = ti.cast((ti.cast(b, ti.i64) * stride) % nw, I32)
        slot = b
        if ti.static(pooled):
            ns = busy.shape[0]
            k = (b // _CPU_BLOCK) % ns  # the block's previous slot: free, and warm
            slot = -1
            while slot < 0:
                if ti.atomic_or(busy[k], 1) == 0:
                    slot = k
                else:
                    k = (k + 1) % ns
        for kc0 in range(chunk):
            it = run * chunk + kc0
            if it < count:
                i = it
                if ip[7] != 0:
                    i = subset[it]
                res = build_cell(i, slot, pos, cell_start, fp, ip, planes, tris, verts, cand,
                            edges, nxt, rml, etri, nv)
                vol[i] = res[0]
                status[i] = int(res[1])
                for q in ti.static(range(4)):
                    diag[i, q] = int(res[2 + q])
        if ti.static(pooled):
            ti.atomic_and(busy[slot], 0)


@ti.kernel
def _grid_kernel(p: ti.types.ndarray(dtype=F64, ndim=2), org: ti.types.vector(3, F64),
                 h: ti.types.vector(3, F64), g: ti.types.vector(3, I32),
                 cell_of: ti.types.ndarray(dtype=I32, ndim=1),
                 start: ti.types.ndarray(dtype=I32, ndim=1),
                 fill: ti.types.ndarray(dtype=I32, ndim=1),
                 order: ti.types.ndarray(dtype=I32, ndim=1),
                 out: ti.types.ndarray(dtype=F64, ndim=2)):
    """Counting sort of the points into the uniform grid, stable (ties in point order, as
    NumPy's stable argsort): start[c] = first sorted slot of cell c (ncell + 1 entries),
    order[k] = point in sorted slot k, out[k] = its position. Serial: one pass to bin, one
    prefix sum, one pass to place (~1 ms for 1.5e5 points, no host round trips)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        ncell = g[0] * g[1] * g[2]
        for c in range(ncell + 1):
            fill[c] = 0
        for i in range(p.shape[0]):
            ix = ti.min(ti.max(ti.cast(ti.floor((p[i, 0] - org[0]) / h[0]), I32), 0), g[0] - 1)
            iy = ti.min(ti.max(ti.cast(ti.floor((p[i, 1] - org[1]) / h[1]), I32), 0), g[1] - 1)
            iz = ti.min(ti.max(ti.cast(ti.floor((p[i, 2] - org[2]) / h[2]), I32), 0), g[2] - 1)
            c = (ix * g[1] + iy) * g[2] + iz
            cell_of[i] = c
            fill[c] += 1
        acc = 0
        for c in range(ncell):
            start[c] = acc
            acc += fill[c]
            fill[c] = 0
        start[ncell] = acc
        for i in range(p.shape[0]):
            c = cell_of[i]
            k = start[c] + fill[c]
            fill[c] += 1
            order[k] = i
            for a in ti.static(range(3)):
                out[k, a] = p[i, a]


def _scatter_stride(n: int) -> int:
    """A stride coprime to n near n / golden ratio: b -> b * stride mod n visits 0..n-1 in a
    well-spread order."""
    s = max(1, int(round(n * 0.6180339887)))
    while math.gcd(s, n) != 1:
        s += 1
    return s


class _Scratch:
    """Per-worker storage for one batch of cells (device resident).

    Taichi fields, not ndarrays: their shapes are compile-time constants and their addresses
    need no per-access lookup, which made the kernel about 19 % faster on the CPU. The kernel
    is compiled once per scratch (fields are template arguments), so scratches are shared by
    every backend instance (:func:`_scratch`) and their worker count does not depend on the
    number of cells asked for.
    """

    LAYOUTS = ("slot", "interleaved")
    """``slot``: each slot's storage contiguous (a CPU thread's cell stays in its own cache
    lines); ``interleaved``: the slot index fastest, so that the threads of a GPU warp that
    touch the same entry of their own cells touch neighbouring addresses."""

    def __init__(self, batch: int, max_planes: int, max_triangles: int, max_candidates: int,
                 layout: str = "slot"):
        if layout not in self.LAYOUTS:
            raise ValueError(f"scratch layout must be one of {self.LAYOUTS}, got {layout!r}")
        self.shape = (batch, max_planes, max_triangles, max_candidates)
        self.layout = layout
        fb = ti.FieldsBuilder()

        def place(field, *rest):
            """``field`` of shape (batch, *rest) in this layout."""
            if layout == "slot" or not rest:
                axes = (ti.i, ti.ij, ti.ijk)[len(rest)]
                fb.dense(axes, (batch, *rest)).place(field)
            else:
                node = fb
                for axis, size in zip((ti.j, ti.k), rest, strict=False):
                    node = node.dense(axis, size)
                node.dense(ti.i, batch).place(field)

        self.planes = ti.field(F64)
        self.tris = ti.field(I32)
        self.verts = ti.field(F64)
        self.cand = ti.field(F64)
        self.edges = ti.field(I32)
        self.nxt = ti.field(I32)  # -1 everywhere; each clip leaves it so
        self.busy = ti.field(I32)  # slot taken (pooled slots)
        self.rml = ti.field(I32)
        self.etri = ti.field(ti.i16)  # triangle of each directed edge (plane a -> b)
        self.nv = ti.field(F64)
        # per plane: n (3), d, foot of the site (3), and one unused slot that keeps each
        # plane on one 64-byte line
        place(self.planes, max_planes, 8)
        place(self.tris, max_triangles, 3)
        place(self.verts, max_triangles, 5)
        place(self.cand, max_candidates, 4)
        place(self.edges, max_triangles, 2)
        place(self.nxt, max_planes)
        place(self.busy)
        place(self.rml, max_triangles)
        place(self.etri, max_planes * max_planes)
        place(self.nv, max_triangles, 4)
        self._tree = fb.finalize()
        self.nxt.fill(-1)

    def destroy(self) -> None:
        self._tree.destroy()


_SCRATCH: dict[tuple, _Scratch] = {}


def _scratch(batch: int, p: int, t: int, k: int, layout: str = "slot") -> _Scratch:
    """The shared scratch for this runtime, these sizes and layout (at most four kept)."""
    key = (_runtime_id(), batch, p, t, k, layout)
    if key not in _SCRATCH:
        stale = [old for old in _SCRATCH if old[0] != key[0]]
        for old in stale:
            del _SCRATCH[old]  # fields of a previous runtime: gone with it
        if len(_SCRATCH) >= 4:
            for old in list(_SCRATCH):
                _SCRATCH.pop(old).destroy()
        _SCRATCH[key] = _Scratch(batch, p, t, k, layout)
    return _SCRATCH[key]


class TaichiVoronoi:
    """Per-particle Voronoi volumes by independent cell clipping in Taichi kernels.

    Same interface as :class:`taichi_shock.domain.voronoi.host.HostVoronoi`. Taichi must already be
    initialised (``backend.init_taichi``); the arch is whatever it was initialised with.

    ``stats`` after each call: particles computed on the first pass, retried with larger
    storage, and taken from the host, and the status counts of the first pass.

    ``layout`` of the per-cell scratch (:attr:`_Scratch.LAYOUTS`): ``auto`` takes ``slot`` on
    the CPU and ``interleaved`` on a GPU; the volumes are the same bit for bit in either.
    """

    name = "taichi"
    SCRATCH_BYTES = 1 << 29  # at most 512 MiB of per-cell scratch (fewer workers if more)

    def __init__(self, max_planes: int = 64, max_triangles: int = 128,
                 max_candidates: int = 128, max_rings: int = 8,
                 points_per_cell: float = 3.0, tol: float = 1e-11,
                 start_box: float | None = 3.0, first_block: int = 1,
                 first_radius: float | None = 1.6,
                 workers: int | None = None, retry_factor: int = 4,
                 host_fallback: bool = True, check_sum: bool = True,
                 layout: str = "auto"):
        if layout not in ("auto", *_Scratch.LAYOUTS):
            raise ValueError(f"layout must be 'auto' or one of {_Scratch.LAYOUTS}, "
                             f"got {layout!r}")
        self.layout = layout
        self.max_planes = int(max_planes)
        self.max_triangles = int(max_triangles)
        self.max_candidates = int(max_candidates)
        self.max_rings = int(max_rings)
        self.points_per_cell = float(points_per_cell)
        self.tol = float(tol)
        self.start_box = start_box
        self.first_block = int(first_block)
        self.first_radius = first_radius
        self.workers = workers
        self.retry_factor = int(retry_factor)
        self.host_fallback = host_fallback
        self.check_sum = check_sum
        self.stats: dict[str, object] = {}
        self.last_status: np.ndarray | None = None
        # per particle, first pass: (points buffered, bisectors tested, clips, rings + 1)
        self.last_diag: np.ndarray | None = None

    # -- helpers ------------------------------------------------------------------------------
    RETRY_WORKERS = 64  # the retry pass sees a handful of cells; its storage is 4x larger
    CPU_RUN = 128  # most cells per loop iteration on the CPU (pooled slots)

    def _workers(self) -> int:
        """Number of scratch slots (workers); each takes a contiguous run of cells. Fixed
        per arch (not per call), so one compiled kernel serves every call."""
        if self.workers is not None:
            return max(1, int(self.workers))
        cfg = ti.lang.impl.current_cfg()
        if cfg.arch == ti.cuda:
            return 1 << 15
        # Taichi's CPU backend hands a range-for to its threads in blocks of up to _CPU_BLOCK
        # iterations (loop_config(block_dim) is not honoured there), so fewer workers than
        # that run on one thread: give every thread four blocks.
        return _CPU_BLOCK * 4 * max(1, int(cfg.cpu_max_num_threads))

    def _grid(self, p: np.ndarray, bounds: Bounds, periodic) -> tuple:
        """The uniform search grid over the points: (order, cell_start, fp, ip, the points
        in cell order); a stable counting sort (a serial kernel on the CPU, NumPy else)."""
        n = len(p)
        lengths = np.array([hi - lo for lo, hi in bounds], dtype=np.float64)
        h_target = (float(np.prod(lengths)) * self.points_per_cell / max(n, 1)) ** (1.0 / 3.0)
        g = np.maximum(1, np.floor(lengths / h_target)).astype(np.int64)
        g = np.minimum(g, 1024)
        h = lengths / g
        org = np.array([lo for lo, _ in bounds], dtype=np.float64)
        ncell = int(np.prod(g))
        if runtime_on_cpu():  # serial kernel: CPU only
            start = np.empty(ncell + 1, dtype=np.int32)
            order = np.empty(n, dtype=np.int32)
            pos = np.empty((n, 3), dtype=np.float64)
            _grid_kernel(np.ascontiguousarray(p, dtype=np.float64), ti.Vector(list(org)),
                         ti.Vector(list(h)), ti.Vector([int(x) for x in g]),
                         np.empty(n, dtype=np.int32), start,
                         np.empty(ncell + 1, dtype=np.int32), order, pos)
        else:  # the same stable sort in NumPy
            idx = np.clip(np.floor((p - org) / h).astype(np.int64), 0, g - 1)
            cid = (idx[:, 0] * g[1] + idx[:, 1]) * g[2] + idx[:, 2]
            order = np.argsort(cid, kind="stable")
            start = np.zeros(ncell + 1, dtype=np.int32)
            np.cumsum(np.bincount(cid, minlength=ncell), out=start[1:])
            pos = np.ascontiguousarray(p[order], dtype=np.float64)
        fp = np.zeros(18, dtype=np.float64)
        fp[0:3] = org
        fp[3:6] = h
        fp[6:9] = lengths
        fp[9:15] = np.array(bounds, dtype=np.float64).ravel()
        fp[15] = self.tol * float(h.min())
        spacing = (float(np.prod(lengths)) / max(n, 1)) ** (1.0 / 3.0)
        fp[16] = self.start_box * spacing if self.start_box else INF
        fp[17] = (self.first_radius * spacing) ** 2 if self.first_radius else INF
        ip = np.zeros(9, dtype=np.int32)
        ip[8] = self.first_block
        ip[0:3] = g
        ip[3:6] = [1 if x else 0 for x in periodic]
        return order, start, fp, ip, pos

    def _run(self, pos, start, subset, fp, ip, n_items, p, t, k, rings, vol, status, diag):
        ip = ip.copy()
        ip[6] = rings
        ip[7] = 1 if subset is not None else 0
        sub = subset if subset is not None else np.zeros(1, dtype=np.int32)
        slot_bytes = p * (64 + 4 + 2 * p) + t * (12 + 40 + 32 + 8 + 4) + k * 32 + 4
        pooled = self.workers is None and runtime_on_cpu()
        if pooled:  # runs of up to CPU_RUN cells, a few slots shared by all of them
            threads = max(1, int(ti.lang.impl.current_cfg().cpu_max_num_threads))
            ns = 4 * threads
            # at least two of the backend's 512-iteration blocks per thread
            chunk = max(1, min(self.CPU_RUN, n_items // (_CPU_BLOCK * 2 * threads)))
            nw = max(1, -(-n_items // chunk))
        else:  # one slot per iteration
            nw = self._workers()
            if p > self.max_planes:  # the retry pass
                nw = min(nw, self.RETRY_WORKERS)
            nw = max(1, min(nw, self.SCRATCH_BYTES // slot_bytes))
            ns = nw
            chunk = -(-n_items // nw)
        layout = self.layout
        if layout == "auto":
            layout = "slot" if runtime_on_cpu() else "interleaved"
        s = _scratch(ns, p, t, k, layout)
        stride = _scatter_stride(nw) if pooled else 1
        _cells_kernel(pos, start, sub, n_items, nw, chunk, stride, fp, ip, s.planes, s.tris,
                      s.verts, s.cand, s.edges, s.nxt, s.rml, s.etri, s.nv, s.busy, pooled,
                      vol, status, diag)

    # -- interface ----------------------------------------------------------------------------
    def volumes(self, positions: np.ndarray, bounds: Bounds,
                periodic: tuple[bool, bool, bool] = (False, True, True),
                subset: np.ndarray | None = None) -> np.ndarray:
        """Cell volumes of all positions, or of ``positions[subset]`` only (every position
        is still a generator; only the chosen cells are built)."""
        t0 = time.perf_counter()
        self.stats = {}  # this call's, set when it builds cells
        p = wrap_into(positions, bounds, periodic)
        n = len(p)
        if n == 0:
            return np.zeros(0)
        check_walls(p, bounds, periodic)
        order, start, fp, ip, pos = self._grid(p, bounds, periodic)
        vol = np.zeros(n, dtype=np.float64)
        status = np.zeros(n, dtype=np.int32)
        diag = np.zeros((n, 4), dtype=np.int32)
        sub_sorted = None
        if subset is not None:
            rank = np.empty(n, dtype=np.int64)
            rank[order] = np.arange(n)
            sub_sorted = np.ascontiguousarray(rank[np.asarray(subset, dtype=np.int64)],
                                              dtype=np.int32)
            if len(sub_sorted) == 0:
                return np.zeros(0)
        items = n if sub_sorted is None else len(sub_sorted)
        self._run(pos, start, sub_sorted, fp, ip, items, self.max_planes, self.max_triangles,
                  self.max_candidates, self.max_rings, vol, status, diag)
        self.last_diag = np.empty_like(diag)
        self.last_diag[order] = diag
        if not runtime_on_cpu():
            ti.sync()
        if sub_sorted is not None:
            return self._finish_subset(pos, bounds, periodic, start, fp, ip, sub_sorted,
                                       vol, status, diag, t0)
        first_status = status.copy()
        bad = np.flatnonzero(status != OK).astype(np.int32)
        n_retry = len(bad)
        n_host = self._retry(pos, bounds, periodic, start, fp, ip, bad, vol, status, diag)
        out = np.empty(n)
        out[order] = vol
        st_out = np.empty(n, dtype=np.int32)
        st_out[order] = first_status
        self.last_status = st_out
        codes, cnt = np.unique(first_status, return_counts=True)
        self.stats = {"n": n, "retried": n_retry, "host": n_host,
                      "first_pass_status": {STATUS_NAMES[int(c)]: int(m)
                                            for c, m in zip(codes, cnt, strict=True)},
                      "seconds": time.perf_counter() - t0}
        if self.check_sum:
            total = float(np.prod([hi - lo for lo, hi in bounds]))
            if abs(out.sum() - total) > 1e-9 * total:
                if not self.host_fallback:
                    raise RuntimeError("Taichi Voronoi volumes do not sum to the domain volume")
                self.stats["host"] = n
                out = HostVoronoi().volumes(p, bounds, periodic)
        return out

    def _retry(self, pos, bounds, periodic, start, fp, ip, bad, vol, status, diag) -> int:
        """Redo the failed cells ``bad`` (sorted indices) with larger storage and no starting
        box; the ones still failing come from the host. Returns how many came from the host."""
        if len(bad) == 0:
            return 0
        f = self.retry_factor
        fp = fp.copy()
        fp[16] = INF
        self._run(pos, start, bad, fp, ip, len(bad), self.max_planes * f,
                  self.max_triangles * f, self.max_candidates * f, self.max_rings * f, vol,
                  status, diag)
        still = bad[status[bad] != OK]
        if len(still):
            if not self.host_fallback:
                raise RuntimeError(f"{len(still)} Voronoi cells failed in the Taichi backend "
                                   f"(statuses {np.unique(status[still])})")
            vol[still] = HostVoronoi().volumes(pos, bounds, periodic, subset=still)
            status[still] = OK
        return len(still)

    def _finish_subset(self, pos, bounds, periodic, start, fp, ip, sub, vol, status, diag,
                       t0) -> np.ndarray:
        """Retry and host fallback for a subset (no volume-sum guard: not a whole domain)."""
        first = status[sub].copy()
        bad = sub[first != OK]
        n_host = self._retry(pos, bounds, periodic, start, fp, ip, bad, vol, status, diag)
        codes, cnt = np.unique(first, return_counts=True)
        self.stats = {"n": len(pos), "built": len(sub), "retried": len(bad), "host": n_host,
                      "first_pass_status": {STATUS_NAMES[int(c)]: int(m)
                                            for c, m in zip(codes, cnt, strict=True)},
                      "seconds": time.perf_counter() - t0}
        return vol[sub]


# -- choosing a backend ----------------------------------------------------------------------
_VERDICT: dict[tuple, object] = {}


def _runtime_id() -> tuple:
    """Identifies the live Taichi runtime (a re-initialisation invalidates its ndarrays).

    Holds Taichi's Python-side runtime object itself (compared by identity; ``ti.reset``
    replaces it), so that a later runtime cannot reuse its id while a cache entry keyed by it
    is alive.
    """
    impl = ti.lang.impl
    return (str(impl.current_cfg().arch), impl.get_runtime())


def self_check(backend: TaichiVoronoi, n: int = 600, seed: int = 12345,
               rtol: float = 1e-10) -> bool:
    """True when ``backend`` matches the host on a small random y/z-periodic configuration."""
    return self_check_failure(backend, n, seed, rtol) is None


def self_check_failure(backend: TaichiVoronoi, n: int = 600, seed: int = 12345,
                       rtol: float = 1e-10) -> str | None:
    """Why ``backend`` fails the self-check against the host (None: it passes)."""
    rng = np.random.default_rng(seed)
    bounds = ((-6.0, 6.0), (-3.5, 3.5), (-3.0, 3.0))
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    pts = lo + (hi - lo) * rng.random((n, 3))
    try:
        ref = HostVoronoi().volumes(pts, bounds)
        got = backend.volumes(pts, bounds)
    except Exception as exc:  # noqa: BLE001 - any failure means "not usable"
        return f"the Taichi backend raised {type(exc).__name__}: {exc}"
    err = np.abs(got - ref) / np.abs(ref)
    if not np.all(err <= rtol):
        return (f"the Taichi backend's volumes differ from Voro++'s by up to {np.max(err):.3g} "
                f"relative (allowed {rtol:g})")
    return None


def auto_backend():
    """The Taichi backend when it passes its self-check on this arch, else the host one.

    The Taichi backend is the faster one wherever it runs (see docs/performance.md), so the
    choice is its self-check; the verdict is cached per Taichi runtime (arch and init). A
    fallback is never silent: it warns with the reason, and the host backend returned
    carries it as ``fallback_reason`` (runs record it in their timings and summary).
    """
    try:
        key = _runtime_id()
    except Exception:  # noqa: BLE001 - Taichi not initialised: nothing to check
        return _fallback("Taichi is not initialised")
    if key not in _VERDICT:
        tb = TaichiVoronoi()
        try:
            why = self_check_failure(tb)
        except Exception as exc:  # noqa: BLE001
            why = f"the self-check raised {type(exc).__name__}: {exc}"
        _VERDICT.clear()
        _VERDICT[key] = tb if why is None else _fallback(why)
    elif getattr(_VERDICT[key], "fallback_reason", None):
        _warn_fallback(_VERDICT[key].fallback_reason)
    return _VERDICT[key]


def _warn_fallback(why: str) -> None:
    import warnings

    warnings.warn(f"voronoi.backend = auto: using the host backend (Voro++), slower: {why}",
                  RuntimeWarning, stacklevel=3)


def _fallback(why: str) -> HostVoronoi:
    host = HostVoronoi()
    host.fallback_reason = why
    _warn_fallback(why)
    return host
