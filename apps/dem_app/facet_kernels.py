"""numba kernels for triangular facets (an FEM surface): candidate search and sphere-facet contacts.

Same contact law and conventions as :mod:`kernels` (YADE Ig2_Facet_Sphere_ScGeom: the normal points from
the closest point of the triangle to the sphere centre; refR1 = 2 r for the facet side of kN).
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from .kernels import (E_FRICTION, F_ENERGY, F_ROT, FF_W, OK, _apply_on_sphere, _bin, _capped_grid,
                      _count_elastic_energy, _grow_i, _keep_contact_state, _shear_update, _sphere_point_vel, pair_stiffness)


@njit(cache=True, error_model="numpy")
def closest_on_triangle(p, a, b, c):
    """Closest point to p on triangle abc and its barycentric weights (Ericson, RTCD 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = ab @ ap
    d2 = ac @ ap
    if d1 <= 0.0 and d2 <= 0.0:
        return a.copy(), 1.0, 0.0, 0.0
    bp = p - b
    d3 = ab @ bp
    d4 = ac @ bp
    if d3 >= 0.0 and d4 <= d3:
        return b.copy(), 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return a + v * ab, 1.0 - v, v, 0.0
    cp = p - c
    d5 = ab @ cp
    d6 = ac @ cp
    if d6 >= 0.0 and d5 <= d6:
        return c.copy(), 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return a + w * ac, 1.0 - w, 0.0, w
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return b + w * (c - b), 0.0, 1.0 - w, w
    den = 1.0 / (va + vb + vc)
    v = vb * den
    w = vc * den
    return a + ab * v + ac * w, 1.0 - v - w, v, w


@njit(cache=True, error_model="numpy")
def build_facet_pairs(pos, rad, young, pois, tanphi, mat, nodes, tris, fmat, skin, old_fij, old_ff):
    """Candidate (sphere, facet) pairs: sphere within skin of the facet's bounding box."""
    n = pos.shape[0]
    k = tris.shape[0]
    rmax = 0.0
    for i in range(n):
        rmax = max(rmax, rad[i])
    cut = rmax + skin
    # grid of spheres; each facet scans the cells its enlarged box covers
    lo, nc, cw = _capped_grid(pos, n, cut)
    cell_of, count, order = _bin(pos, lo, cw, nc, False)
    cap = max(16, 4 * k)
    fij = np.zeros((cap, 3), np.int64)
    ff = np.zeros((cap, FF_W))
    m = 0
    cmin = np.empty(3, np.int64)
    cmax = np.empty(3, np.int64)
    for f in range(k):
        for a in range(3):
            bmin = min(nodes[tris[f, 0], a], nodes[tris[f, 1], a], nodes[tris[f, 2], a]) - cut
            bmax = max(nodes[tris[f, 0], a], nodes[tris[f, 1], a], nodes[tris[f, 2], a]) + cut
            cmin[a] = min(max(int(np.floor((bmin - lo[a]) / cw[a])), 0), nc[a] - 1)
            cmax[a] = min(max(int(np.floor((bmax - lo[a]) / cw[a])), 0), nc[a] - 1)
            if bmax < lo[a] or bmin > lo[a] + nc[a] * cw[a]:
                cmax[a] = cmin[a] - 1           # box misses the grid
        for x in range(cmin[0], cmax[0] + 1):
            for y in range(cmin[1], cmax[1] + 1):
                for z in range(cmin[2], cmax[2] + 1):
                    kk = (x * nc[1] + y) * nc[2] + z
                    for t in range(count[kk], count[kk + 1]):
                        i = order[t]
                        cp, w0, w1, w2 = closest_on_triangle(pos[i], nodes[tris[f, 0]], nodes[tris[f, 1]],
                                                             nodes[tris[f, 2]])
                        dd = pos[i] - cp
                        lim = rad[i] + skin
                        if dd @ dd >= lim * lim:
                            continue
                        if m >= fij.shape[0]:
                            fij = _grow_i(fij, m + 1)
                            ff = _grow_i(ff, m + 1)
                        fij[m, 0] = i
                        fij[m, 1] = f
                        fij[m, 2] = 0
                        for a in range(FF_W):
                            ff[m, a] = 0.0
                        mi = mat[i]
                        # YADE Ig2_Facet_Sphere_ScGeom: refR1 = 2 r (facet), refR2 = r
                        kn, ks = pair_stiffness(young[fmat], 2.0 * rad[i], pois[fmat], young[mi], rad[i], pois[mi])
                        ff[m, 6] = kn
                        ff[m, 7] = ks
                        ff[m, 8] = min(tanphi[fmat], tanphi[mi])
                        for q in range(old_fij.shape[0]):
                            if old_fij[q, 0] == i and old_fij[q, 1] == f and old_fij[q, 2] != 0:
                                fij[m, 2] = 1
                                for a in range(6):
                                    ff[m, a] = old_ff[q, a]
                                break
                        m += 1
    return fij[:m].copy(), ff[:m].copy()


@njit(cache=True, error_model="numpy")
def facet_forces(pos, vel, angvel, rad, force, torque, nodes, node_vel, tris, fij, ff, facet_f, facet_m,
                 node_f, dt, flags, energy):
    """Sphere-facet contacts; accumulates the force and moment (about the centroid) on each facet and the
    force on its nodes (barycentric weights of the contact point)."""
    rot = flags[F_ROT] != 0
    track = flags[F_ENERGY] != 0
    facet_f[:] = 0.0
    facet_m[:] = 0.0
    node_f[:] = 0.0
    for k in range(fij.shape[0]):
        i = fij[k, 0]
        f = fij[k, 1]
        a, b, c = tris[f, 0], tris[f, 1], tris[f, 2]
        cp, w0, w1, w2 = closest_on_triangle(pos[i], nodes[a], nodes[b], nodes[c])
        d0, d1, d2 = pos[i, 0] - cp[0], pos[i, 1] - cp[1], pos[i, 2] - cp[2]
        dist2 = d0 * d0 + d1 * d1 + d2 * d2
        r = rad[i]
        if dist2 >= r * r or dist2 == 0.0:
            if fij[k, 2] != 0:
                fij[k, 2] = 0
                ff[k, 0] = 0.0
                ff[k, 1] = 0.0
                ff[k, 2] = 0.0
                ff[k, 9] = 0.0
            continue
        dist = np.sqrt(dist2)
        n0, n1, n2 = d0 / dist, d1 / dist, d2 / dist
        pen = r - dist
        v0, v1, v2 = _sphere_point_vel(vel, angvel, i, n0, n1, n2, r - 0.5 * pen, rot)
        v0 -= w0 * node_vel[a, 0] + w1 * node_vel[b, 0] + w2 * node_vel[c, 0]
        v1 -= w0 * node_vel[a, 1] + w1 * node_vel[b, 1] + w2 * node_vel[c, 1]
        v2 -= w0 * node_vel[a, 2] + w1 * node_vel[b, 2] + w2 * node_vel[c, 2]
        vn = v0 * n0 + v1 * n1 + v2 * n2
        vt0, vt1, vt2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
        kn = ff[k, 6]
        ks = ff[k, 7]
        if fij[k, 2] != 0:
            no0, no1, no2 = ff[k, 3], ff[k, 4], ff[k, 5]
            tw = 0.0
            if rot:
                tw = 0.5 * dt * (no0 * angvel[i, 0] + no1 * angvel[i, 1] + no2 * angvel[i, 2])
            fs0, fs1, fs2 = _shear_update(ff[k, 0], ff[k, 1], ff[k, 2], no0, no1, no2, n0, n1, n2, tw,
                                          vt0, vt1, vt2, ks, dt)
        else:
            fij[k, 2] = 1
            fs0, fs1, fs2 = -ks * vt0 * dt, -ks * vt1 * dt, -ks * vt2 * dt
        fn = kn * pen
        fsq = fs0 * fs0 + fs1 * fs1 + fs2 * fs2
        fmax = fn * ff[k, 8]
        if fsq > fmax * fmax:
            ratio = fmax / np.sqrt(fsq)
            if track and ks > 0.0:
                energy[E_FRICTION] += (1.0 - ratio) * ratio * fsq / ks
            fs0 *= ratio
            fs1 *= ratio
            fs2 *= ratio
        _keep_contact_state(ff, k, fs0, fs1, fs2, n0, n1, n2, fn, 9)
        if track:
            _count_elastic_energy(energy, fn, kn, fs0, fs1, fs2, ks)
        g0, g1, g2 = _apply_on_sphere(i, n0, n1, n2, pen, fn, fs0, fs1, fs2, rad, force, torque, rot)
        # reaction on the facet at the contact point x - (r - pen/2) n
        arm = r - 0.5 * pen
        p0 = pos[i, 0] - arm * n0 - (nodes[a, 0] + nodes[b, 0] + nodes[c, 0]) / 3.0
        p1 = pos[i, 1] - arm * n1 - (nodes[a, 1] + nodes[b, 1] + nodes[c, 1]) / 3.0
        p2 = pos[i, 2] - arm * n2 - (nodes[a, 2] + nodes[b, 2] + nodes[c, 2]) / 3.0
        facet_f[f, 0] -= g0
        facet_f[f, 1] -= g1
        facet_f[f, 2] -= g2
        facet_m[f, 0] -= p1 * g2 - p2 * g1
        facet_m[f, 1] -= p2 * g0 - p0 * g2
        facet_m[f, 2] -= p0 * g1 - p1 * g0
        for q in range(3):
            gq = g0 if q == 0 else (g1 if q == 1 else g2)
            node_f[a, q] -= w0 * gq
            node_f[b, q] -= w1 * gq
            node_f[c, q] -= w2 * gq
    return OK
