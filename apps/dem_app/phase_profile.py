"""Per-phase CPU times of the builtin step on the bench scene (gravity deposition), robust enough for a
busy box, and the 2-thread speedup they predict:

    python3 -m apps.dem_app.phase_profile [--n 10000] [--commit REV] [--reps 20] [--wake US]

Each phase kernel runs alone on one thread, timed by the process's CPU time (a core shared with other
processes stretches wall time, far less CPU time), all phases called in turn in every round and the min over
rounds kept, so every figure saw the same box: region A (contact forces) and region B (walls, force sum,
update) for the one-chunk engine (one thread) and the chunked one (whole, and each of the two threads'
shares of chunks as ``share_chunks`` splits them), the neighbour-list rebuild (search; layout and wall
candidates) weighted by how often the scene rebuilds, and pieces of whole steps (what they take beyond A
and B is the bookkeeping between the kernels).

Predicted 2-thread step: each region takes its slower thread's run, the rebuild search halves, layout, wall
candidates and bookkeeping stay serial, plus ``--wake`` µs per parallel region for waking the sleeping thread
(OMP_WAIT_POLICY=PASSIVE: ~4 µs measured for an empty region when a core was free). The speedup is the
one-chunk 1-thread step over that; ``serial_fraction`` is Amdahl's s that gives the same speedup. Not in the
model: two threads sharing the memory bandwidth and the caches. ``--commit REV`` profiles that commit's engine
too (git archive, as compare_commits), interleaved with this tree's.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REGIONS_PER_STEP, REGIONS_PER_REBUILD = 2, 2


def _setup(pkg: str, n: int, warmup: int, steps: int) -> tuple[dict, dict]:
    """Package ``pkg``'s engine on the bench scene after ``warmup`` steps: the phase callables by name (each
    leaves the state as it found it, or changes only what the next call overwrites) and the facts of the scene."""
    import numba
    eng = importlib.import_module(f"{pkg}.engine")
    K = importlib.import_module(f"{pkg}.kernels")
    ps = importlib.import_module(f"{pkg}.parallel_step")
    try:                               # the share's own module (older commits kept it in parallel_step)
        share = importlib.import_module(f"{pkg}.chunk_share")
    except ModuleNotFoundError:
        share = ps
    policy = importlib.import_module(f"{pkg}.thread_policy")
    scene, _ = importlib.import_module(f"{pkg}.packing").deposition_scene(n, seed=1)
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    b = eng.BuiltinBackend(scene)
    b.governor = policy.ThreadGovernor(2, n, adaptive=False)
    b.step(warmup)
    snap = b.snapshot()
    r0 = int(b.counters[1])
    b.step(steps)
    rate = (int(b.counters[1]) - r0) / steps
    numba.set_num_threads(1)
    dt, skin = b.params[K.P_DT], b.params[K.P_SKIN]
    engines = {}
    for layout in ("one", "chunked"):
        e = eng.BuiltinBackend(scene)
        e.governor = policy.ThreadGovernor(1 if layout == "one" else 2, n, adaptive=False)
        e.restore(snap)
        e._use_chunks()
        engines[layout] = e
    facts = {"N": n, "rebuilds_per_step": rate}
    calls = {}
    for layout, e in engines.items():
        cs = int(e.flags[K.F_CHUNK])
        nch = ps.chunk_count(n, cs)
        ech, sti, stv, dch = np.zeros((nch, 4)), np.zeros((nch, 4), np.int64), np.zeros(nch), np.zeros(nch)
        keep = [a.copy() for a in (e.pos, e.vel, e.angvel, e.force, e.torque, e.wfs, e.won)]
        shares = {}
        split = hasattr(share, "share_chunks")      # False: an older commit's contiguous thread_bounds
        if layout == "chunked":
            ps.pair_chunks(0, nch, e.pos, e.vel, e.angvel, e.rad, e.force, e.torque, e.pij, e.pf, e.start, e.pbuf,
                           e.slot, e.idx, e.h, e.velgrad, dt, e.flags, ech, sti)     # touching counts for the share
            if split:
                per_region = getattr(share, "REGION_COSTS", False)     # costs and speeds of regions A and B apart
                w = np.zeros((nch, 2)) if per_region else np.zeros(nch)
                tc, tb = np.empty(nch, np.int64), np.zeros(3, np.int64)
                share.chunk_costs(n, cs, e.start, e.wstart, sti, w)
                share.share_chunks(2, w, np.ones((2, 2)) if per_region else np.ones(2), tc, tb)
                shares = [[int(c) for c in tc[tb[t]:tb[t + 1]]] for t in range(2)]
            else:
                tb = ps.thread_bounds(2, n, e.start, cs)
                shares = [list(range(tb[t], tb[t + 1])) for t in range(2)]
            facts.update(chunks=nch, shares=shares, cross_pair_fraction=float(np.mean(e.pij[:, 0] // cs != e.pij[:, 1] // cs)))

        def region_a(chunks, e=e, ech=ech, sti=sti, split=split):
            tc, tb = np.asarray(chunks, np.int64), np.array([0, len(chunks)], np.int64)
            if not split:           # contiguous
                return lambda: ps.pair_chunks(int(tc[0]), int(tc[-1]) + 1, e.pos, e.vel, e.angvel, e.rad, e.force,
                                              e.torque, e.pij, e.pf, e.start, e.pbuf, e.slot, e.idx, e.h, e.velgrad, dt,
                                              e.flags, ech, sti)
            tt = np.zeros((1, 4), np.int64)
            return lambda: ps.pair_phase(1, tc, tb, e.pos, e.vel, e.angvel, e.rad, e.force, e.torque, e.pij, e.pf,
                                         e.start, e.pbuf, e.slot, e.idx, e.h, e.velgrad, dt, e.flags, ech, sti, tt)

        def region_b(chunks, e=e, ech=ech, sti=sti, stv=stv, dch=dch, keep=keep, split=split):
            tc, tb = np.asarray(chunks, np.int64), np.array([0, len(chunks)], np.int64)
            tt = np.zeros((1, 4), np.int64)

            def run():
                args = (e.pos, e.vel, e.angvel, e.force, e.torque, e.ext_force, e.mass, e.inv_mass, e.inv_inertia,
                        e.rad, e.blocked, e.params, e.flags, e.velgrad, e.pos_ref, e.pbuf, e.jstart, e.wcand,
                        e.wstart, e.waxis, e.wpos, e.wsense, e.wkn, e.wks, e.wmu, e.wfs, e.won, ech, sti, stv, dch)
                if split:
                    ps.body_phase(1, tc, tb, *args, tt)
                else:
                    ps.body_chunks(int(tc[0]), int(tc[-1]) + 1, *args)
                for a, k in zip((e.pos, e.vel, e.angvel, e.force, e.torque, e.wfs, e.won), keep):
                    a[...] = k          # back to the same state (the copy is timed as "restore" and taken off)
            return run

        def restore(e=e, keep=keep):
            for a, k in zip((e.pos, e.vel, e.angvel, e.force, e.torque, e.wfs, e.won), keep):
                a[...] = k

        def piece(e=e):
            e._run(STEP_PIECE, 1)
            restore()
            e.counters[0] -= STEP_PIECE

        calls[f"A_{layout}"] = region_a(range(nch))
        calls[f"B_{layout}"] = region_b(range(nch))
        calls[f"restore_{layout}"] = restore
        calls[f"piece_{layout}"] = piece
        if layout == "chunked":
            for t in range(2):
                calls[f"A_t{t}"] = region_a(shares[t])
                calls[f"B_t{t}"] = region_b(shares[t])
            calls["search"] = lambda e=e: K.build_sphere_pairs(e.pos, e.rad, e.young, e.pois, e.tanphi, e.mat, skin,
                                                               e.h, False, e.pij, e.pf, e.start, e.bij, e.bf, e.bstart)
            calls["layout_walls"] = lambda e=e, cs=cs: (ps.pair_layout(e.pij, n, cs),
                                                         K.wall_candidates(e.pos, e.rad, e.waxis, e.wpos, skin, e.won))
    return calls, facts


STEP_PIECE = 10      # steps per timed piece of whole steps (pieces without a rebuild are the fastest: min)


WARM_CALLS = 2       # untimed calls before each timed one: its data in the caches, as in a running step loop


def time_round_robin(calls: dict, reps: int) -> dict:
    """Min CPU seconds of each callable over ``reps`` rounds, every round calling each in turn (all see the same
    box), ``WARM_CALLS`` times untimed, then once timed. Timed cold (right after the other engine's calls), the
    10k one-chunk region A took 1459 µs against 917 warm and 957 inside the running step loop (TSC stamps), and
    the prediction (2.49x) overstated the speedup: the one-chunk kernels lost more to the cold caches than the
    half-size runs of one thread."""
    best = {k: float("inf") for k in calls}
    for _ in range(reps):
        for k, f in calls.items():
            for _ in range(WARM_CALLS):
                f()
            t0 = time.process_time()
            f()
            best[k] = min(best[k], time.process_time() - t0)
    return best


def summarize(t: dict, facts: dict, wake_us: float = 0.0) -> dict:
    """Per-step µs of each phase and the predicted 2-thread step (module docstring) from min CPU times ``t``."""
    rate = facts["rebuilds_per_step"]
    us = {k: 1e6 * v for k, v in t.items()}
    out = dict(facts)
    for lay in ("one", "chunked"):
        out[f"A_{lay}"] = us[f"A_{lay}"]
        out[f"B_{lay}"] = max(0.0, us[f"B_{lay}"] - us[f"restore_{lay}"])
        piece = max(0.0, us[f"piece_{lay}"] - us[f"restore_{lay}"]) / STEP_PIECE
        out[f"bookkeeping_{lay}"] = max(0.0, piece - out[f"A_{lay}"] - out[f"B_{lay}"])
    out["A_2_slowest"] = max(us["A_t0"], us["A_t1"])
    out["B_2_slowest"] = max(us["B_t0"], us["B_t1"]) - us["restore_chunked"]
    out["rebuild_search"] = us["search"] * rate
    out["rebuild_layout_walls"] = us["layout_walls"] * rate
    rebuild = out["rebuild_search"] + out["rebuild_layout_walls"]
    out["step_one"] = out["A_one"] + out["B_one"] + out["bookkeeping_one"] + rebuild
    out["step_chunked"] = out["A_chunked"] + out["B_chunked"] + out["bookkeeping_chunked"] + rebuild
    t2 = (out["A_2_slowest"] + out["B_2_slowest"] + 0.5 * out["rebuild_search"] + out["rebuild_layout_walls"]
          + out["bookkeeping_chunked"] + wake_us * (REGIONS_PER_STEP + REGIONS_PER_REBUILD * rate))
    out["step_2_predicted"] = t2
    out["speedup_2_predicted"] = out["step_one"] / t2
    out["serial_fraction"] = 2.0 / out["speedup_2_predicted"] - 1.0
    return out


def format_profile(p: dict) -> str:
    rows = [("region A (contact forces), one chunk", "A_one"), ("region A, chunked (sum of chunks)", "A_chunked"),
            ("region A, slower of 2 threads", "A_2_slowest"), ("region B (walls, sum, update), one chunk", "B_one"),
            ("region B, chunked", "B_chunked"), ("region B, slower of 2 threads", "B_2_slowest"),
            ("rebuild search (per step)", "rebuild_search"), ("rebuild layout + walls (per step, serial)",
                                                             "rebuild_layout_walls"),
            ("bookkeeping between kernels, one chunk", "bookkeeping_one"),
            ("bookkeeping between kernels, chunked", "bookkeeping_chunked"), ("whole step, one chunk (1 thread)", "step_one"),
            ("whole step, chunked on 1 thread", "step_chunked"), ("predicted step on 2 threads", "step_2_predicted")]
    lines = [f"N {p['N']}: {p['chunks']} chunks, chunks of 2 threads {p['shares']}, cross-chunk candidates "
             f"{p['cross_pair_fraction']:.3f}, rebuilds per step {p['rebuilds_per_step']:.4f}; CPU µs per step"]
    lines += [f"  {label:<44} {p[key]:9.1f}" for label, key in rows]
    lines.append(f"  predicted 2-thread speedup over one chunk: {p['speedup_2_predicted']:.2f} "
                 f"(Amdahl serial fraction {p['serial_fraction']:.3f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--commit", default=None, help="also profile this commit's engine, interleaved with this tree's")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=6000)
    ap.add_argument("--wake", type=float, default=0.0, help="µs to wake the sleeping thread per parallel region")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        pkgs = {"this tree": "apps.dem_app"}
        if a.commit:
            from .compare_commits import _unpack
            _unpack(a.commit, Path(tmp))
            sys.path.insert(0, tmp)
            pkgs = {a.commit: "old_dem_app", **pkgs}
        setups = {name: _setup(pkg, a.n, a.warmup, 300) for name, pkg in pkgs.items()}
        calls = {(name, k): f for name, (c, _) in setups.items() for k, f in c.items()}
        best = time_round_robin(calls, a.reps)
        for name, (c, facts) in setups.items():
            print(f"engine {name}, wake {a.wake} µs per region, {a.reps} interleaved rounds (min CPU time)")
            print(format_profile(summarize({k: best[(name, k)] for k in c}, facts, a.wake)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
