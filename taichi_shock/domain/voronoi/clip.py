"""One Voronoi cell by clipping, as Taichi functions: the per-particle work of the Taichi backend.

Each particle's cell is built on its own, the way "meshless" GPU Voronoi codes do it
(:func:`build_cell`; the kernels that run it over the particles, and the backend class, are
:mod:`taichi_shock.domain.voronoi.taichi_cells`):

1. Start from a box: the walls on a non-periodic axis, and on a periodic axis the two planes
   at +-L/2 around the particle (the bisectors with its own periodic images, so those images
   need not be visited).
2. Take neighbours nearest first from a uniform cell grid built over the given positions,
   about 3 points per grid cell (periodic images across y and z come from the grid's wrap):
   first those of the 3x3x3 block around the particle that lie within ``first_radius`` mean
   spacings, then the rest of the block if the cell is still large, then ring of grid cells
   by ring of grid cells, and clip the cell with each bisector plane.
3. Stop once the next neighbour lies beyond twice the cell's farthest vertex (the security
   radius): its bisector, and every later one, cannot touch the cell any more.
4. Take the volume from the planes and vertices (face fans from each face's foot, summed
   edge by edge, see the end of :func:`build_cell`), in f64.

The cell is stored in the dual form: a list of planes and a list of triangles of plane
indices, one per cell vertex (three planes meet there), with the vertex position cached.
Clipping by a plane removes the triangles whose vertex lies beyond it, and fans the boundary
of the removed patch (one closed cycle of directed edges) to the new plane. A table from each
directed edge (plane a -> plane b) to its triangle gives the kept triangle across each boundary
edge, and the new vertex on that edge is interpolated between the removed and the kept vertex
from their signed distances to the plane, as Voro++ does (cheaper than intersecting three
planes, and never ill-conditioned). All storage per cell is of fixed size (``max_planes``,
``max_triangles``, ``max_candidates``); a cell that
would overflow, whose neighbour search ends before the security radius, whose removed patch
is not one disc (numerical trouble), or whose volume is not positive gets a non-zero status.
Those particles are recomputed with four times larger storage and a wider search, and any
still failing are taken from the host backend (Voro++): a particle never gets a wrong volume
silently. The sum of all volumes is checked against the domain volume as a final guard.

Degeneracy (exact lattices, co-spherical neighbours, four or more planes through a vertex):
a vertex counts as beyond a plane only when it lies more than ``tol`` (relative to the grid
spacing) past it; a plane that touches the cell only within that tolerance is skipped. The
volume error this allows is of order tol^2 to tol^3 of the cell volume. Zero-length edges that
degeneracy leaves are harmless to the volume sum.

Precision: positions are converted to f64 on the host and every kernel quantity is f64,
whatever the scene precision (``default_fp``) Taichi was initialised with.
"""

import taichi as ti

F64 = ti.f64
I32 = ti.i32

# status codes per particle (0 = ok)
OK = 0
PLANE_OVERFLOW = 1
TRIANGLE_OVERFLOW = 2
CANDIDATE_OVERFLOW = 3  # reserved: a full first-block buffer clips at once instead
NOT_CONVERGED = 4
TOPOLOGY = 5
DEGENERATE = 6  # reserved: new vertices are interpolated along edges, never from 3 planes
NONPOSITIVE = 7
STATUS_NAMES = {OK: "ok", PLANE_OVERFLOW: "plane overflow", TRIANGLE_OVERFLOW: "triangle overflow",
                CANDIDATE_OVERFLOW: "candidate overflow", NOT_CONVERGED: "search not converged",
                TOPOLOGY: "topology", DEGENERATE: "degenerate", NONPOSITIVE: "non-positive volume"}

INF = 1.0e300
"""Stands in for infinity in the kernels (a distance no cell reaches)."""

# layout of the float (fp) and int (ip) parameter arrays passed to the kernel
_FP = dict(x0=0, y0=1, z0=2, hx=3, hy=4, hz=5, lx=6, ly=7, lz=8,
           bx0=9, bx1=10, by0=11, by1=12, bz0=13, bz1=14, tol=15, box=16, r1sq=17)
