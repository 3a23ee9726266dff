"""The two parallel regions of a step: sphere-sphere contact forces, then per sphere the force sum, walls
and the leapfrog update.

Work is cut into chunks of consecutive spheres (Morton order, so a chunk is a compact blob) whose size
depends on the sphere count only, never on the thread count. Each step shares the chunks among the threads
by their estimated cost and the threads' measured speeds (chunk_share.py;
one share for both regions, not necessarily contiguous; which thread runs a chunk changes no number). Every
array element has one writer, so there are no atomics and no per-thread force copies:

- region A (``pair_phase``), per chunk: the touching test of the chunk's candidate rows (pairs i < j, i in
  the chunk), the contact law, the forces added to both spheres when j is in the chunk too (both owned),
  else to i, and the force and torque on j stored in the pair's ``pbuf`` row (the pair is owned);
- serial between the regions: bonds and facets (rare in large scenes), adding into force / torque;
- region B (``body_phase``), per chunk: the wall contacts, then sphere p sums its rows of ``pbuf`` (the
  cross-chunk pairs where it is j, in ascending pair index) and is integrated; kinetic energy, damping work and the
  largest drift are summed / maxed per chunk.

Sums run in an order fixed by the chunking, never by the threads, so a chunked run is bit-identical for
every thread count (``tests/dem/test_builtin_threads.py``). An engine configured for one thread uses a
single chunk of all spheres: the loop of before the chunking, as fast, and equal to the chunked run to
round-off (other summation order). Two parallel regions per step is the minimum for
this scheme: B reads what every chunk of A wrote. On one thread the same chunk loops run without a
parallel region (``pair_chunks`` / ``body_chunks`` with ``direct``), the last chunk first, adding the cross pairs'
j side straight into sphere j in the order B's gather would (``pair_layout``): bit-identical to T threads, and
as cheap as the one-chunk loop (the buffer's writes and gather cost a chunked engine on one thread +10-15 % in
region A and ~40 µs of region B at 10k).
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from llvmlite import ir
from numba import njit, prange
from numba.core import cgutils, types
from numba.extending import intrinsic

from .kernels import (BLOWUP, COINCIDENT, E_CONTACT, E_DAMPING, E_FRICTION, E_KIN, F_CHUNK, F_DAMP, F_ENERGY,
                      F_PERIODIC,
                      F_ROT, FAST, NONFINITE, OK, P_DAMP, P_DT, P_GX, P_GY, P_GZ, _keep_contact_state, _shear_update, wall_forces)

CHUNK_MIN, CHUNK_MAX, CHUNKS = 256, 2048, 8    # spheres per chunk: ~n / 8, in [256, 2048]
PB_W = 6             # pbuf row: force (3) and torque (3) on sphere j of the pair
BLOCK_ROT = 8 | 16 | 32


@njit(cache=True)
def chunk_size(n):
    """Spheres per chunk of a multi-threaded engine: the unit of work and of every reduction. It depends on n
    only, never on the number of threads that run it; larger chunks keep more pairs inside one chunk
    (scattered directly, not through pbuf). A single-threaded engine uses one chunk of n (today's loop)."""
    return max(CHUNK_MIN, min(CHUNK_MAX, n // CHUNKS))


@njit(cache=True)
def chunk_count(n, cs):
    return (n + cs - 1) // cs


@intrinsic
def cycles(typingctx):
    """The CPU's cycle counter (``llvm.readcyclecounter``: rdtsc on x86-64, the virtual counter on arm64; 0 on a
    target without one, and then every thread keeps speed 1)."""
    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(64), []),
                                            "llvm.readcyclecounter")
        return builder.call(fn, [])
    return types.int64(), codegen


@intrinsic
def _rounded(typingctx, x):
    """``x`` as computed, behind ``llvm.arithmetic.fence``: the fast-math flags of the code around it may not fuse
    it into a later add (``contract`` would turn ``t + a * c`` into one fma, rounded once, where pbuf holds
    ``a * c`` rounded and region B adds it) nor reassociate across it."""
    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.DoubleType(), [ir.DoubleType()]),
                                            "llvm.arithmetic.fence.f64")
        return builder.call(fn, args)
    return types.float64(types.float64), codegen


