"""The compiled step loop: neighbour-list upkeep (Verlet skin), contact passes, Newton integration (the two
parallel regions of a step are in parallel_step.py).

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

from .kernels import (E_CONTACT, E_DAMPING, E_FRICTION, E_KIN, F_CHUNK, F_ENERGY, F_FACETS, F_PERIODIC, F_THREADS,
                      F_TIES, F_WALLS, OK, P_DT, P_SKIN, build_sphere_pairs, wall_candidates)
from .parallel_step import body_chunks, body_phase, chunk_count, cycles, pair_chunks, pair_layout, pair_phase
from .chunk_share import chunk_costs, share_chunks, update_speeds
from .facet_kernels import build_facet_pairs, facet_forces
from .bond_kernels import bond_forces, compact_bonds

# columns of run_steps' ``stamps``: step start, rebuilt (0 / 1), master before / after region A, before / after
# region B, step end; then thread t's region A start, end, region B start, end at ST_THREAD + 4 t
ST_STEP, ST_REBUILT, ST_A0, ST_A1, ST_B0, ST_B1, ST_END, ST_THREAD = range(8)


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


@njit(cache=True)
def _first_failure(sti, stv):
    """(code, body, value) of the first chunk that stopped, or OK."""
    for c in range(sti.shape[0]):
        if sti[c, 0] != OK:
            return sti[c, 0], sti[c, 1], stv[c] if stv.shape[0] else float(sti[c, 2])
    return OK, -1, 0.0


@njit(cache=True, error_model="numpy")
def run_steps(nsteps, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked,
              mat, young, pois, tanphi, params, flags, h, velgrad, energy, pos_ref, h_ref,
              pij, pf, start, pbuf, idx, jstart, slot, wcand, wstart, waxis, wpos, wsense, wkn, wks, wmu, wfs, won,
              nodes, node_vel, nodes_ref, tris, fmat, fij, ff, facet_f, facet_m, node_f, bij, bf, bstart, status,
              counters, tie_k, tie_target, stamps, speeds):
    """Advance ``nsteps`` on flags[F_THREADS] threads (at most numba.get_num_threads(), set by the caller),
    in chunks of flags[F_CHUNK] spheres.
    ``status`` (4,) gets (code, step, body, value); ``counters`` (3,) counts steps, neighbour-list rebuilds
    and bonds broken since the last rebuild (each forces one); ``tie_k`` (n,) and ``tie_target`` (n, 3) are
    the penalty springs of :func:`tie_forces` (used when flags[F_TIES]). ``stamps`` (S, ST_THREAD + 4 T) int64,
    S > 0: cycle stamps of step s into row s % S (``ST_*`` columns, then each thread's start / end of regions A and
    B; loop_account.py reads them); S = 0 records nothing. ``speeds`` (>= T, 2) the threads' speeds in regions A
    and B of the chunk share (``update_speeds``; 0: not measured), read and left updated, so consecutive calls on T
    threads go on from what the last one measured instead of an equal share and one step's figure. Returns the
    (possibly reallocated) pair, layout, candidate and bond arrays."""
    dt = params[P_DT]
    skin = params[P_SKIN]
    walls = flags[F_WALLS] != 0
    facets = flags[F_FACETS] != 0
    periodic = flags[F_PERIODIC] != 0
    track = flags[F_ENERGY] != 0
    n = pos.shape[0]
    nt = max(1, flags[F_THREADS])
    cs = max(1, flags[F_CHUNK])
    nch = chunk_count(n, cs)
    ech = np.zeros((nch, 4))
    sti = np.zeros((nch, 4), np.int64)
    stv = np.zeros(nch)
    no_value = np.zeros(0)
    dch = np.zeros(nch)
    cost = np.zeros((nch, 2))
    tc, tb = np.empty(nch, np.int64), np.zeros(nt + 1, np.int64)
    speed, tt = speeds[:nt], np.zeros((nt, 4), np.int64)
    dmax = 0.0
    for i in range(n):
        d = (pos[i, 0] - pos_ref[i, 0]) ** 2 + (pos[i, 1] - pos_ref[i, 1]) ** 2 + (pos[i, 2] - pos_ref[i, 2]) ** 2
        dmax = max(dmax, d)
    rec = stamps.shape[0] > 0 and stamps.shape[1] >= ST_THREAD + 4 * nt
    row = 0
    for s in range(nsteps):
        if rec:
            row = s % stamps.shape[0]
            stamps[row, ST_STEP] = cycles()
            stamps[row, ST_REBUILT] = 0
        # neighbour lists are valid while no two bodies can have closed the skin
        need = start.shape[0] != n + 1 or counters[2] != 0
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
            jstart, slot, pbuf, idx = pair_layout(pij, n, cs)
            if counters[2] != 0:
                bij, bf, bstart = compact_bonds(bij, bf, n)
                counters[2] = 0
            if facets:
                fij, ff = build_facet_pairs(pos, rad, young, pois, tanphi, mat, nodes, tris, fmat, skin, fij, ff)
                nodes_ref[:] = nodes
            if walls:
                wcand, wstart = wall_candidates(pos, rad, waxis, wpos, skin, won)
            pos_ref[:] = pos
            h_ref[:] = h
            counters[1] += 1
            if rec:
                stamps[row, ST_REBUILT] = 1
        energy[E_CONTACT] = 0.0
        # one thread adds the cross pairs' j side in region A (no pbuf) only when nothing adds to the forces
        # between A and B: bonds, facets and ties come before T threads' gather, so they must before one thread's
        direct = bij.shape[0] == 0 and not facets and flags[F_TIES] == 0
        if nt > 1:
            chunk_costs(n, cs, start, wstart, sti, cost)
            share_chunks(nt, cost, speed, tc, tb)
            if rec:
                stamps[row, ST_A0] = cycles()
            pair_phase(nt, tc, tb, pos, vel, angvel, rad, force, torque, pij, pf, start, pbuf, slot, idx, h, velgrad, dt,
                       flags, ech, sti, tt)
        else:
            if rec:
                stamps[row, ST_A0] = tt[0, 0] = cycles()
            pair_chunks(0, nch, pos, vel, angvel, rad, force, torque, pij, pf, start, pbuf, slot, idx, h, velgrad, dt, flags,
                        ech, sti, direct)
            if rec:
                tt[0, 1] = cycles()
        if rec:
            stamps[row, ST_A1] = cycles()
        code, b1, b2 = _first_failure(sti, no_value)
        if code != OK:
            _report(status, code, counters[0], b1, b2)
            return pij, pf, start, pbuf, idx, jstart, slot, wcand, wstart, fij, ff, bij, bf, bstart
        if bij.shape[0] > 0:
            code, b1, b2, broke = bond_forces(pos, vel, angvel, rad, force, torque, bij, bf, dt, flags, energy)
            counters[2] += broke
            if code != OK:
                _report(status, code, counters[0], b1, b2)
                return pij, pf, start, pbuf, idx, jstart, slot, wcand, wstart, fij, ff, bij, bf, bstart
        if facets:
            facet_forces(pos, vel, angvel, rad, force, torque, nodes, node_vel, tris, fij, ff, facet_f, facet_m,
                         node_f, dt, flags, energy)
        if flags[F_TIES] != 0:
            tie_forces(pos, force, tie_k, tie_target)
        if rec:
            stamps[row, ST_B0] = cycles()
        if nt > 1:
            body_phase(nt, tc, tb, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked,
                       params, flags, velgrad, pos_ref, pbuf, jstart, wcand, wstart, waxis, wpos, wsense, wkn,
                       wks, wmu, wfs, won, ech, sti, stv, dch, tt)
            if rec:
                stamps[row, ST_B1] = cycles()
            update_speeds(nt, cost, tc, tb, tt, speed)
        else:
            if rec:
                tt[0, 2] = cycles()
            body_chunks(0, nch, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked,
                        params, flags, velgrad, pos_ref, pbuf, jstart, wcand, wstart, waxis, wpos, wsense, wkn,
                        wks, wmu, wfs, won, ech, sti, stv, dch, direct)
            if rec:
                stamps[row, ST_B1] = tt[0, 3] = cycles()
        if rec:
            for t in range(nt):
                for a in range(4):
                    stamps[row, ST_THREAD + 4 * t + a] = tt[t, a]
        code, body, value = _first_failure(sti, stv)
        if code != OK:
            _report(status, code, counters[0], body, value)
            return pij, pf, start, pbuf, idx, jstart, slot, wcand, wstart, fij, ff, bij, bf, bstart
        dmax = 0.0
        for c in range(nch):
            dmax = max(dmax, dch[c])
        if track:
            ek = 0.0
            for c in range(nch):
                energy[E_CONTACT] += ech[c, E_CONTACT]
                energy[E_FRICTION] += ech[c, E_FRICTION]
                energy[E_DAMPING] += ech[c, E_DAMPING]
                ek += ech[c, E_KIN]
            energy[E_KIN] = ek
        if facets:
            for q in range(nodes.shape[0]):
                for a in range(3):
                    nodes[q, a] += dt * node_vel[q, a]
        if periodic:
            h[:] = h + dt * (velgrad @ h)
        counters[0] += 1
        if rec:
            stamps[row, ST_END] = cycles()
    status[0] = OK
    return pij, pf, start, pbuf, idx, jstart, slot, wcand, wstart, fij, ff, bij, bf, bstart