# corners of the starting box: (x side, y side, z side, orientation sign)
_CORNERS = [(c & 1, (c >> 1) & 1, (c >> 2) & 1,
             (2 * (c & 1) - 1) * (2 * ((c >> 1) & 1) - 1) * (2 * ((c >> 2) & 1) - 1))
            for c in range(8)]
_IP = dict(gx=0, gy=1, gz=2, px=3, py=4, pz=5, kmax=6, subset=7, first_block=8)


@ti.func
def _cross(a, b):
    return ti.Vector([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                      a[0] * b[1] - a[1] * b[0]], dt=F64)


@ti.func
def _plane(planes: ti.template(), b, k):
    """Plane k of slot b as (nx, ny, nz, d): the half-space n.x <= d."""
    return ti.Vector([planes[b, k, 0], planes[b, k, 1], planes[b, k, 2], planes[b, k, 3]],
                     dt=F64)


@ti.func
def _gap(lo, h):
    """Distance along one axis from 0 to the interval [lo, lo + h]."""
    return ti.max(ti.max(lo, -(lo + h)), 0.0)


@ti.func
def _clip(b, nrm, dd, tolp, n_tris, n_planes, r2max, planes: ti.template(),
          tris: ti.template(), verts: ti.template(), edges: ti.template(),
          nxt: ti.template(), rml: ti.template(), etri: ti.template(), nv: ti.template()):
    """Clip cell slot b by the half-space nrm.x <= dd.

    A vertex is removed when it lies more than ``tolp`` beyond the plane. Each new vertex
    lies on a cell edge that crosses the plane, between the edge's removed end and its
    kept end (the triangles on either side of a boundary edge of the removed patch, found
    through the directed-edge table ``etri``); it is interpolated from the two ends' signed
    distances, as Voro++ does, rather than intersected from three planes.

    Returns (n_tris, n_planes, status, r2max, clipped) as an f64 5-vector.
    """
    max_p = planes.shape[1]
    max_t = tris.shape[1]
    max_e = edges.shape[1] - 1  # and a spare row, where non-boundary edges are written
    st = 0
    clipped = 0
    n_rm = 0
    kept_r2 = ti.cast(0.0, F64)  # farthest kept vertex (the new farthest is this or a new one)
    # Branch-free (which vertices lie beyond is too irregular to predict): every vertex is
    # written to the next free row of the removed list and only a removed one advances it.
    for t in range(n_tris):
        s = nrm[0] * verts[b, t, 0] + nrm[1] * verts[b, t, 1] + nrm[2] * verts[b, t, 2] - dd
        verts[b, t, 4] = s
        out = s > tolp
        rml[b, n_rm] = t
        n_rm += ti.select(out, 1, 0)
        kept_r2 = ti.max(kept_r2, ti.select(out, 0.0, verts[b, t, 3]))
    if n_rm > 0:
        clipped = 1
        if n_planes >= max_p:
            st = PLANE_OVERFLOW
        else:
            # boundary of the removed patch: the edges of its triangles whose twin triangle
            # is kept, and the new vertex on each. Branch-free as above: every edge and its
            # vertex go to the next free row (the spare one once max_e are taken), and only a
            # boundary edge advances it.
            n_e = 0
            for u in range(n_rm):
                tu = rml[b, u]
                for e in ti.static(range(3)):
                    ea = tris[b, tu, e]
                    eb = tris[b, tu, (e + 1) % 3]
                    tk = ti.cast(etri[b, eb * max_p + ea], I32)
                    dk = verts[b, tk, 4]
                    row = ti.min(n_e, max_e)
                    edges[b, row, 0] = ea
                    edges[b, row, 1] = eb
                    # on a boundary edge dr > tolp >= dk; a kept end that lies beyond the plane
                    # (within the tolerance) is taken itself
                    dr = verts[b, tu, 4]
                    w = ti.min(ti.max(dk / (dk - dr), 0.0), 1.0)
                    r2 = ti.cast(0.0, F64)
                    for q in ti.static(range(3)):
                        c = verts[b, tk, q] + w * (verts[b, tu, q] - verts[b, tk, q])
                        nv[b, row, q] = c
                        r2 += c * c
                    nv[b, row, 3] = r2
                    n_e += ti.select(dk <= tolp, 1, 0)
            if n_e > max_e or n_tris - n_rm + n_e > max_t:
                st = TRIANGLE_OVERFLOW
            elif n_e < 3:
                st = TOPOLOGY
            else:
                # the boundary must be a single simple cycle
                for e in range(n_e):
                    ea = edges[b, e, 0]
                    if nxt[b, ea] != -1:
                        st = TOPOLOGY
                    nxt[b, ea] = edges[b, e, 1]
                start = edges[b, 0, 0]
                cur = start
                steps = 0
                while steps <= n_e:
                    cur = nxt[b, cur]
                    steps += 1
                    if cur == start or cur < 0:
                        break
                if cur != start or steps != n_e:
                    st = TOPOLOGY
                for e in range(n_e):
                    nxt[b, edges[b, e, 0]] = -1
            if st == 0:
                newp = n_planes
                planes[b, newp, 0] = nrm[0]
                planes[b, newp, 1] = nrm[1]
                planes[b, newp, 2] = nrm[2]
                planes[b, newp, 3] = dd
                n_planes += 1
                # new triangles go into the removed slots first, then past the end
                m = n_tris - n_rm + n_e
                for e in range(n_e):
                    j = n_tris + e - n_rm
                    if e < n_rm:
                        j = rml[b, e]
                    ea = edges[b, e, 0]
                    eb = edges[b, e, 1]
                    tris[b, j, 0] = ea
                    tris[b, j, 1] = eb
                    tris[b, j, 2] = newp
                    etri[b, ea * max_p + eb] = ti.cast(j, ti.i16)
                    etri[b, eb * max_p + newp] = ti.cast(j, ti.i16)
                    etri[b, newp * max_p + ea] = ti.cast(j, ti.i16)
                    for q in ti.static(range(4)):
                        verts[b, j, q] = nv[b, e, q]
                    kept_r2 = ti.max(kept_r2, nv[b, e, 3])
                # fewer new than removed: move triangles from the top into the holes below m
                if n_e < n_rm:
                    for u in range(n_e, n_rm):
                        tris[b, rml[b, u], 0] = -1
                    top = n_tris - 1
                    for u in range(n_e, n_rm):
                        hs = rml[b, u]
                        if hs < m:
                            while tris[b, top, 0] == -1:
                                top -= 1
                            for q in ti.static(range(3)):
                                tris[b, hs, q] = tris[b, top, q]
                            for q in ti.static(range(4)):
                                verts[b, hs, q] = verts[b, top, q]
                            for q in ti.static(range(3)):
                                etri[b, tris[b, hs, q] * max_p + tris[b, hs, (q + 1) % 3]] = \
                                    ti.cast(hs, ti.i16)
                            tris[b, top, 0] = -1
                            top -= 1
                n_tris = m
                r2max = kept_r2
    return ti.Vector([n_tris, n_planes, st, r2max, clipped], dt=F64)