@njit(cache=True)
def pair_layout(pij, n, cs):
    """The pairs whose j lies in another chunk than i (cross pairs), by j: ``slot[k]`` is cross pair k's row of
    ``pbuf``, rows jstart[p]..jstart[p + 1] are those with j == p, the last chunk of i first and in ascending k
    within a chunk (a counting sort, so the order is fixed), so region B reads pbuf in order; slot -1 for a pair
    inside a chunk. That order is the one in which a single thread running the chunks last first adds the same
    forces straight into sphere p (``pair_chunks`` with ``direct``): both give p the same sum, bit for bit. Returns
    (jstart, slot, zeroed pbuf, compaction scratch)."""
    m = pij.shape[0]
    chunk = np.empty(n, np.int64)   # each sphere's chunk, looked up: a division by cs per pair cost 2.7x the time
    for c in range(chunk_count(n, cs)):
        chunk[c * cs:min(n, (c + 1) * cs)] = c
    jstart = np.zeros(n + 1, np.int64)
    for k in range(m):
        if chunk[pij[k, 1]] != chunk[pij[k, 0]]:
            jstart[pij[k, 1] + 1] += 1
    for p in range(n):
        jstart[p + 1] += jstart[p]
    fill = jstart[:-1].copy()
    slot = np.full(m, -1, np.int64)
    k1 = m
    while k1 > 0:                   # rows are sorted by i: a chunk's rows are contiguous; the last chunk first
        c = chunk[pij[k1 - 1, 0]]
        k0 = k1 - 1
        while k0 > 0 and chunk[pij[k0 - 1, 0]] == c:
            k0 -= 1
        for k in range(k0, k1):
            j = pij[k, 1]
            if chunk[j] != c:
                slot[k] = fill[j]
                fill[j] += 1
        k1 = k0
    return jstart, slot, np.zeros((jstart[n], PB_W)), np.empty(m, np.int64)


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _touching(k0, k1, idx, pos, rad, pij, pf, pbuf, slot, h, periodic):
    """Compacts the touching candidates of rows k0..k1 into idx[k0:], without a data-dependent branch (about
    half touch, in no predictable order); returns the end. A contact that opened loses its history and its
    pbuf row, so ``pbuf`` is zero on every pair that does not touch (region B sums it unconditionally)."""
    cnt = k0
    for k in range(k0, k1):
        i = pij[k, 0]
        j = pij[k, 1]
        d0 = pos[j, 0] - pos[i, 0]
        d1 = pos[j, 1] - pos[i, 1]
        d2 = pos[j, 2] - pos[i, 2]
        if periodic:
            s0, s1, s2 = pf[k, 9], pf[k, 10], pf[k, 11]
            d0 += h[0, 0] * s0 + h[0, 1] * s1 + h[0, 2] * s2
            d1 += h[1, 0] * s0 + h[1, 1] * s1 + h[1, 2] * s2
            d2 += h[2, 0] * s0 + h[2, 1] * s1 + h[2, 2] * s2
        rr = rad[i] + rad[j]
        touch = d0 * d0 + d1 * d1 + d2 * d2 < rr * rr
        idx[cnt] = k
        cnt += touch
        if pij[k, 2] > touch:
            pij[k, 2] = 0
            pf[k, 0] = 0.0
            pf[k, 1] = 0.0
            pf[k, 2] = 0.0
            pf[k, 12] = 0.0
            if slot[k] >= 0:
                for a in range(PB_W):
                    pbuf[slot[k], a] = 0.0
    return cnt


