"""ParticleState: the one owner of every per-particle Taichi field.

Structure of arrays, fixed capacity, an active count ``n``. Slots ``[0, n)`` are in use;
a slot in that range whose ``active`` flag is 0 is a hole left by a deletion and is
removed by :meth:`ParticleState.compact` (deterministic: order of survivors is kept).
Static parameters (material, gas) live in the configuration, never here. Nothing else
allocates per-particle fields; neighbour structures own only derived index buffers.

Units are the engine's non-dimensional units (:mod:`taichi_shock.physics.units`): every particle
has diameter 1 and mass 1, so ``force`` is also the acceleration.
"""


import numpy as np
import taichi as ti

FORCE_COMPONENTS = ("qs", "pg", "iu", "contact")
"""Names of the optional per-particle force-component fields (diagnostics)."""

VCHECK_UNSET = -1.0e30
"""``x_vcheck`` of a particle not yet seen by a Voronoi refresh: far outside every domain, so
it never counts as having been inside (a finite sentinel: kernels compile with fast math,
where NaN tests are not reliable)."""


_NP_DTYPES = {ti.f64: np.float64, ti.f32: np.float32, ti.i64: np.int64, ti.i32: np.int32}


class CapacityError(RuntimeError):
    """More particles than the state can hold; nothing was dropped."""