@ti.func
def build_cell(i, b, pos: ti.template(), cell_start: ti.template(), fp: ti.template(),
          ip: ti.template(), planes: ti.template(), tris: ti.template(),
          verts: ti.template(), cand: ti.template(), edges: ti.template(),
          nxt: ti.template(), rml: ti.template(), etri: ti.template(), nv: ti.template()):
    """Voronoi cell of particle i in scratch slot b.

    Returns (volume, status, buffered, tested, clipped, rings) as an f64 6-vector.
    """
    max_p = planes.shape[1]
    max_k = cand.shape[1]
    p = ti.Vector([pos[i, 0], pos[i, 1], pos[i, 2]], dt=F64)
    org = ti.Vector([fp[0], fp[1], fp[2]], dt=F64)
    hh = ti.Vector([fp[3], fp[4], fp[5]], dt=F64)
    ll = ti.Vector([fp[6], fp[7], fp[8]], dt=F64)
    blo = ti.Vector([fp[9], fp[11], fp[13]], dt=F64)
    bhi = ti.Vector([fp[10], fp[12], fp[14]], dt=F64)
    tol = fp[15]
    gg = ti.Vector([ip[0], ip[1], ip[2]])
    per = ti.Vector([ip[3], ip[4], ip[5]])
    kmax = ip[6]
    st = 0

    # ---- starting box, relative to the site -------------------------------------------
    # a plane of the starting box is "artificial" when it is neither a wall nor the
    # bisector with the particle's own periodic image; a final cell still touching one
    # is not converged (retried without the artificial box).
    lo = blo - p
    hi = bhi - p
    hbox = fp[16]
    art = 0
    for a in ti.static(range(3)):
        if per[a] != 0:
            lo[a] = -0.5 * ll[a]
            hi[a] = 0.5 * ll[a]
        if lo[a] < -hbox:
            lo[a] = -hbox
            art |= 1 << (2 * a)
        if hi[a] > hbox:
            hi[a] = hbox
            art |= 1 << (2 * a + 1)
    for a in ti.static(range(3)):
        for q in ti.static(range(4)):
            planes[b, 2 * a, q] = 0.0
            planes[b, 2 * a + 1, q] = 0.0
        planes[b, 2 * a, a] = -1.0
        planes[b, 2 * a, 3] = -lo[a]
        planes[b, 2 * a + 1, a] = 1.0
        planes[b, 2 * a + 1, 3] = hi[a]
    n_planes = 6
    r2max = ti.cast(0.0, F64)  # explicit f64: default_fp may be f32
    for c in ti.static(range(8)):
        sx = ti.static(_CORNERS[c][0])
        sy = ti.static(_CORNERS[c][1])
        sz = ti.static(_CORNERS[c][2])
        tris[b, c, 0] = sx
        if ti.static(_CORNERS[c][3] > 0):
            tris[b, c, 1] = 2 + sy
            tris[b, c, 2] = 4 + sz
        else:
            tris[b, c, 1] = 4 + sz
            tris[b, c, 2] = 2 + sy
        v = ti.Vector([lo[0] if ti.static(sx == 0) else hi[0],
                       lo[1] if ti.static(sy == 0) else hi[1],
                       lo[2] if ti.static(sz == 0) else hi[2]], dt=F64)
        verts[b, c, 0] = v[0]
        verts[b, c, 1] = v[1]
        verts[b, c, 2] = v[2]
        verts[b, c, 3] = v.dot(v)
        r2max = ti.max(r2max, v.dot(v))
    n_tris = 8
    for t in range(8):
        for q in ti.static(range(3)):
            etri[b, tris[b, t, q] * max_p + tris[b, t, (q + 1) % 3]] = ti.cast(t, ti.i16)

    # ---- home grid cell ------------------------------------------------------------------
    home = ti.Vector([0, 0, 0])
    for a in ti.static(range(3)):
        home[a] = ti.min(ti.max(int(ti.floor((p[a] - org[a]) / hh[a])), 0), gg[a] - 1)

    n_cand = 0
    n_buf = 0
    n_test = 0
    n_clip = 0
    done = 0
    ring = 1
    rad = ip[8]  # radius (in grid cells) of the block visited so far
    # Block 1 is first scanned for the points within r1 of the site only (about the final
    # security radius of a cell of average size): fewer points to buffer and select from.
    # If the security sphere is still larger than r1 afterwards and block 1 had points
    # beyond r1, block 1 is scanned again for those (mode 1, buffered and selected as well)
    # before the rings grow; mode 2: later rings (streamed).
    r1sq = fp[17]
    mode = 0
    n_far = 0
    while ring <= kmax and done == 0 and st == 0:
        # ---- ring `ring` of grid cells (ring 1: the whole 3x3x3 block) ------------------
        # Block 1's points within the security sphere are buffered, then clipped nearest
        # first; later rings are streamed (the cell is nearly final by then). Clipping with
        # any subset of the neighbours gives a superset of the cell, so the order only costs
        # time, never correctness; a point farther than twice the farthest vertex can never
        # cut the cell (that vertex only comes closer) and is dropped for good.
        n_cand = 0
        # slabs, rows and cells wholly beyond the security sphere are skipped as early as
        # possible (distance from the site to the grid cell's box, unwrapped coordinates)
        for dx in range(-rad, rad + 1):
            gx = _gap(org[0] + (home[0] + dx) * hh[0] - p[0], hh[0])
            if gx * gx <= 4.0 * r2max:
                for dy in range(-rad, rad + 1):
                    gy = _gap(org[1] + (home[1] + dy) * hh[1] - p[1], hh[1])
                    # inside the ring only its two z faces are new
                    dz_step = 1
                    if ring > 1 and ti.abs(dx) < rad and ti.abs(dy) < rad:
                        dz_step = 2 * rad
                    dz = -rad
                    while dz <= rad and gx * gx + gy * gy <= 4.0 * r2max:
                        gz = _gap(org[2] + (home[2] + dz) * hh[2] - p[2], hh[2])
                        valid = 1
                        if gx * gx + gy * gy + gz * gz > 4.0 * r2max:
                            valid = 0
                        jc = home + ti.Vector([dx, dy, dz])
                        shift = ti.Vector([0.0, 0.0, 0.0], dt=F64)
                        for a in ti.static(range(3)):
                            if per[a] != 0:
                                # wrap by repeated add/subtract (no integer division)
                                w = 0
                                while jc[a] < 0:
                                    jc[a] += gg[a]
                                    w -= 1
                                while jc[a] >= gg[a]:
                                    jc[a] -= gg[a]
                                    w += 1
                                shift[a] = w * ll[a]
                            elif jc[a] < 0 or jc[a] >= gg[a]:
                                valid = 0
                        if valid == 1:
                            cid = (jc[0] * gg[1] + jc[1]) * gg[2] + jc[2]
                            for s in range(cell_start[cid], cell_start[cid + 1]):
                                if s != i and st == 0:
                                    r = ti.Vector([pos[s, 0], pos[s, 1], pos[s, 2]],
                                                  dt=F64) + shift - p
                                    r2 = r.dot(r)
                                    near = r2 <= r1sq
                                    inside = r2 <= 4.0 * r2max
                                    if mode <= 1 and n_cand < max_k:
                                        # block 1, buffered: branch-free as in _clip, the
                                        # point written to the next free row and kept there
                                        # when it is one of this pass's (mode 0: within r1,
                                        # mode 1: beyond it) inside the security sphere
                                        keep = inside and near
                                        if mode == 1:
                                            keep = inside and not near
                                        cand[b, n_cand, 0] = r[0]
                                        cand[b, n_cand, 1] = r[1]
                                        cand[b, n_cand, 2] = r[2]
                                        cand[b, n_cand, 3] = r2
                                        n_cand += ti.select(keep, 1, 0)
                                        n_far += ti.select(mode == 0 and not near, 1, 0)
                                    elif mode == 0 and not near:
                                        n_far += 1
                                    elif inside and (mode != 1 or not near):
                                        # later rings (or a full buffer): clip at once
                                        n_test += 1
                                        res = _clip(b, r, 0.5 * r2, tol * ti.sqrt(r2),
                                                    n_tris, n_planes, r2max, planes, tris,
                                                    verts, edges, nxt, rml, etri, nv)
                                        n_tris = int(res[0])
                                        n_planes = int(res[1])
                                        st = int(res[2])
                                        r2max = res[3]
                                        n_clip += int(res[4])
                        dz += dz_step
        # nearest first by repeated selection of the minimum (cheaper than sorting: only the
        # ~15-20 that pass the security test are picked)
        n_buf += n_cand
        if st == 0 and mode <= 1:
            picking = 1
            while picking == 1 and st == 0:
                best = -1
                best_r2 = 4.0 * r2max
                for h in range(n_cand):
                    if cand[b, h, 3] <= best_r2:
                        best_r2 = cand[b, h, 3]
                        best = h
                if best < 0:
                    picking = 0
                else:
                    r2 = best_r2
                    cand[b, best, 3] = INF
                    n_test += 1
                    r = ti.Vector([cand[b, best, 0], cand[b, best, 1], cand[b, best, 2]],
                                  dt=F64)
                    res = _clip(b, r, 0.5 * r2, tol * ti.sqrt(r2), n_tris, n_planes, r2max,
                                planes, tris, verts, edges, nxt, rml, etri, nv)
                    n_tris = int(res[0])
                    n_planes = int(res[1])
                    st = int(res[2])
                    r2max = res[3]
                    n_clip += int(res[4])

        if mode == 0 and n_far > 0 and 4.0 * r2max > r1sq:
            mode = 1  # block 1 again, for its points beyond r1
            continue
        mode = 2
        # ---- every point inside the visited block of grid cells has been considered -------
        # Done when the security sphere (radius twice the farthest vertex) is inside the
        # block, or, finer, when every vertex's ball B(v, |v|) is (a point can cut the cell
        # only if it is closer to some vertex than the site is).
        guar = ti.cast(INF, F64)
        rlo = ti.Vector([-INF, -INF, -INF], dt=F64)
        rhi = ti.Vector([INF, INF, INF], dt=F64)
        for a in ti.static(range(3)):
            cl = org[a] + (home[a] - rad) * hh[a]
            ch = org[a] + (home[a] + 1 + rad) * hh[a]
            if per[a] != 0 or cl > blo[a]:
                rlo[a] = cl - p[a]
            if per[a] != 0 or ch < bhi[a]:
                rhi[a] = ch - p[a]
            guar = ti.min(guar, ti.min(-rlo[a], rhi[a]))
        if st == 0:
            if guar >= 1.0e150 or 4.0 * r2max < guar * guar:
                done = 1
            else:
                inside = 1
                for t in range(n_tris):
                    rv = ti.sqrt(verts[b, t, 3])
                    for a in ti.static(range(3)):
                        if verts[b, t, a] - rv < rlo[a] or verts[b, t, a] + rv > rhi[a]:
                            inside = 0
                if inside == 1:
                    done = 1
        ring += 1
        rad += 1
    if done == 0 and st == 0:
        st = NOT_CONVERGED

    # ---- volume: face fans from each face's foot -------------------------------------------
    # V = 1/6 sum over faces f, over the edges (u, w) of f in order, of p_f . (u x w), with
    # p_f the foot of the site on f (any point of f would do; the site is the origin). An
    # edge is shared by two faces a and b, which run along it in opposite directions, so it
    # gives (p_a - p_b) . (u x w) once (up to the overall sign). In the dual form the edge
    # is the pair of triangles with the directed edges a -> b and b -> a (``etri``); it is
    # counted from the one with a < b. A cell still touching an artificial plane of the
    # starting box is not converged.
    acc = ti.cast(0.0, F64)
    if st == 0:
        for k in range(n_planes):
            e4 = _plane(planes, b, k)
            sc = e4[3] / e4.xyz.dot(e4.xyz)
            for q in ti.static(range(3)):
                planes[b, k, 4 + q] = e4[q] * sc
        for t in range(n_tris):
            u = ti.Vector([verts[b, t, 0], verts[b, t, 1], verts[b, t, 2]], dt=F64)
            for q in ti.static(range(3)):
                ka = tris[b, t, q]
                kb = tris[b, t, (q + 1) % 3]
                if ka < 6 and (art >> ka) & 1:
                    st = NOT_CONVERGED
                if ka < kb:
                    t2 = ti.cast(etri[b, kb * max_p + ka], I32)
                    w = ti.Vector([verts[b, t2, 0], verts[b, t2, 1], verts[b, t2, 2]], dt=F64)
                    dp = ti.Vector([planes[b, ka, 4] - planes[b, kb, 4],
                                    planes[b, ka, 5] - planes[b, kb, 5],
                                    planes[b, ka, 6] - planes[b, kb, 6]], dt=F64)
                    acc += dp.dot(_cross(u, w))
        acc = -acc / 6.0  # the orientation of the starting triangles makes the sum negative
        if st == 0 and not acc > 0.0:
            st = NONPOSITIVE
    return ti.Vector([acc, st, n_buf, n_test, n_clip, ring], dt=F64)
