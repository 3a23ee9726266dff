"""numba kernels for edge-to-edge contact between the sharp edges of element-shaped bodies.

Node-to-face alone misses two crossing edges of coarse meshes (the seed's 32-element beams): no node of
either lies inside the other's face, so the edges sink through each other. The pass here handles them.

Sharp edges: surface edges whose two triangles meet at more than ``SHARP_COS`` (their outward normals'
dot below it), convex; flat-face edges (a quad's diagonal, edges between coplanar triangles) are node-to-
face's. Pairs: sharp edges of different bodies within ``reach`` (broad phase as for nodes: the edges'
midpoints binned in the cell grid, kept until a node moved half the skin).
Narrow phase, per pair P0P1 (body A) and Q0Q1 (body B): the closest points P(s), Q(t) of the two lines,
valid if both lie inside their segments and the edges are not near-parallel (those are node-to-face's:
their end nodes lie on the other's faces). Common normal n = unit(u x v) (u = P1 - P0, v = Q1 - Q0),
oriented out of B (along the sum of B's two face normals at the edge) and required inside both edges'
normal cones (B's: between its two face normals; A's: -n between A's). Gap g = (P(s) - Q(t)) . n; a
contact when -capture < g < 0. Energy ``E = k W g^2 / 2`` with ``k = penalty / 2 x min A_i`` over the
four nodes' reference tributary areas (a crossing counts as one node of the finer side; a constant per
pair, so E is a potential; the stable step adds it to the end nodes' k) and a window
``W = w(s) w(t)`` that brings it smoothly (C1) to zero over the end ``END`` of each segment, where the
crossing becomes a node's (node-to-face) and the pair stops: so the pass adds no jump of its own. The
forces are E's exact gradient on the four nodes (g's: (1-s) n, s n, -(1-t) n, -t n; W's: through
ds/dx, dt/dx from the closest-point conditions d . u = d . v = 0); E is invariant under rigid motions,
so they sum to zero force and zero moment, and a run conserves energy with them.
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from .kernels import _bin, _capped_grid, _grow_i

SHARP_COS = 0.8           # normals more than ~37 degrees apart: a sharp edge
PARALLEL_SIN2 = 0.04      # sin^2 of the angle between the edges below this (11.5 deg): near-parallel, skipped
CONE_TOL = 0.1            # the normal may leave an edge's normal cone by this much (cos): box edges lie on it
END = 0.1                 # the window's ramp at each segment end (fraction of the segment)


def sharp_edges(x: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(edges (m, 2) local node numbers, faces (m, 2) their two triangles) of the convex sharp edges."""
    e = np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    owner = np.tile(np.arange(len(tris)), 3)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner, e = key[order], owner[order], e[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    first = np.flatnonzero(same)                       # rows i, i+1: the two triangles of one edge
    if not len(first):
        return np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)
    nrm = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    f0, f1 = owner[first], owner[first + 1]
    cos = (nrm[f0] * nrm[f1]).sum(axis=1)
    # convex: the third node of f1 lies behind f0's plane
    third = tris[f1].copy()
    edge_nodes = key[first]
    apex = np.array([[n for n in row if n not in pair][0] for row, pair in zip(third, edge_nodes)], np.int64)
    convex = ((x[apex] - x[edge_nodes[:, 0]]) * nrm[f0]).sum(axis=1) < 1e-9 * np.linalg.norm(x[apex] - x[edge_nodes[:, 0]], axis=1)
    keep = (cos < SHARP_COS) & convex
    return np.ascontiguousarray(edge_nodes[keep]), np.ascontiguousarray(np.stack([f0, f1], axis=1)[keep])


@njit(cache=True, error_model="numpy")
def build_edge_pairs(x, edges, edge_body, reach):
    """Candidate (edge, edge) pairs of different bodies (the lower body's edge first) within ``reach``."""
    m = edges.shape[0]
    mid = np.empty((m, 3))
    half = 0.0
    for e in range(m):
        h = 0.0
        for a in range(3):
            mid[e, a] = 0.5 * (x[edges[e, 0], a] + x[edges[e, 1], a])
            h += (x[edges[e, 1], a] - x[edges[e, 0], a]) ** 2
        half = max(half, 0.5 * np.sqrt(h))
    r = reach + 2.0 * half
    lo, nc, cw = _capped_grid(mid, m, r)
    cell_of, count, order = _bin(mid, lo, cw, nc, False)
    pairs = np.zeros((max(16, m), 2), np.int64)
    k = 0
    for e in range(m):
        c0 = np.empty(3, np.int64)
        for a in range(3):
            c0[a] = min(max(int(np.floor((mid[e, a] - lo[a]) / cw[a])), 0), nc[a] - 1)
        for cx in range(max(c0[0] - 1, 0), min(c0[0] + 2, nc[0])):
            for cy in range(max(c0[1] - 1, 0), min(c0[1] + 2, nc[1])):
                for cz in range(max(c0[2] - 1, 0), min(c0[2] + 2, nc[2])):
                    kk = (cx * nc[1] + cy) * nc[2] + cz
                    for q in range(count[kk], count[kk + 1]):
                        f = order[q]
                        if edge_body[f] <= edge_body[e]:
                            continue
                        d2 = 0.0
                        for a in range(3):
                            d2 += (mid[e, a] - mid[f, a]) ** 2
                        if d2 > r * r:
                            continue
                        if k >= pairs.shape[0]:
                            pairs = _grow_i(pairs, k + 1)
                        pairs[k, 0] = e
                        pairs[k, 1] = f
                        k += 1
    return pairs[:k].copy()


