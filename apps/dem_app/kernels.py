"""numba kernels of the builtin DEM engine: neighbour search and the contact laws (the step: steploop.py, parallel_step.py).

Physics follows YADE's FrictMat / FrictPhys / Law2_ScGeom_FrictPhys_CundallStrack / NewtonIntegrator so
that both backends agree (see ``scene.py``):
- normal force ``Fn = kN * penetration``; the shear force is rotated with the contact normal
  (ScGeom::rotate), incremented by ``-kT * v_t * dt`` and capped at ``Fn * tan(phi)`` (Coulomb);
- sphere-sphere relative velocity uses ``r1 n`` / ``-r2 n`` lever arms (avoidGranularRatcheting); walls
  and facets use the contact point ``x - (r - pen/2) n``;
- Cundall damping scales each acceleration component (gravity included, as YADE does) by
  ``1 - damping * sign(a * (v + a dt / 2))``; blocked DOFs get zero acceleration and keep their velocity.

Data layout (all float64 / int64, C-contiguous):
- sphere pairs: ``pij (m, 3)`` = (i, j, touching) with i < j, rows sorted by i (CSR by i through
  ``start``); ``pf (m, 13)`` = shear force (3), normal (3), kN, kT, tan(phi), image shift (3,
  integer cell multiples of a periodic cell, else 0), normal force magnitude;
- facet pairs: ``fij (q, 3)`` = (sphere, facet, touching); ``ff (q, 10)`` = shear (3), normal (3), kN, kT,
  tan phi, normal force;
- walls: ``wfs (n, nw, 4)`` shear force and normal force, ``won (n, nw)`` touching flags per sphere and wall;
- cohesive bonds (CohFrictMat, ``bond_kernels.py``): ``bij (b, 3)`` = (i, j, state), ``bf (b, BF_W)`` = a
  ``pf`` row + normal and shear strength; bonded pairs are kept out of ``pij``.
The step loop returns a status (0 ok, 1 non-finite value, 2 velocity blow-up, 3 coincident centres)
with the step, body and value that caused it.
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit, prange

# fast-math for the contact kernels only (FMA contraction, reciprocals, reassociation; no nnan/ninf): ~15 %
# faster. The integrator, which holds the NaN checks, stays strict (reassoc would fold x - x to 0).
FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}

# params indices
P_DT, P_DAMP, P_GX, P_GY, P_GZ, P_SKIN = 0, 1, 2, 3, 4, 5
# flags indices
F_WALLS, F_FACETS, F_ROT, F_PERIODIC, F_ENERGY, F_DAMP, F_THREADS, F_CHUNK, F_TIES = 0, 1, 2, 3, 4, 5, 6, 7, 8
N_FLAGS = 9
# energy accumulator indices
E_KIN, E_CONTACT, E_FRICTION, E_DAMPING = 0, 1, 2, 3
# status
OK, NONFINITE, BLOWUP, COINCIDENT = 0, 1, 2, 3
PF_W, FF_W = 13, 10
# cohesive bonds (bond_kernels.py): bij[:, 2] state; bf rows = a pf row + normal and shear strength
BOND_GONE, BOND_ON, BOND_HANDOFF = 0, 1, 2
BF_W = PF_W + 2


@njit(cache=True, error_model="numpy")
def pair_stiffness(e1, r1, nu1, e2, r2, nu2):
    """YADE Ip2_FrictMat_FrictMat_FrictPhys: harmonic means of E r and of E r nu."""
    kn = 2.0 * e1 * r1 * e2 * r2 / (e1 * r1 + e2 * r2)
    a, b = e1 * r1 * nu1, e2 * r2 * nu2
    ks = 2.0 * a * b / (a + b) if a + b > 0.0 else 0.0
    return kn, ks


@njit(cache=True, error_model="numpy")
def _grow_i(a, need):
    if need <= a.shape[0]:
        return a
    b = np.zeros((max(need, 2 * a.shape[0]), a.shape[1]), a.dtype)
    b[: a.shape[0]] = a
    return b


@njit(cache=True, error_model="numpy")
def _grid_setup(frac, cell_w, n, nc_max):
    """Counting sort of points ``frac`` (n, 3) into a grid of cells of width ``cell_w`` (3,)."""
    lo = np.empty(3)
    nc = np.empty(3, np.int64)
    for a in range(3):
        mn, mx = 1e300, -1e300
        for i in range(n):
            v = frac[i, a]
            mn = min(mn, v)
            mx = max(mx, v)
        if n == 0:
            mn, mx = 0.0, 0.0
        lo[a] = mn
        nc[a] = max(1, min(nc_max, int((mx - mn) / cell_w[a]) + 1))
    return lo, nc


@njit(cache=True)
def _capped_grid(pts, n, width):
    """Grid over the points ``pts`` (n, 3): at most ~(4n)^(1/3) + 1 cells per axis, each at least ``width``
    wide (wider where the cap binds, so a neighbour within ``width`` is always in an adjacent cell).
    Returns (lo, cells per axis, cell widths)."""
    cw = np.full(3, max(width, 1e-300))
    nc_max = max(1, int(round((4.0 * n) ** (1.0 / 3.0))) + 1)
    lo, nc = _grid_setup(pts, cw, n, nc_max)
    for a in range(3):
        mx = -1e300
        for i in range(n):
            mx = max(mx, pts[i, a])
        if n:
            cw[a] = max(width, (mx - lo[a]) / nc[a] * (1.0 + 1e-12))
    return lo, nc, cw


@njit(cache=True, error_model="numpy")
def _cell_axis(v, lo, cw, nc, periodic):
    if periodic:
        return int(np.floor(v * nc)) % nc
    return min(max(int((v - lo) / cw), 0), nc - 1)


@njit(cache=True, error_model="numpy")
def _bin(frac, lo, cw, nc, periodic):
    """Counting sort of the points into the grid: (cell of each point, CSR offsets per cell, points by cell)."""
    n = frac.shape[0]
    ncell = nc[0] * nc[1] * nc[2]
    cell_of = np.empty(n, np.int64)
    count = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        cx = _cell_axis(frac[i, 0], lo[0], cw[0], nc[0], periodic)
        cy = _cell_axis(frac[i, 1], lo[1], cw[1], nc[1], periodic)
        cz = _cell_axis(frac[i, 2], lo[2], cw[2], nc[2], periodic)
        k = (cx * nc[1] + cy) * nc[2] + cz
        cell_of[i] = k
        count[k + 1] += 1
    for k in range(ncell):
        count[k + 1] += count[k]
    order = np.empty(n, np.int64)
    fill = count[:-1].copy()
    for i in range(n):
        k = cell_of[i]
        order[fill[k]] = i
        fill[k] += 1
    return cell_of, count, order


@njit(cache=True, error_model="numpy")
def _stencil(nc_a, periodic):
    if periodic and nc_a < 3:
        return 0, nc_a - 1          # every distinct cell once
    return -1, 1


@njit(cache=True, error_model="numpy", inline="always")   # see INLINE_WHY
def find_bond(bij, bstart, i, j):
    """Row of bond (i, j) in the bond list (CSR by i through ``bstart``), or -1."""
    for q in range(bstart[i], bstart[i + 1]):
        if bij[q, 1] == j:
            return q
    return -1


# INLINE_WHY: the search calls _pair_row once per sphere and _fill_pair once per pair; as calls, each
# increfs and decrefs every array argument (some 40 atomic operations a call on refcounts that both threads
# of the parallel search share, so the cache lines bounce between the cores). Inlined, numba prunes them.
CAND_CAP = 16      # candidates a sphere keeps from the search pass for the fill pass; a fuller row searches again


@njit(cache=True, error_model="numpy", inline="always")   # see INLINE_WHY
def _fill_pair(i, j, m, rad, frac, periodic, young, pois, tanphi, mat, old_pij, old_pf, old_start, bij, bf, bstart,
               pij, pf):
    """Row m = candidate (i, j): stiffness, friction, image shift, and the shear history of a touching old pair
    (same j and image) or of a bond handed off (BOND_HANDOFF)."""
    s0 = s1 = s2 = 0.0
    if periodic:
        s0 = -np.floor(frac[j, 0] - frac[i, 0] + 0.5)
        s1 = -np.floor(frac[j, 1] - frac[i, 1] + 0.5)
        s2 = -np.floor(frac[j, 2] - frac[i, 2] + 0.5)
    pij[m, 0] = i
    pij[m, 1] = j
    pij[m, 2] = 0
    for a in range(PF_W):
        pf[m, a] = 0.0
    mi, mj = mat[i], mat[j]
    kn, ks = pair_stiffness(young[mi], rad[i], pois[mi], young[mj], rad[j], pois[mj])
    pf[m, 6] = kn
    pf[m, 7] = ks
    pf[m, 8] = min(tanphi[mi], tanphi[mj])
    pf[m, 9] = s0
    pf[m, 10] = s1
    pf[m, 11] = s2
    if old_start.shape[0] == rad.shape[0] + 1:
        for q in range(old_start[i], old_start[i + 1]):
            if (old_pij[q, 1] == j and old_pij[q, 2] != 0 and old_pf[q, 9] == s0
                    and old_pf[q, 10] == s1 and old_pf[q, 11] == s2):
                pij[m, 2] = 1
                for a in range(6):
                    pf[m, a] = old_pf[q, a]
                break
    if bij.shape[0] > 0:
        qb = find_bond(bij, bstart, i, j)
        if qb >= 0 and bij[qb, 2] == BOND_HANDOFF:
            pij[m, 2] = 1
            for a in range(6):
                pf[m, a] = bf[qb, a]
            pf[m, 12] = bf[qb, 12]


@njit(cache=True, error_model="numpy")
def _wrap(x, nc_a, periodic):
    """Cell x of an axis of nc_a cells: wrapped into the periodic cell, else -1 past the grid's ends."""
    if periodic:
        return x % nc_a
    return x if 0 <= x < nc_a else -1