@njit(cache=True, error_model="numpy", fastmath=FAST)
def _pair_rows(c, i0, i1, q0, q1, idx, pos, vel, angvel, rad, force, torque, pij, pf, pbuf, slot, h, velgrad, dt, flags,
               ech, own_end):
    """Contact law for the touching pairs idx[q0:q1] of spheres i0..i1 (the chunk): their force / torque from
    these pairs, the j side of a pair into j's force / torque when j < ``own_end`` (i1: j in the chunk; n: one
    thread, which has run j's chunk already), else into pbuf; the chunk's energies into ech[c]. The j side is
    added as pbuf would hold it (each product rounded, ``_rounded``), so that a pair adds the same bits to j
    either way (inside the chunk the add may fuse, as it always did). ``own_end`` is a bound, not a flag: a flag would let LLVM compile the loop twice (unswitching),
    and two fast-math compilations of one loop need not round alike."""
    rot = flags[F_ROT] != 0
    periodic = flags[F_PERIODIC] != 0
    track = flags[F_ENERGY] != 0
    for i in range(i0, i1):
        for a in range(3):
            force[i, a] = 0.0
            torque[i, a] = 0.0
    efric = 0.0
    econ = 0.0
    # rows are sorted by i: sphere i's data and force/torque sums stay in registers along its row
    cur = -1
    xi0 = xi1 = xi2 = vi0 = vi1 = vi2 = wi0 = wi1 = wi2 = ri = 0.0
    fi0 = fi1 = fi2 = ti0 = ti1 = ti2 = 0.0
    # q == q1 only flushes the last row. The flush is written here, not in a helper: a call (even one LLVM or
    # numba inlines) increfed and decrefed force and torque per sphere row, 4 atomic operations per sphere and
    # step on two refcounts every thread of region A shares (their cache lines bounced between the cores)
    for q in range(q0, q1 + 1):
        last = q == q1
        k = idx[q] if not last else 0
        i = pij[k, 0] if not last else -1
        if last or i != cur:
            if cur >= 0:
                force[cur, 0] += fi0
                force[cur, 1] += fi1
                force[cur, 2] += fi2
                torque[cur, 0] += ti0
                torque[cur, 1] += ti1
                torque[cur, 2] += ti2
            if last:
                break
            fi0 = fi1 = fi2 = ti0 = ti1 = ti2 = 0.0
            cur = i
            xi0, xi1, xi2 = pos[i, 0], pos[i, 1], pos[i, 2]
            vi0, vi1, vi2 = vel[i, 0], vel[i, 1], vel[i, 2]
            wi0, wi1, wi2 = angvel[i, 0], angvel[i, 1], angvel[i, 2]
            ri = rad[i]
        j = pij[k, 1]
        d0 = pos[j, 0] - xi0
        d1 = pos[j, 1] - xi1
        d2 = pos[j, 2] - xi2
        if periodic:
            s0, s1, s2 = pf[k, 9], pf[k, 10], pf[k, 11]
            d0 += h[0, 0] * s0 + h[0, 1] * s1 + h[0, 2] * s2
            d1 += h[1, 0] * s0 + h[1, 1] * s1 + h[1, 2] * s2
            d2 += h[2, 0] * s0 + h[2, 1] * s1 + h[2, 2] * s2
        rj = rad[j]
        dist2 = d0 * d0 + d1 * d1 + d2 * d2
        rr = ri + rj
        if dist2 == 0.0:
            return COINCIDENT, i, j
        dist = np.sqrt(dist2)
        inv = 1.0 / dist
        n0, n1, n2 = d0 * inv, d1 * inv, d2 * inv
        pen = rr - dist
        # relative velocity of the contact point (2 relative to 1), lever arms r1 n and -r2 n
        v0 = vel[j, 0] - vi0
        v1 = vel[j, 1] - vi1
        v2 = vel[j, 2] - vi2
        if periodic:
            v0 += velgrad[0, 0] * d0 + velgrad[0, 1] * d1 + velgrad[0, 2] * d2
            v1 += velgrad[1, 0] * d0 + velgrad[1, 1] * d1 + velgrad[1, 2] * d2
            v2 += velgrad[2, 0] * d0 + velgrad[2, 1] * d1 + velgrad[2, 2] * d2
        tw = 0.0
        if rot:
            w0 = ri * wi0 + rj * angvel[j, 0]
            w1 = ri * wi1 + rj * angvel[j, 1]
            w2 = ri * wi2 + rj * angvel[j, 2]
            # -(w x n): omega_j x (-rj n) - omega_i x (ri n) = -(ri wi + rj wj) x n
            v0 -= w1 * n2 - w2 * n1
            v1 -= w2 * n0 - w0 * n2
            v2 -= w0 * n1 - w1 * n0
        vn = v0 * n0 + v1 * n1 + v2 * n2
        vt0, vt1, vt2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
        kn = pf[k, 6]
        ks = pf[k, 7]
        # a new contact has zero shear force, which the rotation leaves at zero: no branch needed
        pij[k, 2] = 1
        no0, no1, no2 = pf[k, 3], pf[k, 4], pf[k, 5]
        if rot:
            tw = 0.5 * dt * (no0 * (wi0 + angvel[j, 0]) + no1 * (wi1 + angvel[j, 1]) + no2 * (wi2 + angvel[j, 2]))
        fs0, fs1, fs2 = _shear_update(pf[k, 0], pf[k, 1], pf[k, 2], no0, no1, no2, n0, n1, n2, tw,
                                      vt0, vt1, vt2, ks, dt)
        fn = kn * pen
        fsq = fs0 * fs0 + fs1 * fs1 + fs2 * fs2
        fmax = fn * pf[k, 8]
        # Coulomb cap without a branch (sliding contacts come in no predictable order)
        ratio = min(1.0, fmax / np.sqrt(fsq + 1e-300))
        if track and ks > 0.0:
            # YADE's plastic dissipation: (trial - capped) . capped / kT
            efric += (1.0 - ratio) * ratio * fsq / ks
        fs0 *= ratio
        fs1 *= ratio
        fs2 *= ratio
        _keep_contact_state(pf, k, fs0, fs1, fs2, n0, n1, n2, fn, 12)
        if track:
            econ += 0.5 * fn * fn / kn
            if ks > 0.0:
                econ += 0.5 * (fs0 * fs0 + fs1 * fs1 + fs2 * fs2) / ks
        # force on sphere 1 (i): -Fn n - Fs
        f0 = -fn * n0 - fs0
        f1 = -fn * n1 - fs1
        f2 = -fn * n2 - fs2
        fi0 += f0
        fi1 += f1
        fi2 += f2
        # j in this chunk (or, on one thread, in a chunk that ran): its force is ours to add to; else the chunk that
        # owns j gathers it from pbuf
        own = j < own_end
        mine = j < i1
        if mine:
            force[j, 0] -= f0
            force[j, 1] -= f1
            force[j, 2] -= f2
        elif own:
            force[j, 0] -= _rounded(f0)
            force[j, 1] -= _rounded(f1)
            force[j, 2] -= _rounded(f2)
        else:
            r = slot[k]
            pbuf[r, 0] = -f0
            pbuf[r, 1] = -f1
            pbuf[r, 2] = -f2
        if rot:
            # torque on both = (r - pen/2) n x F1
            c0 = n1 * f2 - n2 * f1
            c1 = n2 * f0 - n0 * f2
            c2 = n0 * f1 - n1 * f0
            ai = ri - 0.5 * pen
            aj = rj - 0.5 * pen
            ti0 += ai * c0
            ti1 += ai * c1
            ti2 += ai * c2
            if mine:
                torque[j, 0] += aj * c0
                torque[j, 1] += aj * c1
                torque[j, 2] += aj * c2
            elif own:
                torque[j, 0] += _rounded(aj * c0)
                torque[j, 1] += _rounded(aj * c1)
                torque[j, 2] += _rounded(aj * c2)
            else:
                pbuf[r, 3] = aj * c0
                pbuf[r, 4] = aj * c1
                pbuf[r, 5] = aj * c2
    ech[c, E_CONTACT] = econ
    ech[c, E_FRICTION] = efric
    return OK, -1, -1


