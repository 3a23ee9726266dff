"""`mupif-lite bench dem --threads 1,2`: the builtin engine's thread scaling on the gravity deposition.

For each N: one warm-up (6000 steps from the cloud, on the most threads), a snapshot, then rounds (phase
``plain``: whatever else runs on the box; ``busy``: with the bench's own busy process) in
which every thread count runs the same ``steps`` from that snapshot, the order alternating per round
(1,2 / 2,1 / ...), so both counts see the same load. Reported per count: median ms/step, contacts per
particle and the final state against one thread's (``identical``: bit for bit). The plain phase also runs T
threads governed (below): ``thread_governed_ratio_T`` = governed / forced T, what the governor costs there.

The plain phase also times the ceiling reference (pair_ceiling.py): T one-thread engines in T processes at once
(``policy`` ``T procs``; its ms/step is the processes' mean, ``same as 1 thread`` checks their final states),
interleaved with the other runs. ``thread_pair_ceiling_T`` = T x one-thread time / that per-process time: the
speedup T cores give this scene when nothing is shared (T for a perfect host); ``thread_pair_fraction_T`` =
``thread_speedup_T`` / the ceiling: how much of what the host gives the T threads of one engine take.
``thread_speedup_T_paired``: the median over rounds of each round's 1-thread / T-thread time (the two ran next to
each other, so a swing of the host between rounds cancels; the per-round ratios of one 10k run spread 1.25-2.18);
``thread_speedup_T_best``: the fastest round of one thread over the fastest of T (each count's least disturbed
round: this host's one-thread rounds take either ~1.4 or ~2.1 ms at 10k, by the host's state, not by the code).

``--load``: the same again while one busy process (``python -c "while True: pass"``, bounded by a time
limit of its own and killed by the bench; the rounds start once it has run 0.3 s of CPU) competes for
the cores; there each round runs 1 thread, T
threads with the governor (the app's default policy: probe, drop to 1 thread while that is faster) and T
threads forced. The governed runs keep one governor over the rounds, as an app's engine keeps its own
(the probe runs once, at the start; then a check times the other count only on a slowdown or, on one
thread, after 10 s):
``thread_loaded_ratio_T`` = governed T / 1 thread (median of the rounds), ``thread_loaded_ratio_T_probe`` the
first round alone (fresh governor, its probe included), ``thread_loaded_ratio_T_forced`` the forced one. Beside
them, ``..._paired``: the median over rounds of each round's ratio (``ratio_rounds_to_1_thread`` in the row): in
a round the governed run and the 1-thread run are neighbours (order 1, G, F / F, G, 1), so a swing of the host
between rounds (±30 % on this one) cancels in the pair, not in a ratio of two medians. A
governed engine that fell back to one thread still runs the multi-thread chunk layout (its results must not
depend on the governor's timing), which costs the one-thread engine's step + the layout's overhead.

A model of the memory traffic (``bytes_per_particle_step``: each array element the step reads or writes,
moved once) and the working set go with each N for the scaling projection.
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from mupif_lite.launch import process_cpu_seconds

from .bench import WARMUP, _loadavg, _tag, contacts_per_particle
from .packing import deposition_scene
from .pair_ceiling import IndependentEngines, state_hash

STEPS = {1000: 2000, 10000: 300, 50000: 60}
PAIR = (1, "procs")        # the run key of the ceiling reference (T processes of one thread each)
ROUNDS = 10         # the host's speed swings 1.5x within minutes: in two 10-round runs (10k loaded ratio 0.80,
                    # 1.10), 3 consecutive rounds gave 0.68-1.16 and 0.86-1.14, 5 gave 0.57-0.75 and 0.91-1.14
BUSY_LIMIT_S = 1800.0      # the competing process ends itself after this, whatever happens to the bench
BUSY_SETTLE_S, BUSY_SETTLE_WAIT_S = 0.3, 5.0    # CPU it has run before the rounds start; the longest wait for it


def _forced(backend, threads: int, adaptive: bool = False) -> None:
    from .thread_policy import ThreadGovernor
    backend.governor = ThreadGovernor(threads, len(backend.rad), adaptive=adaptive)


def timed_from(backend, snap: dict, steps: int) -> float:
    """Seconds per step of ``steps`` from ``snap``: one untimed step, then ``steps - 1`` timed."""
    backend.restore(snap)
    backend.step(1)          # untimed: a governed run's first piece (compile / cache load, thread start)
    t0 = time.perf_counter()
    backend.step(steps - 1)
    return (time.perf_counter() - t0) / (steps - 1)


def paired_ratios(times: list[float], one: list[float]) -> list[float]:
    """Each round's time over the 1-thread time of the same round (the two ran next to each other, so a swing of
    the host over seconds weighs on both).

    >>> paired_ratios([2.0, 3.0, 2.2], [2.0, 2.5, 2.0])
    [1.0, 1.2, 1.1]
    """
    return [round(a / b, 12) for a, b in zip(times, one)]


def _state(backend) -> dict:
    return {"pos": backend.pos.copy(), "vel": backend.vel.copy(), "angvel": backend.angvel.copy()}


def _compare(a: dict, b: dict, rad: np.ndarray) -> dict:
    same = all(np.array_equal(a[k], b[k]) for k in a)
    return {"identical": same, "max_dpos_over_r": float(np.max(np.abs(a["pos"] - b["pos"]).max(1) / rad)),
            "max_dvel": float(np.abs(a["vel"] - b["vel"]).max())}


def traffic_model(backend) -> dict:
    """Bytes one step moves, each element once, per particle: spheres (positions, velocities, forces, masses,
    flags read and written by both regions) and pairs (candidate rows, contact history, per-pair buffer)."""
    n = len(backend.rad)
    m = len(backend.pij)
    touching = int(np.count_nonzero(backend.pij[:, 2]))
    per_sphere = (3 * 24 + 8) + 48 + 8 + (96 + 24 + 32 + 8 + 3 * 48 + 24 + 8)   # region A reads/writes, region B
    per_candidate = 24 + 8 + 8 + 8 + 8                   # pij row, idx write/read, slot, flag write
    per_touching = 13 * 8 + 7 * 8 + 80 + 48 + 48         # pf read/write, j's data, pbuf write + gather read
    total = n * per_sphere + m * per_candidate + touching * per_touching
    working = sum(a.nbytes for a in (backend.pos, backend.vel, backend.angvel, backend.force, backend.torque,
                                     backend.ext_force, backend.mass, backend.inv_mass, backend.inv_inertia,
                                     backend.rad, backend.blocked, backend.pos_ref, backend.pij, backend.pf,
                                     backend.start, backend.pbuf, backend.idx, backend.jstart, backend.slot))
    return {"bytes_per_particle_step": total / n, "working_set_mb": working / 1e6, "candidates_per_particle": m / n,
            "touching_per_particle": touching / n}


class BusyProcess:
    """One process spinning on a core (``while True: pass``) until stopped, and at most ``limit_s``.

    ``settle()`` waits until it has run ``BUSY_SETTLE_S`` of CPU (at most ``BUSY_SETTLE_WAIT_S``): a Python
    start-up takes ~50 ms, more on a loaded box, and the scheduler places a new process before it balances
    it, so rounds that begin at once would time a box without the competitor.

    >>> with BusyProcess(limit_s=30) as busy:
    ...     busy.settle() >= BUSY_SETTLE_S, busy.proc.poll() is None
    (True, True)
    >>> busy.proc.returncode is not None
    True
    """

    def __init__(self, limit_s: float = BUSY_LIMIT_S):
        code = f"import time\nend = time.monotonic() + {float(limit_s)}\nwhile time.monotonic() < end:\n    pass\n"
        self.proc = subprocess.Popen([sys.executable, "-c", code])

    def cpu_seconds(self) -> float:
        """User + system CPU seconds the process has run (Linux /proc; 0 where that is missing)."""
        try:
            return process_cpu_seconds(self.proc.pid)
        except (OSError, IndexError, ValueError):
            return 0.0

    def settle(self) -> float:
        """Wait until the process has competed for ``BUSY_SETTLE_S`` of CPU; returns its CPU seconds."""
        end = time.monotonic() + BUSY_SETTLE_WAIT_S
        while (cpu := self.cpu_seconds()) < BUSY_SETTLE_S and time.monotonic() < end and self.proc.poll() is None:
            time.sleep(0.02)
        return cpu

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def __enter__(self) -> "BusyProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def thread_bench(sizes: list[int], counts: list[int], load: bool = False, rounds: int | None = None,
                 steps: int | None = None, warmup: int = WARMUP, log: Callable[[str], None] = print) -> dict:
    """Interleaved thread counts per N (see the module docstring), ``rounds`` of them (None: ``ROUNDS``). Returns
    {"rows", "metrics"}."""
    rounds = rounds or ROUNDS
    import numba
    from .engine import BuiltinBackend
    from .thread_policy import wait_policy
    counts = sorted(set(int(c) for c in counts) | {1})
    top = max(counts)
    if top > numba.config.NUMBA_NUM_THREADS:
        raise RuntimeError(f"--threads {top}: numba's pool has {numba.config.NUMBA_NUM_THREADS} threads "
                           f"(NUMBA_NUM_THREADS)")
    rows, metrics = [], {}
    log(f"thread scaling, gravity deposition, counts {counts}, {rounds} interleaved rounds, warm-up {warmup} steps; "
        f"cores available {len(os.sched_getaffinity(0))}; load average at start {_loadavg()}")
    for n in sizes:
        tag = _tag(n)
        k = steps or STEPS.get(n, max(20, int(3e6 / n)))
        scene, _ = deposition_scene(n, seed=1)
        backend = BuiltinBackend(scene)
        _forced(backend, top)
        t0 = time.perf_counter()
        backend.step(warmup)
        warm_s = time.perf_counter() - t0
        snap = backend.snapshot()
        phases = [("plain", [(c, False) for c in counts] + [(c, True) for c in counts if c > 1])]
        if load:
            phases.append(("busy", [(1, False)] + [(c, mode) for c in counts if c > 1 for mode in (True, False)]))
        for phase, runs in phases:
            times: dict = {r: [] for r in runs}
            finals: dict = {}
            busy = BusyProcess() if phase == "busy" else None
            governors: dict = {}
            tmp = tempfile.TemporaryDirectory()
            pair = IndependentEngines(top, n, snap, Path(tmp.name)) if phase == "plain" and top > 1 else None
            if pair is not None:
                runs = runs + [PAIR]
                times[PAIR] = []
            try:
                if busy is not None:
                    log(f"busy process: {busy.settle():.2f} s CPU before the rounds start")
                for r in range(rounds):
                    for c, governed in (runs if r % 2 == 0 else runs[::-1]):
                        if (c, governed) == PAIR:
                            per, hashes = pair.run(k)
                            times[PAIR].append(statistics.mean(per))
                            finals[PAIR] = hashes
                            continue
                        if governed and c in governors:
                            backend.governor = governors[c]
                        else:
                            _forced(backend, c, adaptive=governed)
                            if governed:
                                governors[c] = backend.governor
                        times[(c, governed)].append(timed_from(backend, snap, k))
                        finals[(c, governed)] = (_state(backend), contacts_per_particle(backend, n),
                                                 backend.governor.decisions)
            finally:
                if busy is not None:
                    busy.stop()
                if pair is not None:
                    pair.close()
                tmp.cleanup()
            ref = finals[(1, False)][0]
            pair_row = []
            if pair is not None:
                same = all(h == state_hash(ref["pos"], ref["vel"], ref["angvel"]) for h in finals[PAIR])
                pair_row.append({"engine": "builtin", "N": n, "threads": 1, "phase": phase, "policy": f"{top} procs",
                             "processes": top, "steps": k, "rounds": rounds,
                             "ms_per_step": 1e3 * statistics.median(times[PAIR]),
                             "ms_all": [1e3 * t for t in times[PAIR]], "contacts_per_particle": finals[(1, False)][1],
                             "loadavg_after": _loadavg(), "warmup_s": warm_s, "governor_decisions": [],
                             "identical": same, "max_dpos_over_r": 0.0 if same else float("nan"), "max_dvel": 0.0})
                ceiling = top * statistics.median(times[(1, False)]) / statistics.median(times.pop(PAIR))
                metrics[f"thread_pair_ceiling_{top}_{tag}"] = ceiling
            for (c, governed), ts in times.items():
                state, cpp, decisions = finals[(c, governed)]
                row = {"engine": "builtin", "N": n, "threads": c, "phase": phase,
                       "policy": "governed" if governed else "forced", "steps": k, "rounds": rounds,
                       "ms_per_step": 1e3 * statistics.median(ts), "ms_all": [1e3 * t for t in ts],
                       "contacts_per_particle": cpp, "loadavg_after": _loadavg(), "warmup_s": warm_s,
                       "governor_decisions": decisions, **_compare(state, ref, backend.rad)}
                if c > 1 and phase == "busy":
                    row["ratio_rounds_to_1_thread"] = paired_ratios(ts, times[(1, False)])
                rows.append(row)
            rows += pair_row
            one = statistics.median(times[(1, False)])
            for (c, governed), ts in times.items():
                if c == 1:
                    continue
                ratio = one / statistics.median(ts)
                if phase == "plain" and governed:
                    metrics[f"thread_governed_ratio_{c}_{tag}"] = statistics.median(ts) / statistics.median(
                        times[(c, False)])
                elif phase == "plain":
                    metrics[f"thread_speedup_{c}_{tag}"] = ratio
                    metrics[f"thread_speedup_{c}_paired_{tag}"] = statistics.median(
                        paired_ratios(times[(1, False)], ts))
                    metrics[f"thread_speedup_{c}_best_{tag}"] = min(times[(1, False)]) / min(ts)
                    metrics[f"serial_fraction_{c}_{tag}"] = (c / ratio - 1.0) / (c - 1.0)   # Amdahl, from this run
                else:
                    name = f"thread_loaded_ratio_{c}{'' if governed else '_forced'}"
                    metrics[f"{name}_{tag}"] = 1.0 / ratio
                    metrics[f"{name}_paired_{tag}"] = statistics.median(paired_ratios(ts, times[(1, False)]))
                    if governed:
                        metrics[f"thread_loaded_ratio_{c}_probe_{tag}"] = ts[0] / times[(1, False)][0]
        for c in counts:
            if f"thread_pair_ceiling_{c}_{tag}" in metrics and f"thread_speedup_{c}_{tag}" in metrics:
                metrics[f"thread_pair_fraction_{c}_{tag}"] = (metrics[f"thread_speedup_{c}_{tag}"]
                                                              / metrics[f"thread_pair_ceiling_{c}_{tag}"])
        metrics.update({f"{key}_{tag}": v for key, v in traffic_model(backend).items()})
        log(format_rows([r for r in rows if r["N"] == n], metrics, tag))
    # the headline loaded ratio: the largest N's (the metric name has no size)
    for c in counts:
        keys = [key for key in metrics if key.startswith(f"thread_loaded_ratio_{c}_") and "forced" not in key
                and "probe" not in key and "paired" not in key]
        if keys:
            metrics[f"thread_loaded_ratio_{c}"] = metrics[keys[-1]]
    log(f"threading: {wait_policy()}")
    return {"rows": rows, "metrics": metrics}


def format_rows(rows: list[dict], metrics: dict, tag: str) -> str:
    head = (f"{'phase':>6} {'policy':>8} {'N':>6} {'thr':>3} {'steps':>5} {'ms/step':>8} {'cont/p':>6} "
            f"{'same as 1 thread':>16} {'load':>5}")
    lines = ["", head, "-" * len(head)]
    for r in rows:
        same = "bit-identical" if r["identical"] else f"dpos/r {r['max_dpos_over_r']:.1e}"
        lines.append(f"{r['phase']:>6} {r['policy']:>8} {r['N']:6d} {r['threads']:3d} {r['steps']:5d} "
                     f"{r['ms_per_step']:8.3f} {r['contacts_per_particle']:6.3f} {same:>16} "
                     f"{r['loadavg_after'][0]:5.2f}")
        if "ratio_rounds_to_1_thread" in r:
            lines.append(f"{'':>16}per round / 1 thread of the round: "
                         + " ".join(f"{x:.3f}" for x in r["ratio_rounds_to_1_thread"]))
        for d in r["governor_decisions"]:
            lines.append(f"{'':>16}governor ({d['reason']} {d.get('kind', 'probe')}): {d['threads']} threads "
                         f"{d['ms_per_step_parallel']:.3f} ms/step, 1 thread {d['ms_per_step_one']:.3f} -> "
                         f"{d['chosen']} thread(s); "
                         f"{d['rebuild_pieces_not_timed']} piece(s) with a rebuild not timed")
    for key in sorted(metrics):
        if key.endswith(f"_{tag}") and key.startswith(("thread_", "serial_", "bytes_", "working_")):
            lines.append(f"  {key:>36}: {metrics[key]:.3f}")
    return "\n".join(lines)
