"""How the chunks of a multi-threaded step (parallel_step.py) are shared among the threads: each chunk's estimated
cost in regions A and B (``chunk_costs``), the threads' measured speeds in each region (``update_speeds``), and the
share with the shortest predicted step (``share_chunks``). Which thread runs a chunk changes no number, so the share
may follow cost and speed step by step.
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit


# A chunk's cost in ns, fitted to single-chunk timings of the 10k deposition (residual < 1.5 %): region A 9.4 per
# candidate pair + 42 per touching pair + 0.9 per sphere, region B 39 per sphere + 33 per wall candidate (the
# pbuf gather is in the noise). Only the ratios matter.
NS_CANDIDATE, NS_TOUCHING, NS_SPHERE_A, NS_SPHERE_B, NS_WALL = 9.4, 42.0, 0.9, 39.0, 33.0


REGION_COSTS = True    # chunk_costs gives (A, B) per chunk (phase_profile.py reads older commits' single cost too)


@njit(cache=True)
def chunk_costs(n, cs, start, wstart, sti, w):
    """Estimated cost of each chunk in a step, w[c, 0] in region A (its candidates, its touching pairs of the last
    step, which ``pair_chunks`` leaves in sti[c, 3], and spheres) and w[c, 1] in region B (spheres and wall
    candidates). Both regions share the chunks the same way (a chunk that changed threads between A and B would
    move its force rows to the other core's cache), so the share balances both (``share_chunks``)."""
    walls = wstart.shape[0] == n + 1
    for c in range(w.shape[0]):
        i0 = c * cs
        i1 = min(n, i0 + cs)
        w[c, 0] = NS_CANDIDATE * (start[i1] - start[i0]) + NS_TOUCHING * sti[c, 3] + NS_SPHERE_A * (i1 - i0)
        w[c, 1] = NS_SPHERE_B * (i1 - i0)
        if walls:
            w[c, 1] += NS_WALL * (wstart[i1] - wstart[i0])


SHARE_KEEP = 0.02     # the last step's share stays while its predicted step is at most this much longer than a
                      # fresh one's


@njit(cache=True)
def _span(nt, w, rate, owner, load):
    """The predicted time of both regions under the share ``owner`` (chunk -> thread): each region ends with its
    slowest thread (cost over speed). ``load`` (nt, 2) is scratch, left with the threads' loads."""
    load[:] = 0.0
    for c in range(w.shape[0]):
        load[owner[c], 0] += w[c, 0]
        load[owner[c], 1] += w[c, 1]
    return _span_of(nt, rate, load)


@njit(cache=True)
def _span_of(nt, rate, load):
    top_a = top_b = 0.0
    for t in range(nt):
        top_a = max(top_a, load[t, 0] / rate[t, 0])
        top_b = max(top_b, load[t, 1] / rate[t, 1])
    return top_a + top_b


SWAP_CHUNKS_MAX = 64      # chunk swaps are tried up to this many chunks (n^2 pairs); single moves always
EXACT_CHUNKS_MAX = 10     # two threads and at most this many chunks: every share is tried (2^10 in Gray order)


@njit(cache=True)
def _shift(load, t, u, a, b):
    """Cost (a, b) of regions A and B from thread t's load to thread u's."""
    load[t, 0] -= a
    load[t, 1] -= b
    load[u, 0] += a
    load[u, 1] += b


@njit(cache=True)
def _balance_regions(nt, w, rate, owner, load):
    """Improves the share ``owner`` by moving one chunk to another thread or swapping two chunks of two threads
    while that shortens the predicted step (``_span``): the longest-first share balances the sum of the regions'
    costs, and a chunk with more walls and fewer pairs than the others loads region B where it unloads A (10k
    deposition, 2 threads: thread 0 25-80 us longer in A in most steps and 11-30 us shorter in B; each region waits
    for its slower thread). Returns the span."""
    nch = w.shape[0]
    best = _span(nt, w, rate, owner, load)
    for _ in range(8):
        improved = False
        for c in range(nch):
            t = owner[c]
            for u in range(nt):
                if u == t:
                    continue
                _shift(load, t, u, w[c, 0], w[c, 1])
                span = _span_of(nt, rate, load)
                if span < best * (1.0 - 1e-9):
                    best, t, improved = span, u, True
                    owner[c] = u
                else:
                    _shift(load, u, t, w[c, 0], w[c, 1])
        if nch <= SWAP_CHUNKS_MAX:
            for c in range(nch):
                for d in range(c + 1, nch):
                    t, u = owner[c], owner[d]
                    if t == u:
                        continue
                    da, db = w[d, 0] - w[c, 0], w[d, 1] - w[c, 1]      # t gives c and takes d, u the reverse
                    _shift(load, u, t, da, db)
                    span = _span_of(nt, rate, load)
                    if span < best * (1.0 - 1e-9):
                        best, improved = span, True
                        owner[c], owner[d] = u, t
                    else:
                        _shift(load, t, u, da, db)
        if not improved:
            break
    return best


@njit(cache=True)
def _best_of_all_pairs(w, rate, owner, load):
    """The share of the chunks between two threads with the shortest predicted step, every one tried (Gray order:
    one chunk changes thread from one share to the next); left in ``owner``. Returns its span."""
    nch = w.shape[0]
    owner[:] = 0                                 # every chunk on thread 0 first
    best, best_mask, mask = _span(2, w, rate, owner, load), 0, 0
    for k in range(1, 1 << nch):
        c = 0
        while not (k >> c) & 1:
            c += 1
        t = (mask >> c) & 1
        _shift(load, t, 1 - t, w[c, 0], w[c, 1])
        mask ^= 1 << c
        span = _span_of(2, rate, load)
        if span < best * (1.0 - 1e-9):
            best, best_mask = span, mask
    for c in range(nch):
        owner[c] = (best_mask >> c) & 1
    return best


@njit(cache=True)
def share_chunks(nt, w, speed, tc, tb):
    """Chunks to threads by their costs ``w`` (nch, 2: regions A and B, ``chunk_costs``) and the threads' speeds
    ``speed`` (nt, 2: in each region, ``update_speeds``), so that the step's predicted time (each region waits for
    its slowest thread) is short: on two threads and at most EXACT_CHUNKS_MAX chunks the best of all shares; else
    longest first (by the sum of both regions) to the thread that would finish it first, then moves and swaps of
    chunks that balance each region (``_balance_regions``). Thread t runs chunks tc[tb[t]:tb[t + 1]], ascending.
    The chunks need not be contiguous: which thread runs a chunk changes no number, so the share may follow cost
    and speed step by step. A contiguous cut could only split the 10k scene's 8 chunks 4 + 4, 53 / 47 % of region
    A's time. The share in tc / tb on entry (the last step's; tb[nt] == 0: none) stays unless the fresh one's
    predicted step is more than SHARE_KEEP shorter (STICKY_SHARE)."""
    nch = w.shape[0]
    owner = np.empty(nch, np.int64)
    load = np.zeros((nt, 2))
    rate = np.ones((nt, 2))                 # a region's speeds not all measured yet: all equal there
    for r in range(2):
        if speed[:nt, r].min() > 0.0:
            rate[:, r] = speed[:nt, r]
    if nt == 2 and nch <= EXACT_CHUNKS_MAX:
        fresh = _best_of_all_pairs(w, rate, owner, load)
    else:
        total, lpt = w[:, 0] + w[:, 1], np.zeros(nt)
        for c in np.argsort(-total, kind="mergesort"):
            t = np.argmin(lpt + w[c, 0] / rate[:, 0] + w[c, 1] / rate[:, 1])     # predicted ends, both regions
            owner[c] = t
            lpt[t] += w[c, 0] / rate[t, 0] + w[c, 1] / rate[t, 1]
        fresh = _balance_regions(nt, w, rate, owner, load)
    if tb[nt] == nch and nch > 0:                 # tb[0] is 0 by construction
        last = np.empty(nch, np.int64)
        for t in range(nt):
            for q in range(tb[t], tb[t + 1]):
                last[tc[q]] = t
        if _span(nt, w, rate, last, load) <= (1.0 + SHARE_KEEP) * fresh:
            return
    tb[:] = 0
    for c in range(nch):
        tb[owner[c] + 1] += 1
    for t in range(nt):
        tb[t + 1] += tb[t]
    fill = tb[:nt].copy()
    for c in range(nch):
        tc[fill[owner[c]]] = c
        fill[owner[c]] += 1


# STICKY_SHARE: a chunk that changes threads takes its spheres, pairs and pbuf rows to the other core's cache.
# Made afresh every step, the share moved a chunk between the 2 threads in 35 % of the 10k deposition's steps, all 8
# of them whenever the two threads' measured speeds swapped order by noise (equal cores); kept, in 1 %. The step's
# critical path did not change measurably on the loaded box (old / new 1.00, interleaved in one process).


SPEED_GAIN = 0.05        # weight of the last step in a thread's speed (exponential average over ~20 steps: one
                         # step's noise must not move a chunk to the other thread)


@njit(cache=True)
def update_speeds(nt, w, tc, tb, tt, speed):
    """Each thread's speed in each region (``speed`` (nt, 2): estimated cost per cycle it was busy in region A, B;
    ``tt``: its start and end cycles), averaged over steps: a thread on a slower core (a host sibling busy, a core
    shared with another process) gets fewer chunks, and a thread slower in one region only (at 50k the same
    thread ran region A 8 % longer than the other over a whole run while region B was even) is weighed there. One
    step's figure moves the average by at most 2x (a thread descheduled mid-region says little about the next
    step); speeds stay within 4x of the fastest. 0: not measured yet (the first measurement sets it; only the
    ratios count)."""
    for r in range(2):
        for t in range(nt):
            busy = tt[t, 2 * r + 1] - tt[t, 2 * r]
            if busy <= 0 or tb[t + 1] == tb[t]:
                continue
            est = 0.0
            for q in range(tb[t], tb[t + 1]):
                est += w[tc[q], r]
            if est <= 0.0:
                continue
            if speed[t, r] <= 0.0:
                speed[t, r] = est / busy
            else:
                speed[t, r] += SPEED_GAIN * (min(2.0 * speed[t, r], max(0.5 * speed[t, r], est / busy)) - speed[t, r])
        top = speed[:nt, r].max()
        for t in range(nt):
            if speed[t, r] > 0.0:
                speed[t, r] = max(speed[t, r], 0.25 * top)