@njit(cache=True, error_model="numpy", fastmath=FAST)
def pair_chunks(c0, c1, pos, vel, angvel, rad, force, torque, pij, pf, start, pbuf, slot, idx, h, velgrad, dt, flags, ech,
                sti, direct=False):
    """Region A for chunks c0..c1, the last first; chunk c's status (code, body, other) and its touching pairs go to
    sti[c]. ``direct`` (one thread runs them all): the j side of a cross pair goes straight into sphere j, whose
    chunk ran before, in the order region B's pbuf gather adds it (``pair_layout``), so pbuf is not written
    and region B gathers nothing (``body_chunks``' ``direct``): the same numbers as on T threads, without the
    cost of the buffer."""
    n = pos.shape[0]
    periodic = flags[F_PERIODIC] != 0
    cs = flags[F_CHUNK]
    for c in range(c1 - 1, c0 - 1, -1):
        i0 = c * cs
        i1 = min(n, i0 + cs)
        k0 = start[i0]
        q1 = _touching(k0, start[i1], idx, pos, rad, pij, pf, pbuf, slot, h, periodic)
        code, b1, b2 = _pair_rows(c, i0, i1, k0, q1, idx, pos, vel, angvel, rad, force, torque, pij, pf, pbuf, slot, h,
                                  velgrad, dt, flags, ech, n if direct else i1)
        sti[c, 0] = code
        sti[c, 1] = b1
        sti[c, 2] = b2
        sti[c, 3] = q1 - k0