@njit(cache=True, error_model="numpy", inline="always")   # see INLINE_WHY
def _pair_row(i, m, fill, pos, rad, frac, h, periodic, skin, cell_of, count, order, nc, st, young, pois, tanphi, mat,
              old_pij, old_pf, old_start, bij, bf, bstart, pij, pf, cand):
    """Candidates j > i of sphere i (gap < skin, not an intact bond), in stencil order: the search pass
    (``fill`` False) counts them and keeps the first CAND_CAP in ``cand[i]`` (CAND_CAP + 1 columns); the fill pass writes them from
    row m on (:func:`_fill_pair`). Returns the count."""
    bonds = bij.shape[0] > 0
    m0 = m
    k = cell_of[i]
    cz = k % nc[2]
    cy = (k // nc[2]) % nc[1]
    cx = k // (nc[1] * nc[2])
    xi, yi, zi = pos[i, 0], pos[i, 1], pos[i, 2]
    fxi, fyi, fzi = frac[i, 0], frac[i, 1], frac[i, 2]
    ri = rad[i]
    for ox in range(st[0, 0], st[0, 1] + 1):
        x = _wrap(cx + ox, nc[0], periodic)
        if x < 0:
            continue
        for oy in range(st[1, 0], st[1, 1] + 1):
            y = _wrap(cy + oy, nc[1], periodic)
            if y < 0:
                continue
            # the stencil's cells along z: one run of consecutive cells (so of ``order``) unless the cell is
            # periodic, where a wrapped neighbour breaks the run and each cell is its own segment
            base = (x * nc[1] + y) * nc[2]
            zlo, zhi = max(cz + st[2, 0], 0), min(cz + st[2, 1], nc[2] - 1)
            for seg in range(st[2, 1] - st[2, 0] + 1 if periodic else 1):
                if periodic:
                    zlo = zhi = _wrap(cz + st[2, 0] + seg, nc[2], periodic)
                t0, t1 = count[base + zlo], count[base + zhi + 1]
                if t1 == t0 or (zlo == zhi and order[t1 - 1] <= i):
                    continue                # a cell holds its spheres in ascending order: none has j > i
                if zlo == zhi:
                    while order[t0] <= i:   # skip those j <= i (ends: the last one is > i)
                        t0 += 1
                for t in range(t0, t1):
                    j = order[t]
                    if periodic:
                        s0 = -np.floor(frac[j, 0] - fxi + 0.5)
                        s1 = -np.floor(frac[j, 1] - fyi + 0.5)
                        s2 = -np.floor(frac[j, 2] - fzi + 0.5)
                        d0 = pos[j, 0] + h[0, 0] * s0 + h[0, 1] * s1 + h[0, 2] * s2 - xi
                        d1 = pos[j, 1] + h[1, 0] * s0 + h[1, 1] * s1 + h[1, 2] * s2 - yi
                        d2 = pos[j, 2] + h[2, 0] * s0 + h[2, 1] * s1 + h[2, 2] * s2 - zi
                    else:                   # the shifts are zero: the same differences, bit for bit
                        d0 = pos[j, 0] - xi
                        d1 = pos[j, 1] - yi
                        d2 = pos[j, 2] - zi
                    lim = ri + rad[j] + skin
                    near = (j > i) & (d0 * d0 + d1 * d1 + d2 * d2 < lim * lim)   # a run holds some j < i
                    if bonds and near:
                        qb = find_bond(bij, bstart, i, j)
                        near = qb < 0 or bij[qb, 2] != BOND_ON
                    if fill:
                        if near:
                            _fill_pair(i, j, m, rad, frac, periodic, young, pois, tanphi, mat, old_pij, old_pf,
                                       old_start, bij, bf, bstart, pij, pf)
                            m += 1
                    else:
                        # branch-free (about one in four is near, in no predictable order): the slot past the
                        # last near one takes every rejected j, and a row fuller than CAND_CAP searches again
                        cand[i, min(m - m0, CAND_CAP)] = j
                        m += near
    return m - m0


@njit(cache=True, error_model="numpy", parallel=True)
def build_sphere_pairs(pos, rad, young, pois, tanphi, mat, skin, h, periodic, old_pij, old_pf, old_start,
                       bij, bf, bstart):
    """Candidate pairs i < j with gap < skin, keeping the shear history of old pairs; rows by i in stencil
    order, the same for any thread count (each row is searched, then filled, by the thread of its sphere; the
    search keeps up to CAND_CAP candidates per sphere, so the fill pass searches again only for fuller rows).

    Periodic: ``pos`` must be wrapped into the cell; the pair's image shift k (integer cell
    multiples) makes ``pos[j] + h k`` the image nearest to ``pos[i]``.
    Bonded pairs (``bij`` state BOND_ON) stay out: the bond pass handles them; a bond that broke in
    shear while in compression (BOND_HANDOFF) enters as a touching frictional contact with its history.
    """
    n = pos.shape[0]
    rmax = 0.0
    for i in range(n):
        rmax = max(rmax, rad[i])
    cut = 2.0 * rmax + skin
    if periodic:
        hinv = np.linalg.inv(h)
        frac = np.empty((n, 3))
        for i in range(n):
            for a in range(3):
                frac[i, a] = hinv[a, 0] * pos[i, 0] + hinv[a, 1] * pos[i, 1] + hinv[a, 2] * pos[i, 2]
        vol = abs(np.linalg.det(h))
        cw = np.empty(3)
        nc = np.empty(3, np.int64)
        lo = np.zeros(3)
        for a in range(3):
            b, c = h[:, (a + 1) % 3], h[:, (a + 2) % 3]
            cr = np.cross(b, c)
            width = vol / np.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2)
            nc[a] = max(1, int(width / cut))
            cw[a] = 1.0 / nc[a]
    else:
        frac = pos
        lo, nc, cw = _capped_grid(pos, n, cut)
    cell_of, count, order = _bin(frac, lo, cw, nc, periodic)
    st = np.empty((3, 2), np.int64)
    for a in range(3):
        st[a, 0], st[a, 1] = _stencil(nc[a], periodic)
    rows = np.zeros(n + 1, np.int64)
    cand = np.empty((n, CAND_CAP + 1), np.int64)
    for i in prange(n):
        rows[i + 1] = _pair_row(i, 0, False, pos, rad, frac, h, periodic, skin, cell_of, count, order, nc, st, young,
                                pois, tanphi, mat, old_pij, old_pf, old_start, bij, bf, bstart, old_pij, old_pf, cand)
    start = np.cumsum(rows)
    pij = np.empty((start[n], 3), np.int64)
    pf = np.empty((start[n], PF_W))
    for i in prange(n):
        c = rows[i + 1]
        if c <= CAND_CAP:
            for q in range(c):
                _fill_pair(i, cand[i, q], start[i] + q, rad, frac, periodic, young, pois, tanphi, mat, old_pij, old_pf,
                           old_start, bij, bf, bstart, pij, pf)
        else:
            _pair_row(i, start[i], True, pos, rad, frac, h, periodic, skin, cell_of, count, order, nc, st, young, pois,
                      tanphi, mat, old_pij, old_pf, old_start, bij, bf, bstart, pij, pf, cand)
    return pij, pf, start


