"""Cohesive (bonded) sphere-sphere contacts of the builtin engine: YADE's CohFrictMat / CohFrictPhys with
Law2_ScGeom6D_CohFrictPhys_CohesionMoment as the YADE backend sets it up (fragile, no moment law,
cohesionDisablesFriction false):
- a bond carries ``Fn = kN * un`` of either sign; it breaks for good when the tension ``-Fn`` exceeds the
  normal strength ``min(normal_cohesion) * min(r1, r2)**2`` (the pair then stops interacting in that step,
  as YADE erases the interaction), or when the shear force exceeds ``shear strength + Fn tan(phi)`` (the
  shear force is then capped at ``max(0, Fn tan phi)``, a tensile normal force dropped, and the contact
  lives on as a plain frictional one);
- the shear force is the frictional one (rotated with the normal, incremented by ``-kT v_t dt``), with no
  cap below that strength; v_t scales the centres' relative velocity by (r1 + r2) / |x2 - x1| as YADE's
  ScGeom::getIncidentVel does (the frictional pass leaves that factor out, a 1e-4 effect at its overlaps).

Bonds live in their own list ``bij (b, 3)`` = (i, j, state), rows sorted by i (CSR through ``bstart``),
``bf (b, BF_W)`` = a ``pf`` row of the contact list + (normal strength, shear strength), so the frictional
contact pass keeps its hot loop and a scene without bonds pays nothing. The list outlives neighbour-list
rebuilds (``build_sphere_pairs`` leaves bonded pairs out), so a bonded pair opened wider than the Verlet
skin still interacts. A broken bond asks for a rebuild, which hands a still-compressed contact over to
the contact list with its shear history; ``compact_bonds`` then drops the broken rows.
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from .kernels import (BF_W, BOND_GONE, BOND_HANDOFF, BOND_ON, COINCIDENT, E_FRICTION, F_ENERGY, F_ROT,
                      FAST, OK, _count_elastic_energy, _keep_contact_state, _shear_update)

BF_NSTRENGTH, BF_SSTRENGTH = BF_W - 2, BF_W - 1


@njit(cache=True, error_model="numpy", fastmath=FAST)
def bond_forces(pos, vel, angvel, rad, force, torque, bij, bf, dt, flags, energy):
    """Forces of the intact bonds (non-periodic). Returns (status, body, other, bonds broken now)."""
    rot = flags[F_ROT] != 0
    track = flags[F_ENERGY] != 0
    broke = 0
    for k in range(bij.shape[0]):
        if bij[k, 2] != BOND_ON:
            continue
        i = bij[k, 0]
        j = bij[k, 1]
        ri = rad[i]
        rj = rad[j]
        d0 = pos[j, 0] - pos[i, 0]
        d1 = pos[j, 1] - pos[i, 1]
        d2 = pos[j, 2] - pos[i, 2]
        dist2 = d0 * d0 + d1 * d1 + d2 * d2
        if dist2 == 0.0:
            return COINCIDENT, i, j, broke
        dist = np.sqrt(dist2)
        n0, n1, n2 = d0 / dist, d1 / dist, d2 / dist
        pen = ri + rj - dist
        kn = bf[k, 6]
        ks = bf[k, 7]
        fn = kn * pen
        if -fn > bf[k, BF_NSTRENGTH]:
            # tensile failure: YADE's law returns false and the interaction is erased in this step
            bij[k, 2] = BOND_GONE
            for a in range(3):
                bf[k, a] = 0.0
            bf[k, 12] = 0.0
            broke += 1
            continue
        # lever arms r1 n and -r2 n as in the frictional pass, plus YADE's ScGeom::getIncidentVel factor
        # alpha = (r1 + r2) / (r1 + r2 - un) on the centres' relative velocity (matters for an open bond)
        alpha = (ri + rj) / dist
        v0 = alpha * (vel[j, 0] - vel[i, 0])
        v1 = alpha * (vel[j, 1] - vel[i, 1])
        v2 = alpha * (vel[j, 2] - vel[i, 2])
        tw = 0.0
        no0, no1, no2 = bf[k, 3], bf[k, 4], bf[k, 5]
        if rot:
            w0 = ri * angvel[i, 0] + rj * angvel[j, 0]
            w1 = ri * angvel[i, 1] + rj * angvel[j, 1]
            w2 = ri * angvel[i, 2] + rj * angvel[j, 2]
            v0 -= w1 * n2 - w2 * n1
            v1 -= w2 * n0 - w0 * n2
            v2 -= w0 * n1 - w1 * n0
            tw = 0.5 * dt * (no0 * (angvel[i, 0] + angvel[j, 0]) + no1 * (angvel[i, 1] + angvel[j, 1])
                             + no2 * (angvel[i, 2] + angvel[j, 2]))
        vn = v0 * n0 + v1 * n1 + v2 * n2
        fs0, fs1, fs2 = _shear_update(bf[k, 0], bf[k, 1], bf[k, 2], no0, no1, no2, n0, n1, n2, tw,
                                      v0 - vn * n0, v1 - vn * n1, v2 - vn * n2, ks, dt)
        fsq = fs0 * fs0 + fs1 * fs1 + fs2 * fs2 if ks > 0.0 else 0.0
        tanphi = bf[k, 8]
        maxfs = max(0.0, bf[k, BF_SSTRENGTH] + fn * tanphi)
        if fsq > maxfs * maxfs:
            # shear failure: from now on a frictional contact (tension dropped), handed to the contact list
            bij[k, 2] = BOND_HANDOFF
            broke += 1
            maxfs = max(0.0, fn * tanphi)
            fn = max(fn, 0.0)
            ratio = maxfs / np.sqrt(fsq)
            if track:
                energy[E_FRICTION] += (1.0 - ratio) * ratio * fsq / ks
            fs0 *= ratio
            fs1 *= ratio
            fs2 *= ratio
        _keep_contact_state(bf, k, fs0, fs1, fs2, n0, n1, n2, fn, 12)
        if track:
            _count_elastic_energy(energy, fn, kn, fs0, fs1, fs2, ks)
        f0 = -fn * n0 - fs0          # on sphere i
        f1 = -fn * n1 - fs1
        f2 = -fn * n2 - fs2
        force[i, 0] += f0
        force[i, 1] += f1
        force[i, 2] += f2
        force[j, 0] -= f0
        force[j, 1] -= f1
        force[j, 2] -= f2
        if rot:
            c0 = n1 * f2 - n2 * f1
            c1 = n2 * f0 - n0 * f2
            c2 = n0 * f1 - n1 * f0
            ai = ri - 0.5 * pen
            aj = rj - 0.5 * pen
            torque[i, 0] += ai * c0
            torque[i, 1] += ai * c1
            torque[i, 2] += ai * c2
            torque[j, 0] += aj * c0
            torque[j, 1] += aj * c1
            torque[j, 2] += aj * c2
    return OK, -1, -1, broke


@njit(cache=True, error_model="numpy")
def compact_bonds(bij, bf, n):
    """Drop the broken bonds (after the rebuild that handed their contacts over); rows stay sorted by i."""
    keep = 0
    for k in range(bij.shape[0]):
        keep += bij[k, 2] == BOND_ON
    nij = np.empty((keep, 3), np.int64)
    nf = np.empty((keep, BF_W))
    bstart = np.zeros(n + 1, np.int64)
    m = 0
    for k in range(bij.shape[0]):
        if bij[k, 2] == BOND_ON:
            nij[m] = bij[k]
            nf[m] = bf[k]
            bstart[bij[k, 0] + 1] += 1
            m += 1
    for i in range(n):
        bstart[i + 1] += bstart[i]
    return nij, nf, bstart


def initial_bonds(pij: np.ndarray, pf: np.ndarray, pos: np.ndarray, rad: np.ndarray, mat: np.ndarray,
                  bonding: np.ndarray, normal_cohesion: np.ndarray, shear_cohesion: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bonds between touching spheres (|x2 - x1| <= r1 + r2, YADE's Ig2_Sphere_Sphere_ScGeom6D test at the
    first step) whose materials both bond (``bonding[mat]``), from candidate pairs ``pij`` / ``pf`` (rows
    sorted by i, stiffness and friction filled in by ``build_sphere_pairs``). Strengths follow YADE's
    CohFrictPhys: ``min(cohesion1, cohesion2) * min(r1, r2)**2``."""
    n = len(rad)
    i, j = pij[:, 0], pij[:, 1]
    d = pos[j] - pos[i]
    dist = np.sqrt((d ** 2).sum(1))
    mi, mj = mat[i], mat[j]
    sel = (dist ** 2 <= (rad[i] + rad[j]) ** 2) & bonding[mi] & bonding[mj] & (dist > 0)
    i, j, d, dist, mi, mj = i[sel], j[sel], d[sel], dist[sel], mi[sel], mj[sel]
    bij = np.zeros((len(i), 3), np.int64)
    bij[:, 0], bij[:, 1], bij[:, 2] = i, j, BOND_ON
    bf = np.zeros((len(i), BF_W))
    bf[:, 3:6] = d / dist[:, None]
    bf[:, 6:9] = pf[sel, 6:9]
    r2 = np.minimum(rad[i], rad[j]) ** 2
    bf[:, BF_NSTRENGTH] = np.minimum(normal_cohesion[mi], normal_cohesion[mj]) * r2
    bf[:, BF_SSTRENGTH] = np.minimum(shear_cohesion[mi], shear_cohesion[mj]) * r2
    bstart = np.zeros(n + 1, np.int64)
    np.add.at(bstart, i + 1, 1)
    return bij, bf, np.cumsum(bstart)
