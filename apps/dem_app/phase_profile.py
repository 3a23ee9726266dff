"""Per-phase CPU times of the builtin step on the bench scene (gravity deposition), load-independent enough for
a busy box, and the 2-thread speedup they predict:

    python3 -m apps.dem_app.phase_profile [--n 10000] [--commit REV] [--reps 15]

Each phase kernel runs alone on one thread, timed by the process's CPU time (min of ``--reps``; a core shared
with other processes stretches wall time, not CPU time): region A (contact forces) and region B (walls, force
sum, update) per chunk of the multi-thread layout and as the single chunk of a one-thread engine, the
neighbour-list rebuild (search, layout, wall candidates) weighted by how often the scene rebuilds, and whole
steps of both layouts (what is left over is the per-step bookkeeping between the kernels).

Predicted 2-thread step: region A and B each take their slower thread's chunks (the split ``thread_bounds``
makes), the rebuild search halves, layout, wall candidates and bookkeeping stay serial, plus ``--wake`` µs per
parallel region for waking the sleeping thread (OMP_WAIT_POLICY=PASSIVE; unknown on a busy box, measured on an
idle one). The speedup is the one-chunk 1-thread step over that; ``serial_fraction`` is Amdahl's s that gives
the same speedup. ``--commit REV`` profiles that commit's engine instead (git archive, as compare_commits).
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


def _cpu(f, reps: int) -> float:
    """Min CPU seconds of ``reps`` calls of f."""
    best = float("inf")
    for _ in range(reps):
        t0 = time.process_time()
        f()
        best = min(best, time.process_time() - t0)
    return best


def profile(pkg: str, n: int, reps: int = 15, warmup: int = 6000, steps: int = 300, wake_us: float = 0.0) -> dict:
    """Phase CPU times [µs] of package ``pkg``'s engine (``apps.dem_app`` or an unpacked old one)."""
    import numba
    eng = importlib.import_module(f"{pkg}.engine")
    K = importlib.import_module(f"{pkg}.kernels")
    ps = importlib.import_module(f"{pkg}.parallel_step")
    policy = importlib.import_module(f"{pkg}.thread_policy")
    scene, _ = importlib.import_module(f"{pkg}.packing").deposition_scene(n, seed=1)
    b = eng.BuiltinBackend(scene)
    b.governor = policy.ThreadGovernor(2, n, adaptive=False)
    b.step(warmup)
    snap = b.snapshot()
    r0 = int(b.counters[1])
    b.step(steps)
    rate = (int(b.counters[1]) - r0) / steps
    b.restore(snap)
    numba.set_num_threads(1)
    dt, skin = b.params[K.P_DT], b.params[K.P_SKIN]

    def region_a(c0, c1, nch):
        ech, sti = np.zeros((nch, 4)), np.zeros((nch, 3), np.int64)
        return lambda: ps.pair_chunks(c0, c1, b.pos, b.vel, b.angvel, b.rad, b.force, b.torque, b.pij, b.pf, b.start,
                                      b.pbuf, b.slot, b.idx, b.h, b.velgrad, dt, b.flags, ech, sti)

    def region_b(c0, c1, nch):
        ech, sti, stv, dch = np.zeros((nch, 4)), np.zeros((nch, 3), np.int64), np.zeros(nch), np.zeros(nch)
        keep = [a.copy() for a in (b.pos, b.vel, b.angvel, b.force, b.torque, b.wfs, b.won)]

        def run():
            for a, k in zip((b.pos, b.vel, b.angvel, b.force, b.torque, b.wfs, b.won), keep):
                a[...] = k              # same state every call: copies are O(n), far below the phase itself
            ps.body_chunks(c0, c1, b.pos, b.vel, b.angvel, b.force, b.torque, b.ext_force, b.mass, b.inv_mass,
                           b.inv_inertia, b.rad, b.blocked, b.params, b.flags, b.velgrad, b.pos_ref, b.pbuf,
                           b.jstart, b.wcand, b.wstart, b.waxis, b.wpos, b.wsense, b.wkn, b.wks, b.wmu, b.wfs,
                           b.won, ech, sti, stv, dch)
        restore_cost = _cpu(lambda: [a.__setitem__(Ellipsis, k) for a, k in
                                     zip((b.pos, b.vel, b.angvel, b.force, b.torque, b.wfs, b.won), keep)], reps)
        return run, restore_cost

    def whole_steps(threads: int) -> float:
        b.governor = policy.ThreadGovernor(threads, n, adaptive=False)
        b.restore(snap)
        b._use_chunks()
        b._run(1, 1)
        t0 = time.process_time()
        b._run(steps, 1)
        return (time.process_time() - t0) / steps

    out: dict = {"N": n, "rebuilds_per_step": rate}
    step_one = min(whole_steps(1) for _ in range(3))
    step_chunked = min(whole_steps(2) for _ in range(3))
    b.restore(snap)
    for layout in ("one", "chunked"):
        b.flags[K.F_CHUNK] = n if layout == "one" else ps.chunk_size(n)
        b._layout()
        cs = int(b.flags[K.F_CHUNK])
        nch = ps.chunk_count(n, cs)
        a_c = [_cpu(region_a(c, c + 1, nch), reps) for c in range(nch)]
        b_c = []
        for c in range(nch):
            run, restore_cost = region_b(c, c + 1, nch)
            b_c.append(max(0.0, _cpu(run, reps) - restore_cost))
        out[f"A_{layout}"], out[f"B_{layout}"] = 1e6 * sum(a_c), 1e6 * sum(b_c)
        if layout == "chunked":
            tb = ps.thread_bounds(2, n, b.start, cs)
            out["A_2_slowest"] = 1e6 * max(sum(a_c[tb[t]:tb[t + 1]]) for t in range(2))
            out["B_2_slowest"] = 1e6 * max(sum(b_c[tb[t]:tb[t + 1]]) for t in range(2))
            out["chunks"], out["thread_bounds"] = nch, [int(x) for x in tb]
            out["cross_pair_fraction"] = float(np.mean(b.pij[:, 0] // cs != b.pij[:, 1] // cs)) if len(b.pij) else 0.0
    search = _cpu(lambda: K.build_sphere_pairs(b.pos, b.rad, b.young, b.pois, b.tanphi, b.mat, skin, b.h, False,
                                               b.pij, b.pf, b.start, b.bij, b.bf, b.bstart), reps)
    layout = _cpu(lambda: ps.pair_layout(b.pij, n, cs), reps)
    walls = _cpu(lambda: K.wall_candidates(b.pos, b.rad, b.waxis, b.wpos, skin, b.won), reps)
    out.update({"rebuild_search": 1e6 * search * rate, "rebuild_layout_walls": 1e6 * (layout + walls) * rate,
                "step_one": 1e6 * step_one, "step_chunked": 1e6 * step_chunked})
    out["bookkeeping"] = max(0.0, out["step_chunked"] - out["A_chunked"] - out["B_chunked"] - out["rebuild_search"]
                             - out["rebuild_layout_walls"])
    t2 = (out["A_2_slowest"] + out["B_2_slowest"] + 0.5 * out["rebuild_search"] + out["rebuild_layout_walls"]
          + out["bookkeeping"] + wake_us * (REGIONS_PER_STEP + REGIONS_PER_REBUILD * rate))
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
            ("bookkeeping between kernels (chunked)", "bookkeeping"), ("whole step, one chunk (1 thread)", "step_one"),
            ("whole step, chunked on 1 thread", "step_chunked"), ("predicted step on 2 threads", "step_2_predicted")]
    lines = [f"N {p['N']}: {p['chunks']} chunks, thread bounds {p['thread_bounds']}, cross-chunk candidates "
             f"{p['cross_pair_fraction']:.3f}, rebuilds per step {p['rebuilds_per_step']:.4f}; CPU µs per step"]
    lines += [f"  {label:<44} {p[key]:9.1f}" for label, key in rows]
    lines.append(f"  predicted 2-thread speedup over one chunk: {p['speedup_2_predicted']:.2f} "
                 f"(Amdahl serial fraction {p['serial_fraction']:.3f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10000])
    ap.add_argument("--commit", default=None)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--wake", type=float, default=0.0, help="µs to wake the sleeping thread per parallel region")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        pkg = "apps.dem_app"
        if a.commit:
            from .compare_commits import _unpack
            _unpack(a.commit, Path(tmp))
            sys.path.insert(0, tmp)
            pkg = "old_dem_app"
        print(f"engine {a.commit or 'this tree'}, wake {a.wake} µs per region")
        for n in a.n:
            print(format_profile(profile(pkg, n, a.reps, wake_us=a.wake)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