@njit(cache=True, error_model="numpy")
def wall_candidates(pos, rad, waxis, wpos, skin, won):
    """(sphere, wall) pairs within the skin of the wall plane (or touching), sorted by sphere, and their CSR
    ``wstart`` (n + 1): the wall contacts of sphere i are rows wstart[i]..wstart[i + 1]."""
    n = pos.shape[0]
    nw = waxis.shape[0]
    out = np.empty((n * nw, 2), np.int64)
    wstart = np.zeros(n + 1, np.int64)
    m = 0
    for i in range(n):
        wstart[i] = m
        for w in range(nw):
            if won[i, w] != 0 or abs(pos[i, waxis[w]] - wpos[w]) < rad[i] + skin:
                out[m, 0] = i
                out[m, 1] = w
                m += 1
    wstart[n] = m
    return out[:m].copy(), wstart


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _count_elastic_energy(energy, fn, kn, fs0, fs1, fs2, ks):
    """Add a linear contact's stored energy, Fn^2/2kN + |Fs|^2/2kT, to the contact energy."""
    energy[E_CONTACT] += 0.5 * fn * fn / kn
    if ks > 0.0:
        energy[E_CONTACT] += 0.5 * (fs0 * fs0 + fs1 * fs1 + fs2 * fs2) / ks


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _keep_contact_state(hist, k, fs0, fs1, fs2, n0, n1, n2, fn, fn_col):
    """Store a contact's shear force and normal (for the next step's shear update) and its normal force."""
    hist[k, 0] = fs0
    hist[k, 1] = fs1
    hist[k, 2] = fs2
    hist[k, 3] = n0
    hist[k, 4] = n1
    hist[k, 5] = n2
    hist[k, fn_col] = fn


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _shear_update(fs0, fs1, fs2, no0, no1, no2, n0, n1, n2, tw, vt0, vt1, vt2, ks, dt):
    """ScGeom::rotate (normal change and twist about the old normal), then fs -= kT v_t dt."""
    o0 = no1 * n2 - no2 * n1
    o1 = no2 * n0 - no0 * n2
    o2 = no0 * n1 - no1 * n0
    c0 = fs1 * o2 - fs2 * o1
    c1 = fs2 * o0 - fs0 * o2
    c2 = fs0 * o1 - fs1 * o0
    fs0 -= c0
    fs1 -= c1
    fs2 -= c2
    t0, t1, t2 = tw * no0, tw * no1, tw * no2
    c0 = fs1 * t2 - fs2 * t1
    c1 = fs2 * t0 - fs0 * t2
    c2 = fs0 * t1 - fs1 * t0
    fs0 -= c0 + ks * vt0 * dt
    fs1 -= c1 + ks * vt1 * dt
    fs2 -= c2 + ks * vt2 * dt
    return fs0, fs1, fs2