@ti.data_oriented
class ParticleState:
    """Per-particle fields on the Taichi device.

    Fields (all of length ``capacity``):

    - ``position``, ``velocity``, ``force``: 3-vectors (force = acceleration, m = 1)
    - ``phi_v``: Voronoi volume fraction V_p / V_i, refreshed every N steps
    - ``x_vcheck``: position at the previous Voronoi refresh (``VCHECK_UNSET`` before the
      first; the adaptive refresh compares displacements since then)
    - ``iu_history``: 2-vector, the complex inviscid-unsteady convolution J (re, im)
    - ``iu_psi``: shock surface fraction psi at the previous step (for the iu source term)
    - ``wen_yu_cache``: 2-vector (phi, (1 - phi)^-3.7) of the quasi-steady drag's last
      Wen-Yu factor; phi only changes at a Voronoi refresh, so the drag kernel recomputes the
      power only when the phi it is given differs from the cached one (phi = -1: nothing cached;
      not NaN, which comparisons under Taichi's fast math do not see).
      The entry is a pure function of its key, so it is valid wherever it moves.
    - ``pid``: unique particle id (int64), ``active``: 1 in use, 0 free
    - ``f_qs``, ``f_pg``, ``f_iu``, ``f_contact``: 3-vectors, only when
      ``force_components`` is true
    """

    def __init__(self, capacity: int, dtype=ti.f64, force_components: bool = False):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.dtype = dtype
        self.force_components = bool(force_components)
        self.position = ti.Vector.field(3, dtype, self.capacity)
        self.velocity = ti.Vector.field(3, dtype, self.capacity)
        self.force = ti.Vector.field(3, dtype, self.capacity)
        self.phi_v = ti.field(dtype, self.capacity)
        self.x_vcheck = ti.Vector.field(3, dtype, self.capacity)
        self.iu_history = ti.Vector.field(2, dtype, self.capacity)
        self.iu_psi = ti.field(dtype, self.capacity)
        self.wen_yu_cache = ti.Vector.field(2, dtype, self.capacity)
        self.pid = ti.field(ti.i64, self.capacity)
        self.active = ti.field(ti.i32, self.capacity)
        # Component fields always exist (kernels can be written once); length 1 when unused.
        comp_len = self.capacity if force_components else 1
        self.f_qs = ti.Vector.field(3, dtype, comp_len)
        self.f_pg = ti.Vector.field(3, dtype, comp_len)
        self.f_iu = ti.Vector.field(3, dtype, comp_len)
        self.f_contact = ti.Vector.field(3, dtype, comp_len)
        self.n = 0  # slots in use, [0, n)
        self.next_id = 0  # next unique particle id

    # ------------------------------------------------------------------ fields
    def per_particle_fields(self) -> dict[str, ti.Field]:
        """Every field that follows a particle when slots move (compaction, sorting)."""
        f = {
            "position": self.position,
            "velocity": self.velocity,
            "force": self.force,
            "phi_v": self.phi_v,
            "x_vcheck": self.x_vcheck,
            "iu_history": self.iu_history,
            "iu_psi": self.iu_psi,
            "wen_yu_cache": self.wen_yu_cache,
            "pid": self.pid,
            "active": self.active,
        }
        if self.force_components:
            f.update(f_qs=self.f_qs, f_pg=self.f_pg, f_iu=self.f_iu, f_contact=self.f_contact)
        return f

    @property
    def n_active(self) -> int:
        """Particles in use (slots in [0, n) with active = 1)."""
        if self.n == 0:
            return 0
        return int(self._count_active(self.n))

    @ti.kernel
    def _count_active(self, n: ti.i32) -> ti.i32:
        c = 0
        for i in range(n):
            c += self.active[i]
        return c

    # ------------------------------------------------------------------ host I/O
    def to_numpy(self, only_active: bool = True,
                 fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Copy the used slots to NumPy; with ``only_active``, holes are dropped.
        ``fields``: only these (default: every per-particle field)."""
        names = list(self.per_particle_fields()) if fields is None else list(fields)
        out = {k: self.read_slots(k) for k in names}
        if only_active:
            keep = (out["active"] if "active" in out else self.read_slots("active")) == 1
            out = {k: v[keep] for k, v in out.items()}
        return out

    def read_slots(self, name: str) -> np.ndarray:
        """Slots [0, n) of one per-particle field as a new NumPy array (holes included)."""
        f = self.per_particle_fields()[name]
        vec = isinstance(f, ti.MatrixField)
        np_dtype = _NP_DTYPES[f.dtype]
        out = np.empty((self.n, f.n) if vec else (self.n,), dtype=np_dtype)
        if self.n:
            (self._read_vec if vec else self._read_scalar)(f, self.n, out)
        return out

    def write_slots(self, name: str, values: np.ndarray) -> None:
        """Overwrite slots [0, n) of one per-particle field (e.g. phi_v after a refresh)."""
        f = self.per_particle_fields()[name]
        vec = isinstance(f, ti.MatrixField)
        values = np.ascontiguousarray(values, dtype=_NP_DTYPES[f.dtype])
        if values.shape[0] != self.n:
            raise ValueError(f"{name}: {values.shape[0]} values for {self.n} slots")
        if self.n:
            (self._write_vec if vec else self._write_scalar)(f, self.n, values)

    @ti.kernel
    def _read_scalar(self, f: ti.template(), n: ti.i32, out: ti.types.ndarray()):
        for i in range(n):
            out[i] = f[i]

    @ti.kernel
    def _read_vec(self, f: ti.template(), n: ti.i32, out: ti.types.ndarray()):
        for i in range(n):
            for c in ti.static(range(f.n)):
                out[i, c] = f[i][c]

    @ti.kernel
    def _write_scalar(self, f: ti.template(), n: ti.i32, v: ti.types.ndarray()):
        for i in range(n):
            f[i] = v[i]

    @ti.kernel
    def _write_vec(self, f: ti.template(), n: ti.i32, v: ti.types.ndarray()):
        for i in range(n):
            for c in ti.static(range(f.n)):
                f[i][c] = v[i, c]

    def load_numpy(self, arrays: dict[str, np.ndarray], next_id: int | None = None) -> None:
        """Replace the whole state by ``arrays`` (as from :meth:`to_numpy`). Missing optional
        fields (phi_v, iu_history, ...) take neutral values."""
        n = len(arrays["position"])
        if n > self.capacity:
            raise CapacityError(
                f"{n} particles exceed the capacity {self.capacity} "
                "(raise numerics.capacity_factor)")
        defaults = {
            "velocity": np.zeros((n, 3)),
            "force": np.zeros((n, 3)),
            "phi_v": np.zeros(n),
            "x_vcheck": np.full((n, 3), VCHECK_UNSET),
            "iu_history": np.zeros((n, 2)),
            "iu_psi": np.zeros(n),
            "wen_yu_cache": np.full((n, 2), -1.0),
            "pid": np.arange(n, dtype=np.int64),
            "active": np.ones(n, dtype=np.int32),
        }
        for k, f in self.per_particle_fields().items():
            src = arrays.get(k, defaults.get(k))
            if src is None:
                src = np.zeros((n, 3))
            if k == "x_vcheck":  # checkpoints of earlier versions marked unset with NaN
                src = np.where(np.isfinite(src), src, VCHECK_UNSET)
            buf = np.zeros_like(f.to_numpy())
            buf[:n] = src
            f.from_numpy(buf)
        self.n = n
        pid = arrays.get("pid")
        self.next_id = int(next_id if next_id is not None else
                           (int(pid.max()) + 1 if pid is not None and n else n))

    def add(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Append particles at slots [n, n + k); returns their new ids."""
        position = np.ascontiguousarray(position, dtype=np.float64).reshape(-1, 3)
        velocity = np.ascontiguousarray(velocity, dtype=np.float64).reshape(-1, 3)
        k = len(position)
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        if self.n + k > self.capacity:
            raise CapacityError(
                f"inserting {k} particles into {self.n} of capacity {self.capacity} "
                "would overflow (raise numerics.capacity_factor)")
        ids = np.arange(self.next_id, self.next_id + k, dtype=np.int64)
        self._add(self.n, k, position, velocity, ids)
        self.n += k
        self.next_id += k
        return ids

    @ti.kernel
    def _add(self, start: ti.i32, k: ti.i32, pos: ti.types.ndarray(), vel: ti.types.ndarray(),
             ids: ti.types.ndarray()):
        for j in range(k):
            i = start + j
            for c in ti.static(range(3)):
                self.position[i][c] = ti.cast(pos[j, c], self.dtype)  # f64 in, the state's out
                self.velocity[i][c] = ti.cast(vel[j, c], self.dtype)
                self.force[i][c] = 0.0
            self.phi_v[i] = 0.0
            self.x_vcheck[i] = ti.Vector([VCHECK_UNSET, VCHECK_UNSET, VCHECK_UNSET])
            self.iu_history[i] = ti.Vector([0.0, 0.0])
            self.iu_psi[i] = 0.0
            self.wen_yu_cache[i] = ti.Vector([-1.0, 0.0])
            self.pid[i] = ids[j]
            self.active[i] = 1

    # ------------------------------------------------------------------ slot moves
    def compact(self) -> int:
        """Remove holes, keeping the order of survivors; returns the number removed."""
        if self.n == 0:
            return 0
        new_n = int(self._compact(self.n))
        removed = self.n - new_n
        self.n = new_n
        return removed

    @ti.kernel
    def _compact(self, n: ti.i32) -> ti.i32:
        # Serial stable compaction: deterministic on every backend. O(n), called only when
        # particles were deleted (at neighbour-list rebuilds), so its cost is amortised.
        ti.loop_config(serialize=True)
        w = 0
        for i in range(n):
            if self.active[i] == 1:
                if w != i:
                    self._move(i, w)
                w += 1
        for i in range(w, n):
            self.active[i] = 0
        return w

    @ti.func
    def _move(self, src, dst):
        self.position[dst] = self.position[src]
        self.velocity[dst] = self.velocity[src]
        self.force[dst] = self.force[src]
        self.phi_v[dst] = self.phi_v[src]
        self.x_vcheck[dst] = self.x_vcheck[src]
        self.iu_history[dst] = self.iu_history[src]
        self.iu_psi[dst] = self.iu_psi[src]
        self.wen_yu_cache[dst] = self.wen_yu_cache[src]
        self.pid[dst] = self.pid[src]
        self.active[dst] = self.active[src]
        if ti.static(self.force_components):
            self.f_qs[dst] = self.f_qs[src]
            self.f_pg[dst] = self.f_pg[src]
            self.f_iu[dst] = self.f_iu[src]
            self.f_contact[dst] = self.f_contact[src]

    def permute(self, order: np.ndarray) -> None:
        """Reorder slots [0, n): new slot k holds old slot ``order[k]`` (e.g. sort by cell)."""
        order = np.asarray(order)
        if len(order) != self.n:
            raise ValueError(f"order has {len(order)} entries, state has {self.n} slots")
        for f in self.per_particle_fields().values():
            a = f.to_numpy()
            a[: self.n] = a[order]
            f.from_numpy(a)
