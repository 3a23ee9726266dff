"""The compiled step loop: neighbour-list upkeep (Verlet skin), contact passes, Newton integration.

One call advances many steps without returning to Python, so the per-step overhead is that of the
kernels alone. Passes a scene does not need are skipped by flags (no wall pass without walls, no facet
pass without facets, no torque / rotation update when every rotation is blocked, no cell update or
wrap without a periodic cell, no bond pass without intact CohFrictMat bonds; a broken bond forces one
rebuild, which hands a still-touching contact to the frictional list).
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from .kernels import (BLOWUP, E_CONTACT, E_DAMPING, E_KIN, F_DAMP, F_ENERGY, F_FACETS, F_PERIODIC, F_ROT,
                      F_THREADS, F_TIES, F_WALLS, NONFINITE, OK, P_DAMP, P_DT, P_GX, P_GY, P_GZ, P_SKIN, build_sphere_pairs,
                      sphere_pair_forces, sphere_pair_forces_parallel, wall_candidates, wall_forces)
from .facet_kernels import build_facet_pairs, facet_forces
from .bond_kernels import bond_forces, compact_bonds

BLOCK_ROT = 8 | 16 | 32


@njit(cache=True, error_model="numpy")
def _dof(v, acc, free, damping, dt, m, track):
    """One degree of freedom: Cundall-damped acceleration (free = 0 for a blocked DOF), the new
    velocity, and (when tracked) the damping work and the kinetic energy at the step. Branch-free:
    the sign of a (v + a dt / 2) is random across bodies."""
    s = acc * (v + 0.5 * dt * acc)
    accd = acc * free * (1.0 - damping * (np.float64(s > 0.0) - np.float64(s < 0.0)))
    vn = v + dt * accd
    ed = 0.0
    ke = 0.0
    if track:
        ed = m * (acc * free - accd) * (v + 0.5 * dt * accd) * dt
        vm = 0.5 * (v + vn)
        ke = 0.5 * m * vm * vm
    return vn, ed, ke


@njit(cache=True, error_model="numpy")
def integrate(pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked, params,
              flags, velgrad, energy, pos_ref):
    """Leapfrog (eq. 10) with Cundall damping. Returns (status, body, value, max squared drift)."""
    dt = params[P_DT]
    damping = params[P_DAMP] if flags[F_DAMP] != 0 else 0.0
    gx, gy, gz = params[P_GX], params[P_GY], params[P_GZ]
    rot = flags[F_ROT] != 0
    periodic = flags[F_PERIODIC] != 0
    track = flags[F_ENERGY] != 0
    ke = 0.0
    edamp = 0.0
    maxd2 = 0.0
    for i in range(pos.shape[0]):
        bm = blocked[i]
        mi = mass[i]
        im = inv_mass[i]
        f0 = force[i, 0] + ext_force[i, 0]
        f1 = force[i, 1] + ext_force[i, 1]
        f2 = force[i, 2] + ext_force[i, 2]
        if not np.isfinite(f0 + f1 + f2):
            return NONFINITE, i, f0 + f1 + f2, maxd2
        v0, e0, k0 = _dof(vel[i, 0], f0 * im + gx, 1.0 - (bm & 1), damping, dt, mi, track)
        v1, e1, k1 = _dof(vel[i, 1], f1 * im + gy, 1.0 - ((bm >> 1) & 1), damping, dt, mi, track)
        v2, e2, k2 = _dof(vel[i, 2], f2 * im + gz, 1.0 - ((bm >> 2) & 1), damping, dt, mi, track)
        vel[i, 0] = v0
        vel[i, 1] = v1
        vel[i, 2] = v2
        if periodic:
            x0, x1, x2 = pos[i, 0], pos[i, 1], pos[i, 2]
            pos[i, 0] += dt * (v0 + velgrad[0, 0] * x0 + velgrad[0, 1] * x1 + velgrad[0, 2] * x2)
            pos[i, 1] += dt * (v1 + velgrad[1, 0] * x0 + velgrad[1, 1] * x1 + velgrad[1, 2] * x2)
            pos[i, 2] += dt * (v2 + velgrad[2, 0] * x0 + velgrad[2, 1] * x1 + velgrad[2, 2] * x2)
        else:
            pos[i, 0] += dt * v0
            pos[i, 1] += dt * v1
            pos[i, 2] += dt * v2
        if track:
            edamp += e0 + e1 + e2
            ke += k0 + k1 + k2
        s2 = v0 * v0 + v1 * v1 + v2 * v2
        if s2 * dt * dt > 0.25 * rad[i] * rad[i]:
            return BLOWUP, i, np.sqrt(s2), maxd2
        if rot and (bm & BLOCK_ROT) != BLOCK_ROT:
            ii = inv_inertia[i]
            t0, t1, t2 = torque[i, 0], torque[i, 1], torque[i, 2]
            if not np.isfinite(t0 + t1 + t2):
                return NONFINITE, i, t0 + t1 + t2, maxd2
            w0, e0, k0 = _dof(angvel[i, 0], t0 * ii, 1.0 - ((bm >> 3) & 1), damping, dt, 1.0 / ii, track)
            w1, e1, k1 = _dof(angvel[i, 1], t1 * ii, 1.0 - ((bm >> 4) & 1), damping, dt, 1.0 / ii, track)
            w2, e2, k2 = _dof(angvel[i, 2], t2 * ii, 1.0 - ((bm >> 5) & 1), damping, dt, 1.0 / ii, track)
            angvel[i, 0] = w0
            angvel[i, 1] = w1
            angvel[i, 2] = w2
            if track:
                edamp += e0 + e1 + e2
                ke += k0 + k1 + k2
        d0 = pos[i, 0] - pos_ref[i, 0]
        d1 = pos[i, 1] - pos_ref[i, 1]
        d2 = pos[i, 2] - pos_ref[i, 2]
        maxd2 = max(maxd2, d0 * d0 + d1 * d1 + d2 * d2)
    if track:
        energy[E_KIN] = ke
        energy[E_DAMPING] += edamp
    return OK, -1, 0.0, maxd2


@njit(cache=True, error_model="numpy")
def tie_forces(pos, force, tie_k, tie_target):
    """Per-particle penalty springs toward a target position (the Arlequin tie): f = k (target - x) for
    every sphere with k > 0 (k = 0 leaves the sphere untied)."""
    for i in range(pos.shape[0]):
        k = tie_k[i]
        if k != 0.0:
            for a in range(3):
                force[i, a] += k * (tie_target[i, a] - pos[i, a])


@njit(cache=True, error_model="numpy")
def wrap_into_cell(pos, h):
    hinv = np.linalg.inv(h)
    for i in range(pos.shape[0]):
        s = hinv @ pos[i]
        s = s - np.floor(s)
        pos[i] = h @ s


@njit(cache=True)
def _report(status, code, step, body, value):
    """Why the loop stopped: (code, step, body, value) for the backend to turn into a message."""
    status[0] = code
    status[1] = step
    status[2] = body
    status[3] = value


@njit(cache=True, error_model="numpy")
def run_steps(nsteps, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked,
              mat, young, pois, tanphi, params, flags, h, velgrad, energy, pos_ref, h_ref,
              pij, pf, start, wcand, waxis, wpos, wsense, wkn, wks, wmu, wfs, won,
              nodes, node_vel, nodes_ref, tris, fmat, fij, ff, facet_f, facet_m, node_f, bij, bf, bstart, status,
              counters, tie_k, tie_target):
    """Advance ``nsteps``. ``status`` (4,) gets (code, step, body, value); ``counters`` (3,) counts
    steps, neighbour-list rebuilds and bonds broken since the last rebuild (each forces one); ``tie_k`` (n,)
    and ``tie_target`` (n, 3) are the penalty springs of :func:`tie_forces` (used when flags[F_TIES]). Returns the
    (possibly reallocated) pair, candidate and bond arrays."""
    dt = params[P_DT]
    skin = params[P_SKIN]
    walls = flags[F_WALLS] != 0
    facets = flags[F_FACETS] != 0
    periodic = flags[F_PERIODIC] != 0
    dmax = 0.0
    for i in range(pos.shape[0]):
        d = (pos[i, 0] - pos_ref[i, 0]) ** 2 + (pos[i, 1] - pos_ref[i, 1]) ** 2 + (pos[i, 2] - pos_ref[i, 2]) ** 2
        dmax = max(dmax, d)
    for s in range(nsteps):
        # neighbour lists are valid while no two bodies can have closed the skin
        need = start.shape[0] != pos.shape[0] + 1 or counters[2] != 0
        if not need:
            drift = 2.0 * np.sqrt(dmax)
            if periodic:
                for c in range(3):
                    drift += np.sqrt((h[0, c] - h_ref[0, c]) ** 2 + (h[1, c] - h_ref[1, c]) ** 2
                                     + (h[2, c] - h_ref[2, c]) ** 2)
            if facets:
                nmax = 0.0
                for q in range(nodes.shape[0]):
                    d = ((nodes[q, 0] - nodes_ref[q, 0]) ** 2 + (nodes[q, 1] - nodes_ref[q, 1]) ** 2
                         + (nodes[q, 2] - nodes_ref[q, 2]) ** 2)
                    nmax = max(nmax, d)
                drift = max(drift, np.sqrt(dmax) + np.sqrt(nmax))
            need = drift > skin
        if need:
            if periodic:
                wrap_into_cell(pos, h)
            pij, pf, start = build_sphere_pairs(pos, rad, young, pois, tanphi, mat, skin, h, periodic, pij, pf, start,
                                                bij, bf, bstart)
            if counters[2] != 0:
                bij, bf, bstart = compact_bonds(bij, bf, pos.shape[0])
                counters[2] = 0
            if facets:
                fij, ff = build_facet_pairs(pos, rad, young, pois, tanphi, mat, nodes, tris, fmat, skin, fij, ff)
                nodes_ref[:] = nodes
            if walls:
                wcand = wall_candidates(pos, rad, waxis, wpos, skin, won)
            pos_ref[:] = pos
            h_ref[:] = h
            counters[1] += 1
        force[:] = 0.0
        torque[:] = 0.0
        energy[E_CONTACT] = 0.0
        if flags[F_THREADS] > 1:
            code, b1, b2 = sphere_pair_forces_parallel(pos, vel, angvel, rad, force, torque, pij, pf, h, velgrad, dt,
                                                       flags, energy, flags[F_THREADS])
        else:
            code, b1, b2 = sphere_pair_forces(pos, vel, angvel, rad, force, torque, pij, pf, h, velgrad, dt, flags,
                                              energy)
        if code != OK:
            _report(status, code, counters[0], b1, b2)
            return pij, pf, start, wcand, fij, ff, bij, bf, bstart
        if bij.shape[0] > 0:
            code, b1, b2, broke = bond_forces(pos, vel, angvel, rad, force, torque, bij, bf, dt, flags, energy)
            counters[2] += broke
            if code != OK:
                _report(status, code, counters[0], b1, b2)
                return pij, pf, start, wcand, fij, ff, bij, bf, bstart
        if walls:
            wall_forces(pos, vel, angvel, rad, force, torque, wcand, waxis, wpos, wsense, wkn, wks, wmu, wfs, won,
                        dt, flags, energy)
        if facets:
            facet_forces(pos, vel, angvel, rad, force, torque, nodes, node_vel, tris, fij, ff, facet_f, facet_m,
                         node_f, dt, flags, energy)
        if flags[F_TIES] != 0:
            tie_forces(pos, force, tie_k, tie_target)
        code, body, value, dmax = integrate(pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia,
                                         rad, blocked, params, flags, velgrad, energy, pos_ref)
        if code != OK:
            _report(status, code, counters[0], body, value)
            return pij, pf, start, wcand, fij, ff, bij, bf, bstart
        if facets:
            for q in range(nodes.shape[0]):
                for a in range(3):
                    nodes[q, a] += dt * node_vel[q, a]
        if periodic:
            h[:] = h + dt * (velgrad @ h)
        counters[0] += 1
    status[0] = OK
    return pij, pf, start, wcand, fij, ff, bij, bf, bstart
