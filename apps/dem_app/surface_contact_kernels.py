"""numba kernels for element-shaped bodies (FEM boundary surfaces): point-to-surface contact between bodies.

Narrow phase: every surface triangle carries fixed sample points (barycentric coordinates N, each with
its reference area as weight a_p; see :func:`sample_points`). A sample point p = sum N_j x_j of body A
is tested against the surface of every other body B by its CLOSEST POINT c on B's triangles (faces,
edges and vertices alike: Ericson's Voronoi regions of a triangle) and is in contact when it lies inside
B, by the sign of (p - c) . N_feature with the feature's pseudo-normal (the face normal, the sum of the
two face normals of an edge, the angle-weighted normal of a vertex: exact for closed surfaces, Baerentzen
and Aanaes 2005). The energy of the pair is ``E_p = k_p |p - c|^2 / 2`` with ``k_p = penalty / 2 * a_p``
(two passes: every body's points against every other body's surface, half the penalty each), so

- E_p is continuous: |p - c| goes to zero where the point leaves B (also at a sharp edge or a corner of
  B), and switching the closest feature between two faces keeps the distance (no jump, no double count:
  a point has ONE closest point per body, whatever node, edge or face of B it lies on);
- its forces are its exact gradient (Danskin: c minimises |p - c| over a simplex that does not move):
  ``k_p (c - p)`` on p, spread to A's nodes with N, and ``-w_j k_p (c - p)`` on B's nodes with the
  barycentric weights w of c; they sum to zero, and their moments too (p and c lie on the force's line).

Why sample points, not nodes: a node exactly on the other body's edge line or vertex (the seed's coarse
beams, where every crossing of the two meshes is at a node) has zero distance to the side face it lies
in, so node-to-surface lets it sink unresisted; the sample points are interior to their triangles, and
the faces pressed together are integrated over their overlap (to the sampling's resolution) whatever the
nodes' positions. A point deeper inside B than the capture depth (but within the search reach) means the
step let it pass through: the kernel stops with CONTACT_TUNNEL.

Broad phase: the sample points are binned in a cell grid (the DEM engine's ``_capped_grid`` / ``_bin``);
each triangle scans the cells its box, enlarged by ``reach`` (capture depth + Verlet skin), covers and
keeps the points of OTHER bodies inside that box. The list is kept until a node has moved more than half
the skin since it was built (points are convex combinations of nodes: they move no more than the nodes).
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from .kernels import _bin, _capped_grid, _grow_i

CONTACT_OK, CONTACT_TUNNEL = 0, 1
FACE, VERTEX, EDGE = 0, 1, 4      # feature codes: FACE; VERTEX + j (local node j); EDGE + j (nodes j, j + 1)


def sample_points(x: np.ndarray, tris: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(triangle, barycentric N (3,), reference area) of every sample point: each triangle cut into m x m
    similar sub-triangles (m = ceil(longest edge / spacing)), one point at each one's centroid (inside the
    triangle, never on its edges; the rule integrates linear functions exactly, so the weights a node
    gets sum to its tributary area, a third of each of its triangles').

    >>> tri = np.array([[0, 1, 2]]); x = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    >>> t, n, a = sample_points(x, tri, 0.5)
    >>> len(t), round(float(a.sum()), 12), bool(n.min() > 0), np.round((n * a[:, None]).sum(axis=0), 12).tolist()
    (9, 0.5, True, [0.166666666667, 0.166666666667, 0.166666666667])
    """
    e = x[tris] - x[np.roll(tris, 1, axis=1)]
    longest = np.sqrt((e ** 2).sum(axis=2)).max(axis=1)
    m_of = np.maximum(1, np.ceil(longest / spacing - 1e-9)).astype(np.int64)
    area = 0.5 * np.linalg.norm(np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]]), axis=1)
    tri_out, bary_out, area_out = [], [], []
    for m in np.unique(m_of):
        i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        up = (i + j <= m - 1)
        down = (i + j <= m - 2)
        s = np.concatenate([(i[up] + 1 / 3) / m, (i[down] + 2 / 3) / m])
        t = np.concatenate([(j[up] + 1 / 3) / m, (j[down] + 2 / 3) / m])
        rule = np.stack([1.0 - s - t, s, t], axis=1)
        which = np.flatnonzero(m_of == m)
        tri_out.append(np.repeat(which, len(rule)))
        bary_out.append(np.tile(rule, (len(which), 1)))
        area_out.append(np.repeat(area[which] / (m * m), len(rule)))
    return (np.ascontiguousarray(np.concatenate(tri_out)), np.ascontiguousarray(np.vstack(bary_out)),
            np.ascontiguousarray(np.concatenate(area_out)))