# The wall and facet passes share these. Scalars only, inlined in numba's IR (so compiled under the caller's
# flags, fastmath=FAST in all of them): a helper taking arrays increfs and decrefs each array per call, atomic
# operations that the threads of region B (the wall pass) share.
@njit(cache=True, error_model="numpy", fastmath=FAST, inline="always")
def _contact_load(n0, n1, n2, pen, fn, fs0, fs1, fs2, r):
    """Force Fn n + Fs on a sphere of radius r (n from the wall/facet to the sphere) and its torque from the
    contact point."""
    f0 = fn * n0 + fs0
    f1 = fn * n1 + fs1
    f2 = fn * n2 + fs2
    a = -(r - 0.5 * pen)
    return f0, f1, f2, a * (n1 * f2 - n2 * f1), a * (n2 * f0 - n0 * f2), a * (n0 * f1 - n1 * f0)


@njit(cache=True, error_model="numpy", fastmath=FAST, inline="always")
def _point_vel(v0, v1, v2, w0, w1, w2, n0, n1, n2, arm, rot):
    """Velocity of the point x - arm n of a sphere of velocity v and angular velocity w."""
    if rot:
        v0 -= arm * (w1 * n2 - w2 * n1)
        v1 -= arm * (w2 * n0 - w0 * n2)
        v2 -= arm * (w0 * n1 - w1 * n0)
    return v0, v1, v2


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _apply_on_sphere(i, n0, n1, n2, pen, fn, fs0, fs1, fs2, rad, force, torque, rot):
    """Force Fn n + Fs on sphere i (n from the wall/facet to the sphere); torque from contact point."""
    f0, f1, f2, t0, t1, t2 = _contact_load(n0, n1, n2, pen, fn, fs0, fs1, fs2, rad[i])
    force[i, 0] += f0
    force[i, 1] += f1
    force[i, 2] += f2
    if rot:
        torque[i, 0] += t0
        torque[i, 1] += t1
        torque[i, 2] += t2
    return f0, f1, f2


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _sphere_point_vel(vel, angvel, i, n0, n1, n2, arm, rot):
    """Velocity of the point x_i - arm n of sphere i."""
    return _point_vel(vel[i, 0], vel[i, 1], vel[i, 2], angvel[i, 0], angvel[i, 1], angvel[i, 2], n0, n1, n2, arm,
                      rot)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def wall_forces(q0, q1, pos, vel, angvel, rad, force, torque, wcand, waxis, wpos, wsense, wkn, wks, wmu, wfs, won, dt,
                flags, energy):
    """Sphere-wall candidates q0..q1 (YADE Ig2_Wall_Sphere_ScGeom: normal from the wall to the sphere); adds to
    the spheres' force / torque and to ``energy``."""
    rot = flags[F_ROT] != 0
    track = flags[F_ENERGY] != 0
    for q in range(q0, q1):
        i = wcand[q, 0]
        w = wcand[q, 1]
        ax = waxis[w]
        dist = pos[i, ax] - wpos[w]
        sgn = wsense[w]
        if sgn == 0:
            sgn = 1 if dist > 0.0 else -1
        pen = rad[i] - sgn * dist
        # a new contact needs |dist| < r (YADE), so a one-sided wall does not grab spheres behind it
        if pen <= 0.0 or (won[i, w] == 0 and abs(dist) >= rad[i]):
            if won[i, w] != 0:
                won[i, w] = 0
                wfs[i, w, 0] = 0.0
                wfs[i, w, 1] = 0.0
                wfs[i, w, 2] = 0.0
                wfs[i, w, 3] = 0.0
            continue
        n0 = n1 = n2 = 0.0
        if ax == 0:
            n0 = float(sgn)
        elif ax == 1:
            n1 = float(sgn)
        else:
            n2 = float(sgn)
        kn = wkn[i, w]
        ks = wks[i, w]
        v0, v1, v2 = _point_vel(vel[i, 0], vel[i, 1], vel[i, 2], angvel[i, 0], angvel[i, 1], angvel[i, 2], n0, n1, n2,
                                rad[i] - 0.5 * pen, rot)
        vn = v0 * n0 + v1 * n1 + v2 * n2
        vt0, vt1, vt2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
        if won[i, w] != 0:
            tw = 0.0
            if rot:
                tw = 0.5 * dt * (n0 * angvel[i, 0] + n1 * angvel[i, 1] + n2 * angvel[i, 2])
            fs0, fs1, fs2 = _shear_update(wfs[i, w, 0], wfs[i, w, 1], wfs[i, w, 2], n0, n1, n2, n0, n1, n2,
                                          tw, vt0, vt1, vt2, ks, dt)
        else:
            won[i, w] = 1
            fs0, fs1, fs2 = -ks * vt0 * dt, -ks * vt1 * dt, -ks * vt2 * dt
        # the shear force stored acts on body 1 (the wall) as -Fs; on the sphere as +Fs
        fn = kn * pen
        fsq = fs0 * fs0 + fs1 * fs1 + fs2 * fs2
        fmax = fn * wmu[i, w]
        if fsq > fmax * fmax:
            ratio = fmax / np.sqrt(fsq)
            if track and ks > 0.0:
                energy[E_FRICTION] += (1.0 - ratio) * ratio * fsq / ks
            fs0 *= ratio
            fs1 *= ratio
            fs2 *= ratio
        wfs[i, w, 0] = fs0
        wfs[i, w, 1] = fs1
        wfs[i, w, 2] = fs2
        wfs[i, w, 3] = fn
        if track:
            _count_elastic_energy(energy, fn, kn, fs0, fs1, fs2, ks)
        # relative velocity was sphere - wall, i.e. body 2 - body 1, as in ScGeom; shear sign follows
        # added here, not by _apply_on_sphere: that helper takes the arrays, and even inlined (inline="always")
        # it put 17 NRT increfs and 18 decrefs back into this function's body (0 as written; same bits)
        f0, f1, f2, t0, t1, t2 = _contact_load(n0, n1, n2, pen, fn, fs0, fs1, fs2, rad[i])
        force[i, 0] += f0
        force[i, 1] += f1
        force[i, 2] += f2
        if rot:
            torque[i, 0] += t0
            torque[i, 1] += t1
            torque[i, 2] += t2