@njit(cache=True, inline="always")
def _window(s):
    """w(s) (1 inside, C1 ramp to 0 over the END at each end) and dw/ds."""
    if s < END:
        z = s / END
        return z * z * (3.0 - 2.0 * z), 6.0 * z * (1.0 - z) / END
    if s > 1.0 - END:
        z = (1.0 - s) / END
        return z * z * (3.0 - 2.0 * z), -6.0 * z * (1.0 - z) / END
    return 1.0, 0.0


@njit(cache=True, error_model="numpy")
def _unit_normal(x, tris, t):
    a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
    u = x[b] - x[a]
    v = x[c] - x[a]
    n = np.cross(u, v)
    return n / np.sqrt(n @ n)


@njit(cache=True, error_model="numpy")
def edge_edge_forces(x, tris, edges, edge_faces, node_area, pairs, half_penalty, capture, force):
    """Add the edge-to-edge contact forces of ``pairs`` to ``force``; returns (count, energy, max depth)."""
    nc = 0
    energy = 0.0
    max_depth = 0.0
    for r in range(pairs.shape[0]):
        ea, eb = pairs[r, 0], pairs[r, 1]
        p0, p1 = edges[ea, 0], edges[ea, 1]
        q0, q1 = edges[eb, 0], edges[eb, 1]
        u = x[p1] - x[p0]
        v = x[q1] - x[q0]
        w = x[p0] - x[q0]
        uu, uv, vv, uw, vw = u @ u, u @ v, v @ v, u @ w, v @ w
        den = uu * vv - uv * uv
        if den <= PARALLEL_SIN2 * uu * vv:
            continue
        s = (uv * vw - vv * uw) / den
        t = (uu * vw - uv * uw) / den
        if not (0.0 < s < 1.0 and 0.0 < t < 1.0):
            continue
        n = np.cross(u, v)
        n /= np.sqrt(n @ n)
        b0 = _unit_normal(x, tris, edge_faces[eb, 0])
        b1 = _unit_normal(x, tris, edge_faces[eb, 1])
        if n @ (b0 + b1) < 0.0:
            n = -n
        a0 = _unit_normal(x, tris, edge_faces[ea, 0])
        a1 = _unit_normal(x, tris, edge_faces[ea, 1])
        cb, ca = b0 @ b1, a0 @ a1
        if n @ b0 < cb - CONE_TOL or n @ b1 < cb - CONE_TOL or -(n @ a0) < ca - CONE_TOL or -(n @ a1) < ca - CONE_TOL:
            continue
        d = w + s * u - t * v
        g = d @ n
        if not (-capture < g < 0.0):
            continue
        ws, dws = _window(s)
        wt, dwt = _window(t)
        k = half_penalty * min(min(node_area[p0], node_area[p1]), min(node_area[q0], node_area[q1]))
        e_pair = 0.5 * k * ws * wt * g * g
        if e_pair <= 0.0:
            continue
        # ds/dx, dt/dx per node (rows p0, p1, q0, q1) from d . u = 0, d . v = 0 (J [ds, dt] = -dF)
        det = uv * uv - uu * vv
        c = -k * ws * wt * g
        h = -0.5 * k * g * g
        for node_row in range(4):
            if node_row == 0:
                node, dg, dF1, dF2 = p0, 1.0 - s, (1.0 - s) * u - d, (1.0 - s) * v
            elif node_row == 1:
                node, dg, dF1, dF2 = p1, s, s * u + d, s * v
            elif node_row == 2:
                node, dg, dF1, dF2 = q0, -(1.0 - t), -(1.0 - t) * u, -(1.0 - t) * v - d
            else:
                node, dg, dF1, dF2 = q1, -t, -t * u, -t * v + d
            ds = -(-vv * dF1 + uv * dF2) / det
            dt = -(-uv * dF1 + uu * dF2) / det
            for a in range(3):
                force[node, a] += c * dg * n[a] + h * (dws * wt * ds[a] + ws * dwt * dt[a])
        energy += e_pair
        max_depth = max(max_depth, -g)
        nc += 1
    return nc, energy, max_depth