def triangle_neighbours(tris: np.ndarray) -> np.ndarray:
    """(k, 3): the triangle across edge j (nodes j, j + 1) of each triangle, -1 on an open edge."""
    k = len(tris)
    e = np.stack([tris, np.roll(tris, -1, axis=1)], axis=2).reshape(-1, 2)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key = key[order]
    adj = np.full(3 * k, -1, np.int64)
    same = np.flatnonzero(np.all(key[1:] == key[:-1], axis=1))
    adj[order[same]] = order[same + 1] // 3
    adj[order[same + 1]] = order[same] // 3
    return adj.reshape(k, 3)


@njit(cache=True, error_model="numpy")
def sample_positions(x, tris, pt_tri, pt_bary, out):
    """The sample points' positions at node positions ``x`` into ``out`` (P, 3)."""
    for p in range(pt_tri.shape[0]):
        t = pt_tri[p]
        for a in range(3):
            out[p, a] = (pt_bary[p, 0] * x[tris[t, 0], a] + pt_bary[p, 1] * x[tris[t, 1], a]
                         + pt_bary[p, 2] * x[tris[t, 2], a])
    return out


@njit(cache=True, error_model="numpy")
def build_point_face_pairs(pts, pt_body, x, tris, tri_body, reach):
    """Candidate (point, face) pairs of different bodies, the point within ``reach`` of the face's box;
    sorted by point."""
    n = pts.shape[0]
    k = tris.shape[0]
    lo, nc, cw = _capped_grid(pts, n, reach)
    cell_of, count, order = _bin(pts, lo, cw, nc, False)
    pairs = np.zeros((max(16, 4 * k), 2), np.int64)
    m = 0
    bmin = np.empty(3)
    bmax = np.empty(3)
    cmin = np.empty(3, np.int64)
    cmax = np.empty(3, np.int64)
    for f in range(k):
        miss = False
        for a in range(3):
            bmin[a] = min(x[tris[f, 0], a], x[tris[f, 1], a], x[tris[f, 2], a]) - reach
            bmax[a] = max(x[tris[f, 0], a], x[tris[f, 1], a], x[tris[f, 2], a]) + reach
            cmin[a] = min(max(int(np.floor((bmin[a] - lo[a]) / cw[a])), 0), nc[a] - 1)
            cmax[a] = min(max(int(np.floor((bmax[a] - lo[a]) / cw[a])), 0), nc[a] - 1)
            if bmax[a] < lo[a] or bmin[a] > lo[a] + nc[a] * cw[a]:
                miss = True
        if miss:
            continue
        for cx in range(cmin[0], cmax[0] + 1):
            for cy in range(cmin[1], cmax[1] + 1):
                for cz in range(cmin[2], cmax[2] + 1):
                    kk = (cx * nc[1] + cy) * nc[2] + cz
                    for t in range(count[kk], count[kk + 1]):
                        i = order[t]
                        if pt_body[i] == tri_body[f]:
                            continue
                        inside = True
                        for a in range(3):
                            if pts[i, a] < bmin[a] or pts[i, a] > bmax[a]:
                                inside = False
                        if not inside:
                            continue
                        if m >= pairs.shape[0]:
                            pairs = _grow_i(pairs, m + 1)
                        pairs[m, 0] = i
                        pairs[m, 1] = f
                        m += 1
    out = pairs[:m]
    return out[np.argsort(out[:, 0], kind="mergesort")].copy()


