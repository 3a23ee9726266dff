"""numba kernels for element-shaped bodies (FEM boundary surfaces): node-to-face contact between bodies.

Broad phase: the surface nodes are binned in a cell grid (the DEM engine's ``_capped_grid`` / ``_bin``);
each triangle scans the cells its box, enlarged by ``reach`` (capture depth + Verlet skin), covers and
keeps the nodes of OTHER bodies inside that box. The list is kept until a node has moved more than half
the skin since it was built (the caller's rule), so its rows stay complete between rebuilds.
Narrow phase, node-to-face: a node behind a face's outward plane by less than the capture depth, whose
projection falls inside the triangle (weights >= -INSIDE_TOL), is in contact; of several such faces the least
penetrated wins. Penalty ``F = k * depth`` along the face normal on the node and ``-w_j F`` on the face's
nodes (w = barycentric weights of the projection): the forces sum to zero, and because the node and its
projection lie on one line along F, so do their moments. Only faces the node's own surface faces count
(FACING_MIN), and none of a body the node is in front of (one of that body's faces has the node's projection
inside and the node in front). ``k = half_penalty * A_i(n)``, A_i(n) the node's tributary area facing the
face: a third of each incident triangle's area times max(0, -n_t . n) (n_t its outward normal, n the face's),
so a box corner pressed onto a face counts its bottom only, not its sides.
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from .kernels import _bin, _capped_grid, _grow_i

CONTACT_OK, CONTACT_TUNNEL = 0, 1
# a node on a face's edge (a box corner on a face of the same size, the edges of two crossing beams) leaves
# the face's outline by round-off or by the other body's Poisson contraction (~1e-4 of the face): without a
# margin it drops out of contact, sinks unresisted and comes back deep, which injects energy. With it the
# faces reach 2 % (in barycentric weight) past their edges: the weights of such a contact are >= -0.02 and
# still sum to 1, so force and moment stay balanced.
INSIDE_TOL = 0.02
# a face counts for a node only if the node's own surface faces it (facing area > this fraction of the
# node's area): a box corner lying in the plane of a side face of the other box (behind it by round-off)
# would otherwise be the "least penetrated" choice and let the corner sink through the end face
FACING_MIN = 1e-3
FRONT_MARGIN = 1e-9   # in front of a face by more than this fraction of the capture depth: outside that body
CONTACT_W = 6        # contact rows: node, face, depth (<0), w0, w1, w2  (float64; ids as floats)


@njit(cache=True, error_model="numpy")
def build_node_face_pairs(x, node_body, tris, tri_body, reach):
    """Candidate (node, face) pairs of different bodies, node within ``reach`` of the face's box; sorted by node."""
    n = x.shape[0]
    k = tris.shape[0]
    lo, nc, cw = _capped_grid(x, n, reach)
    cell_of, count, order = _bin(x, lo, cw, nc, False)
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
                        if node_body[i] == tri_body[f]:
                            continue
                        inside = True
                        for a in range(3):
                            if x[i, a] < bmin[a] or x[i, a] > bmax[a]:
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
def _node_face(x, tris, f, xi0, xi1, xi2):
    """Signed distance of the point xi from face f's plane (along its unit outward normal), the barycentric
    weights of its projection and the normal. Scalars only: no array is allocated per pair."""
    a, b, c = tris[f, 0], tris[f, 1], tris[f, 2]
    ux, uy, uz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
    vx, vy, vz = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    area2 = np.sqrt(nx * nx + ny * ny + nz * nz)
    nx, ny, nz = nx / area2, ny / area2, nz / area2
    d = (xi0 - x[a, 0]) * nx + (xi1 - x[a, 1]) * ny + (xi2 - x[a, 2]) * nz
    # ((b - p) x (c - p)) . n with p = xi - d n equals ((b - xi) x (c - xi)) . n: the d n parts drop out
    bx, by, bz = x[b, 0] - xi0, x[b, 1] - xi1, x[b, 2] - xi2
    cx, cy, cz = x[c, 0] - xi0, x[c, 1] - xi1, x[c, 2] - xi2
    ax, ay, az = x[a, 0] - xi0, x[a, 1] - xi1, x[a, 2] - xi2
    w0 = ((by * cz - bz * cy) * nx + (bz * cx - bx * cz) * ny + (bx * cy - by * cx) * nz) / area2
    w1 = ((cy * az - cz * ay) * nx + (cz * ax - cx * az) * ny + (cx * ay - cy * ax) * nz) / area2
    return d, w0, w1, 1.0 - w0 - w1, nx, ny, nz


@njit(cache=True, error_model="numpy")
def _facing_area(x, tris, node_tri_ptr, node_tri, i, nx, ny, nz):
    """A third of the area of node i's triangles, each times max(0, -n_t . n)."""
    s = 0.0
    for q in range(node_tri_ptr[i], node_tri_ptr[i + 1]):
        t = node_tri[q]
        a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
        ux, uy, uz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        vx, vy, vz = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
        dot = (uy * vz - uz * vy) * nx + (uz * vx - ux * vz) * ny + (ux * vy - uy * vx) * nz   # 2 A_t n_t . n
        s += max(0.0, -dot) / 6.0
    return s


@njit(cache=True, error_model="numpy")
def _in_front_of_body(x, tris, tri_body, pairs, q, q_end, i, body, margin):
    """Whether node i is in front of one of ``body``'s candidate faces by more than ``margin``, its projection
    inside that face: then it is outside the body (above a box's top face, though behind the plane of its
    end face near the edge). The margin keeps a node lying in a side face's plane (a bar's corner pressed
    on the end of an equal bar: in front by round-off) in contact."""
    for r in range(q, q_end):
        f = pairs[r, 1]
        if tri_body[f] != body:
            continue
        d, w0, w1, w2, nx, ny, nz = _node_face(x, tris, f, x[i, 0], x[i, 1], x[i, 2])
        if d <= margin:
            continue
        if min(w0, w1, w2) >= -INSIDE_TOL:
            return True
    return False