@njit(cache=True, error_model="numpy", parallel=True)
def pair_phase(nt, tc, tb, pos, vel, angvel, rad, force, torque, pij, pf, start, pbuf, slot, idx, h, velgrad, dt,
               flags, ech, sti, tt):
    """Region A on ``nt`` threads, chunks tc[tb[t]:tb[t + 1]] on thread t (``share_chunks``); its start and end
    cycles to tt[t, :2]."""
    for t in prange(nt):
        tt[t, 0] = cycles()
        for q in range(tb[t], tb[t + 1]):
            pair_chunks(tc[q], tc[q] + 1, pos, vel, angvel, rad, force, torque, pij, pf, start, pbuf, slot, idx, h,
                        velgrad, dt, flags, ech, sti)
        tt[t, 1] = cycles()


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
def _gather(i0, i1, force, torque, pbuf, jstart):
    """Spheres i0..i1 add their rows of pbuf (the cross pairs where they are j, in ``pair_layout``'s order) to
    their force / torque."""
    for i in range(i0, i1):
        r0, r1 = jstart[i], jstart[i + 1]
        if r1 == r0:
            continue
        g0, g1, g2 = force[i, 0], force[i, 1], force[i, 2]
        h0, h1, h2 = torque[i, 0], torque[i, 1], torque[i, 2]
        for r in range(r0, r1):
            g0 += pbuf[r, 0]
            g1 += pbuf[r, 1]
            g2 += pbuf[r, 2]
            h0 += pbuf[r, 3]
            h1 += pbuf[r, 4]
            h2 += pbuf[r, 5]
        force[i, 0] = g0
        force[i, 1] = g1
        force[i, 2] = g2
        torque[i, 0] = h0
        torque[i, 1] = h1
        torque[i, 2] = h2