@njit(cache=True, error_model="numpy", inline="always")
def _closest_on_triangle(x, tris, f, px, py, pz):
    """Closest point of triangle f to p (Ericson, Real-Time Collision Detection 5.1.5): its barycentric
    weights and the feature it lies on (FACE, VERTEX + j, EDGE + j). Scalars only."""
    a, b, c = tris[f, 0], tris[f, 1], tris[f, 2]
    abx, aby, abz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
    acx, acy, acz = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
    apx, apy, apz = px - x[a, 0], py - x[a, 1], pz - x[a, 2]
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0, VERTEX
    bpx, bpy, bpz = px - x[b, 0], py - x[b, 1], pz - x[b, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0, VERTEX + 1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return 1.0 - v, v, 0.0, EDGE
    cpx, cpy, cpz = px - x[c, 0], py - x[c, 1], pz - x[c, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0, VERTEX + 2
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return 1.0 - w, 0.0, w, EDGE + 2
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - w, w, EDGE + 1
    den = 1.0 / (va + vb + vc)
    v, w = vb * den, vc * den
    return 1.0 - v - w, v, w, FACE


@njit(cache=True, error_model="numpy", inline="always")
def _face_normal(x, tris, f):
    """Unit outward normal of triangle f (scalars)."""
    a, b, c = tris[f, 0], tris[f, 1], tris[f, 2]
    ux, uy, uz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
    vx, vy, vz = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    r = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    return nx * r, ny * r, nz * r


@njit(cache=True, error_model="numpy")
def _vertex_normal(x, tris, node_tri_ptr, node_tri, o):
    """Angle-weighted pseudo-normal of node o over its triangles (not normalised: only its sign is used)."""
    sx, sy, sz = 0.0, 0.0, 0.0
    for q in range(node_tri_ptr[o], node_tri_ptr[o + 1]):
        f = node_tri[q]
        j = 0
        while tris[f, j] != o:
            j += 1
        p, r = tris[f, (j + 1) % 3], tris[f, (j + 2) % 3]
        e1x, e1y, e1z = x[p, 0] - x[o, 0], x[p, 1] - x[o, 1], x[p, 2] - x[o, 2]
        e2x, e2y, e2z = x[r, 0] - x[o, 0], x[r, 1] - x[o, 1], x[r, 2] - x[o, 2]
        cosang = (e1x * e2x + e1y * e2y + e1z * e2z) / np.sqrt(
            (e1x * e1x + e1y * e1y + e1z * e1z) * (e2x * e2x + e2y * e2y + e2z * e2z))
        ang = np.arccos(min(1.0, max(-1.0, cosang)))
        nx, ny, nz = _face_normal(x, tris, f)
        sx, sy, sz = sx + ang * nx, sy + ang * ny, sz + ang * nz
    return sx, sy, sz


@njit(cache=True, error_model="numpy")
def point_face_forces(x, x_prev, tris, tri_adj, node_tri_ptr, node_tri, pt_tri, pt_bary, pt_k, pairs, capture, reach,
                      mu, kt_ratio, shear, force, pts, pts_prev):
    """Penalty point-to-surface contacts of the candidate ``pairs`` (sorted by point) into ``force`` (zeroed
    here). ``pts`` / ``pts_prev``: the sample points' positions at ``x`` / ``x_prev`` (filled here).

    Coulomb friction (``mu`` > 0): an elastic-slip tangential spring per sample point, ``shear[p]`` (kept
    between steps, projected on the current tangent plane), incremented by ``kt_ratio * k_p * du_t`` (du_t
    the point's tangential motion over the step relative to its closest point, at fixed weights) and
    capped at ``mu * F_n``; the point gets ``-shear``, the closest point ``+shear``. Points out of contact
    lose their spring.

    Returns (contacts, energy, max_depth, stiffness, dissipated, status, point, face, min_d2): ``stiffness`` the
    sum of k_p over the points in contact (contact force / stiffness = their stiffness-weighted mean depth);
    status CONTACT_TUNNEL when a point is inside another body deeper than the capture depth (but within
    the search reach); ``min_d2`` the smallest squared distance of a sample point to its closest candidate
    face, inside or outside (1e300 without candidates): the gap the caller bounds the next contact by.
    """
    force[:] = 0.0
    sample_positions(x, tris, pt_tri, pt_bary, pts)
    if mu > 0.0:
        sample_positions(x_prev, tris, pt_tri, pt_bary, pts_prev)
    m = pairs.shape[0]
    nc = 0
    energy = 0.0
    dissipated = 0.0
    max_depth = 0.0
    stiffness = 0.0
    touching = np.zeros(pts.shape[0], np.bool_)
    min_d2 = 1e300
    q = 0
    while q < m:
        p = pairs[q, 0]
        q_end = q
        while q_end < m and pairs[q_end, 0] == p:
            q_end += 1
        px, py, pz = pts[p, 0], pts[p, 1], pts[p, 2]
        best, best_d2, bw0, bw1, bw2, feature = -1, 1e300, 0.0, 0.0, 0.0, 0
        for r in range(q, q_end):
            f = pairs[r, 1]
            w0, w1, w2, feat = _closest_on_triangle(x, tris, f, px, py, pz)
            dx = px - (w0 * x[tris[f, 0], 0] + w1 * x[tris[f, 1], 0] + w2 * x[tris[f, 2], 0])
            dy = py - (w0 * x[tris[f, 0], 1] + w1 * x[tris[f, 1], 1] + w2 * x[tris[f, 2], 1])
            dz = pz - (w0 * x[tris[f, 0], 2] + w1 * x[tris[f, 1], 2] + w2 * x[tris[f, 2], 2])
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best_d2:
                best, best_d2, bw0, bw1, bw2, feature = f, d2, w0, w1, w2, feat
        q = q_end
        min_d2 = min(min_d2, best_d2)
        if best < 0 or best_d2 == 0.0 or best_d2 >= reach * reach:
            continue
        a, b, c = tris[best, 0], tris[best, 1], tris[best, 2]
        gx = px - (bw0 * x[a, 0] + bw1 * x[b, 0] + bw2 * x[c, 0])      # p - c
        gy = py - (bw0 * x[a, 1] + bw1 * x[b, 1] + bw2 * x[c, 1])
        gz = pz - (bw0 * x[a, 2] + bw1 * x[b, 2] + bw2 * x[c, 2])
        if feature < EDGE and feature >= VERTEX:
            pnx, pny, pnz = _vertex_normal(x, tris, node_tri_ptr, node_tri, tris[best, feature - VERTEX])
        else:
            pnx, pny, pnz = _face_normal(x, tris, best)
            if feature >= EDGE and tri_adj[best, feature - EDGE] >= 0:
                ox, oy, oz = _face_normal(x, tris, tri_adj[best, feature - EDGE])
                pnx, pny, pnz = pnx + ox, pny + oy, pnz + oz
        if gx * pnx + gy * pny + gz * pnz >= 0.0:
            continue                      # outside that body
        depth = np.sqrt(best_d2)
        if depth >= capture:
            return nc, energy, max_depth, stiffness, dissipated, CONTACT_TUNNEL, p, best, min_d2
        k_p = pt_k[p]
        t = pt_tri[p]
        fx, fy, fz = -k_p * gx, -k_p * gy, -k_p * gz              # k_p (c - p): out of the other body
        for j in range(3):
            nj, wj = tris[t, j], pt_bary[p, j]
            force[nj, 0] += wj * fx
            force[nj, 1] += wj * fy
            force[nj, 2] += wj * fz
        for j, wj in ((a, bw0), (b, bw1), (c, bw2)):
            force[j, 0] -= wj * fx
            force[j, 1] -= wj * fy
            force[j, 2] -= wj * fz
        energy += 0.5 * k_p * best_d2
        if mu > 0.0:
            inv = 1.0 / depth
            energy, dissipated = _friction(x, x_prev, tris, t, pt_bary[p], best, bw0, bw1, bw2,
                                           np.array([gx * inv, gy * inv, gz * inv]), p, k_p * depth, mu, kt_ratio * k_p,
                                           shear, force, energy, dissipated, pts, pts_prev)
            touching[p] = True
        max_depth = max(max_depth, depth)
        stiffness += k_p
        nc += 1
    if mu > 0.0:
        for p in range(pts.shape[0]):
            if not touching[p]:
                shear[p, 0], shear[p, 1], shear[p, 2] = 0.0, 0.0, 0.0
    return nc, energy, max_depth, stiffness, dissipated, CONTACT_OK, -1, -1, min_d2


@njit(cache=True, error_model="numpy")
def _friction(x, x_prev, tris, t, bary, f, w0, w1, w2, n, p, fn, mu, kt, shear, force, energy, dissipated,
              pts, pts_prev):
    """The tangential spring of sample point p (on triangle t) against face f (see point_face_forces);
    returns energy, dissipated."""
    du = np.empty(3)
    for a in range(3):
        du[a] = (pts[p, a] - pts_prev[p, a]) - (w0 * (x[tris[f, 0], a] - x_prev[tris[f, 0], a])
                                               + w1 * (x[tris[f, 1], a] - x_prev[tris[f, 1], a])
                                               + w2 * (x[tris[f, 2], a] - x_prev[tris[f, 2], a]))
    dn = du @ n
    sn = shear[p] @ n
    st = np.empty(3)
    for a in range(3):
        st[a] = shear[p, a] - sn * n[a] + kt * (du[a] - dn * n[a])
    mag = np.sqrt(st @ st)
    cap = mu * fn
    if mag > cap:
        dissipated += (mag - cap) * cap / kt          # the slip's work at the capped force
        st *= cap / mag
        mag = cap
    energy += 0.5 * mag * mag / kt
    for a in range(3):
        shear[p, a] = st[a]
        force[tris[t, 0], a] -= bary[0] * st[a]
        force[tris[t, 1], a] -= bary[1] * st[a]
        force[tris[t, 2], a] -= bary[2] * st[a]
        force[tris[f, 0], a] += w0 * st[a]
        force[tris[f, 1], a] += w1 * st[a]
        force[tris[f, 2], a] += w2 * st[a]
    return energy, dissipated


@njit(cache=True, error_model="numpy")
def node_motion(x, x_prev, x_built, moved):
    """One pass over the surface nodes before a detection: whether every position is finite, the node that
    moved most over the step (|x - x_prev|; the first of equals, as argmax) and by how much, and each node's
    move since the Verlet list was built into ``moved`` (|x - x_built|) with its largest value. The same
    sums in the same order as numpy's ``sqrt(((a - b) ** 2).sum(axis=1))``, bit for bit."""
    finite = True
    worst, worst_step, moved_max = 0, -1.0, 0.0
    for i in range(x.shape[0]):
        x0, x1, x2 = x[i, 0], x[i, 1], x[i, 2]
        if not (np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)):
            finite = False
        d0, d1, d2 = x0 - x_prev[i, 0], x1 - x_prev[i, 1], x2 - x_prev[i, 2]
        s = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if s > worst_step:
            worst, worst_step = i, s
        d0, d1, d2 = x0 - x_built[i, 0], x1 - x_built[i, 1], x2 - x_built[i, 2]
        m = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        moved[i] = m
        if m > moved_max:
            moved_max = m
    return finite, worst, worst_step, moved_max


@njit(cache=True, error_model="numpy")
def nonzero_rows(force):
    """Rows of ``force`` (n, 3) with a nonzero component, increasing."""
    out = np.empty(force.shape[0], np.int64)
    k = 0
    for i in range(force.shape[0]):
        if force[i, 0] != 0.0 or force[i, 1] != 0.0 or force[i, 2] != 0.0:
            out[k] = i
            k += 1
    return out[:k]


@njit(cache=True, error_model="numpy")
def pair_nodes(pairs, pt_tri, tris, node_tri_ptr, node_tri, n):
    """The node rows the narrow phase of ``pairs`` reads (increasing): the nodes of every candidate point's
    triangle and of every triangle around a vertex of a candidate face (the face itself, its edge neighbours'
    normals and its vertices' pseudo-normals)."""
    mark = np.zeros(n, np.bool_)
    face_seen = np.zeros(tris.shape[0], np.bool_)
    for q in range(pairs.shape[0]):
        t = pt_tri[pairs[q, 0]]
        for j in range(3):
            mark[tris[t, j]] = True
        f = pairs[q, 1]
        if face_seen[f]:
            continue
        face_seen[f] = True
        for j in range(3):
            v = tris[f, j]
            for r in range(node_tri_ptr[v], node_tri_ptr[v + 1]):
                g = node_tri[r]
                for i in range(3):
                    mark[tris[g, i]] = True
    return np.flatnonzero(mark)