@njit(cache=True, error_model="numpy")
def node_face_forces(x, x_prev, tris, tri_body, pairs, node_tri_ptr, node_tri, node_area, half_penalty, capture,
                     mu, kt_ratio, shear, force, contacts):
    """Penalty node-to-face contacts of the candidate ``pairs`` (sorted by node) into ``force`` (zeroed here)
    and the contact rows into ``contacts`` (grown if needed).

    Coulomb friction (``mu`` > 0): an elastic-slip tangential spring per node, ``shear[i]`` (kept between
    steps, projected on the current tangent plane), incremented by ``kt_ratio * k * du_t`` (du_t the
    node's tangential motion over the step relative to the face's point) and capped at ``mu * F_n``; the
    node gets ``-shear``, the face's nodes ``+w_j shear``. Nodes out of contact lose their spring.

    Returns (contacts, n_contacts, energy, max_depth, dissipated, status, node, face): status CONTACT_TUNNEL when a node
    that was in front of a face at ``x_prev`` is behind it by more than the capture depth now (inside the
    face's outline): the step let it pass through, which must stop the run.
    """
    force[:] = 0.0
    m = pairs.shape[0]
    nc = 0
    energy = 0.0
    dissipated = 0.0
    max_depth = 0.0
    touching = np.zeros(x.shape[0], np.bool_)
    q = 0
    while q < m:
        i = pairs[q, 0]
        q_end = q
        while q_end < m and pairs[q_end, 0] == i:
            q_end += 1
        best, best_d, bw0, bw1, bw2, best_a = -1, -1e300, 0.0, 0.0, 0.0, 0.0
        bn = np.zeros(3)
        for r in range(q, q_end):
            f = pairs[r, 1]
            d, w0, w1, w2, nx, ny, nz = _node_face(x, tris, f, x[i, 0], x[i, 1], x[i, 2])
            if d >= 0.0:
                continue
            if min(w0, w1, w2) < -INSIDE_TOL:
                continue
            if d < -capture:
                if _node_face(x_prev, tris, f, x_prev[i, 0], x_prev[i, 1], x_prev[i, 2])[0] >= 0.0:
                    return contacts, nc, energy, max_depth, dissipated, CONTACT_TUNNEL, i, f
                continue
            facing = _facing_area(x, tris, node_tri_ptr, node_tri, i, nx, ny, nz)
            if facing <= FACING_MIN * node_area[i]:
                continue
            if d > best_d:
                best, best_d, bw0, bw1, bw2, best_a = f, d, w0, w1, w2, facing
                bn[0], bn[1], bn[2] = nx, ny, nz
        margin = FRONT_MARGIN * capture
        if best >= 0 and _in_front_of_body(x, tris, tri_body, pairs, q, q_end, i, tri_body[best], margin):
            best = -1
        if best >= 0:
            k_i = half_penalty * best_a
            fn = -k_i * best_d
            for a in range(3):
                fa = fn * bn[a]
                force[i, a] += fa
                force[tris[best, 0], a] -= bw0 * fa
                force[tris[best, 1], a] -= bw1 * fa
                force[tris[best, 2], a] -= bw2 * fa
            energy += 0.5 * k_i * best_d * best_d
            if mu > 0.0:
                energy, dissipated = _friction(x, x_prev, tris, best, bw0, bw1, bw2, bn, i, fn, mu, kt_ratio * k_i,
                                               shear, force, energy, dissipated)
                touching[i] = True
            max_depth = max(max_depth, -best_d)
            if nc >= contacts.shape[0]:
                contacts = _grow_i(contacts, nc + 1)
            contacts[nc, 0] = i
            contacts[nc, 1] = best
            contacts[nc, 2] = best_d
            contacts[nc, 3] = bw0
            contacts[nc, 4] = bw1
            contacts[nc, 5] = bw2
            nc += 1
        q = q_end
    if mu > 0.0:
        for i in range(x.shape[0]):
            if not touching[i]:
                shear[i, 0], shear[i, 1], shear[i, 2] = 0.0, 0.0, 0.0
    return contacts, nc, energy, max_depth, dissipated, CONTACT_OK, -1, -1


@njit(cache=True, error_model="numpy")
def _friction(x, x_prev, tris, f, w0, w1, w2, n, i, fn, mu, kt, shear, force, energy, dissipated):
    """The tangential spring of node i on face f (see node_face_forces); returns energy, dissipated."""
    du = np.empty(3)
    for a in range(3):
        du[a] = (x[i, a] - x_prev[i, a]) - (w0 * (x[tris[f, 0], a] - x_prev[tris[f, 0], a])
                                           + w1 * (x[tris[f, 1], a] - x_prev[tris[f, 1], a])
                                           + w2 * (x[tris[f, 2], a] - x_prev[tris[f, 2], a]))
    dn = du @ n
    sn = shear[i] @ n
    st = np.empty(3)
    for a in range(3):
        st[a] = shear[i, a] - sn * n[a] + kt * (du[a] - dn * n[a])
    mag = np.sqrt(st @ st)
    cap = mu * fn
    if mag > cap:
        dissipated += (mag - cap) * cap / kt          # the slip's work at the capped force
        st *= cap / mag
        mag = cap
    energy += 0.5 * mag * mag / kt
    for a in range(3):
        shear[i, a] = st[a]
        force[i, a] -= st[a]
        force[tris[f, 0], a] += w0 * st[a]
        force[tris[f, 1], a] += w1 * st[a]
        force[tris[f, 2], a] += w2 * st[a]
    return energy, dissipated