@njit(cache=True, error_model="numpy")
def _integrate(i0, i1, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked, params,
               flags, velgrad, pos_ref):
    """Spheres i0..i1: leapfrog (eq. 10) with Cundall
    damping. Returns (status, body, value, kinetic energy,
    damping work, largest squared drift from pos_ref). Strict math: it holds the NaN checks (reassoc would
    fold x - x to 0). The loop is inside: a call per sphere, with the reference counting of its array
    arguments, was 15x slower."""
    dt = params[P_DT]
    damping = params[P_DAMP] if flags[F_DAMP] != 0 else 0.0
    gx, gy, gz = params[P_GX], params[P_GY], params[P_GZ]
    rot = flags[F_ROT] != 0
    periodic = flags[F_PERIODIC] != 0
    track = flags[F_ENERGY] != 0
    ke = 0.0
    edamp = 0.0
    maxd2 = 0.0
    for i in range(i0, i1):
        g0, g1, g2 = force[i, 0], force[i, 1], force[i, 2]
        h0, h1, h2 = torque[i, 0], torque[i, 1], torque[i, 2]
        bm = blocked[i]
        mi = mass[i]
        im = inv_mass[i]
        f0 = g0 + ext_force[i, 0]
        f1 = g1 + ext_force[i, 1]
        f2 = g2 + ext_force[i, 2]
        if not np.isfinite(f0 + f1 + f2):
            return NONFINITE, i, f0 + f1 + f2, ke, edamp, maxd2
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
            return BLOWUP, i, np.sqrt(s2), ke, edamp, maxd2
        if rot and (bm & BLOCK_ROT) != BLOCK_ROT:
            ii = inv_inertia[i]
            t0, t1, t2 = h0, h1, h2
            if not np.isfinite(t0 + t1 + t2):
                return NONFINITE, i, t0 + t1 + t2, ke, edamp, maxd2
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
    return OK, -1, 0.0, ke, edamp, maxd2


@njit(cache=True, error_model="numpy")
def body_chunks(c0, c1, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked, params,
                flags, velgrad, pos_ref, pbuf, jstart, wcand, wstart, waxis, wpos, wsense, wkn, wks, wmu, wfs,
                won, ech, sti, stv, dch, direct=False):
    """Region B for chunks c0..c1: the pbuf gather (none when ``direct``: region A added the cross pairs itself,
    ``pair_chunks``), the wall contacts (after the cross pairs either way: one order of the sums), the update.
    Chunk c's status goes to sti[c] / stv[c] (code, body; value), its largest squared drift to dch[c]."""
    n = pos.shape[0]
    cs = flags[F_CHUNK]
    for c in range(c0, c1):
        i0 = c * cs
        i1 = min(n, i0 + cs)
        if not direct:
            _gather(i0, i1, force, torque, pbuf, jstart)
        if wcand.shape[0] > 0:
            wall_forces(wstart[i0], wstart[i1], pos, vel, angvel, rad, force, torque, wcand, waxis, wpos, wsense, wkn,
                        wks, wmu, wfs, won, params[P_DT], flags, ech[c])
        code, body, value, ke, ed, dmax = _integrate(i0, i1, pos, vel, angvel, force, torque, ext_force, mass,
                                                     inv_mass, inv_inertia, rad, blocked, params, flags, velgrad,
                                                     pos_ref)
        sti[c, 0] = code
        sti[c, 1] = body
        stv[c] = value
        ech[c, E_KIN] = ke
        ech[c, E_DAMPING] = ed
        dch[c] = dmax


@njit(cache=True, error_model="numpy", parallel=True)
def body_phase(nt, tc, tb, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia, rad, blocked,
               params, flags, velgrad, pos_ref, pbuf, jstart, wcand, wstart, waxis, wpos, wsense, wkn, wks, wmu, wfs,
               won, ech, sti, stv, dch, tt):
    """Region B on ``nt`` threads, chunks tc[tb[t]:tb[t + 1]] on thread t (``share_chunks``); its start and end
    cycles to tt[t, 2:]."""
    for t in prange(nt):
        tt[t, 2] = cycles()
        for q in range(tb[t], tb[t + 1]):
            body_chunks(tc[q], tc[q] + 1, pos, vel, angvel, force, torque, ext_force, mass, inv_mass, inv_inertia,
                        rad, blocked, params, flags, velgrad, pos_ref, pbuf, jstart, wcand, wstart, waxis, wpos,
                        wsense, wkn, wks, wmu, wfs, won, ech, sti, stv, dch)
        tt[t, 3] = cycles()
