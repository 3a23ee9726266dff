"""Where the time of a running step goes, 1 thread against T: cycle stamps from inside the step loop
(``run_steps``' ``stamps``), not a model:

    python3 -m apps.dem_app.loop_account [--n 10000] [--threads 2] [--steps 300] [--rounds 4]

The bench scene (gravity deposition) is warmed up on T threads, then each round runs the same ``--steps`` from
that snapshot on 1 thread and on T (order alternating), recording per step the master's stamps around the two
parallel regions and each thread's start / end in them. Per step (µs, median over the steps without a neighbour
list rebuild, median over the rounds): the serial parts (before region A: drift check and chunk share; between
the regions; after B: speeds, drift, energies), per region the fork (master enters -> the later thread starts),
each thread's busy time, the wait for the slower thread and the join (its end -> master continues); the
rebuild steps' extra cost is averaged over all steps. ``work`` is the threads' busy time summed against the
one-thread busy time: above 1 the same chunks take longer when two threads run at once (shared caches, memory
traffic, cache lines written by both). The critical path (serial parts plus the slower thread's busy time of
each region, without fork, join and waits) against the one-thread step is the code's speedup on a host that
forks and joins for free: on a loaded box it is what the stamps can still say (the forks wait for a core). CPU
time per step of the process is printed beside it.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from numba import njit

from .parallel_step import cycles
from .steploop import ST_A0, ST_A1, ST_B0, ST_B1, ST_END, ST_REBUILT, ST_STEP, ST_THREAD


@njit
def _now():
    return cycles()


def cycles_per_us(wait_s: float = 0.05) -> float:
    """The cycle counter's rate (constant TSC), against perf_counter."""
    c0, t0 = _now(), time.perf_counter()
    time.sleep(wait_s)
    c1, t1 = _now(), time.perf_counter()
    return (c1 - c0) / (t1 - t0) / 1e6


def account(st: np.ndarray, nt: int, cpu_us: float, q: float = 0.5) -> dict:
    """Per-step µs of each item from one run's stamps ``st`` (steps, ST_THREAD + 4 nt; µs), the quantile ``q``
    over the steps without a rebuild (0.5: median; a low one on a busy box keeps the steps nobody preempted)."""
    plain = st[:, ST_REBUILT] == 0
    s = st[plain]
    med = lambda v: float(np.quantile(v, q))       # noqa: E731
    out = {"threads": nt, "step": med(s[:, ST_END] - s[:, ST_STEP]), "cpu_per_step": cpu_us,
           "before_A": med(s[:, ST_A0] - s[:, ST_STEP]), "between": med(s[:, ST_B0] - s[:, ST_A1]),
           "after_B": med(s[:, ST_END] - s[:, ST_B1])}
    for reg, (r0, r1, col) in {"A": (ST_A0, ST_A1, 0), "B": (ST_B0, ST_B1, 2)}.items():
        t0 = np.stack([s[:, ST_THREAD + 4 * t + col] for t in range(nt)], 1)
        t1 = np.stack([s[:, ST_THREAD + 4 * t + col + 1] for t in range(nt)], 1)
        busy = t1 - t0
        out[f"{reg}_region"] = med(s[:, r1] - s[:, r0])
        out[f"{reg}_fork"] = med(t0.max(1) - s[:, r0])
        for t in range(nt):
            out[f"{reg}_busy_t{t}"] = med(busy[:, t])
        out[f"{reg}_busy_sum"] = med(busy.sum(1))
        out[f"{reg}_wait_slower"] = med(t1.max(1) - t1.min(1))
        out[f"{reg}_join"] = med(s[:, r1] - t1.max(1))
        share = busy.max(1) / np.maximum(busy.mean(1), 1e-9)
        out[f"{reg}_slower_share"] = float(np.median(share))
    slower = [np.stack([s[:, ST_THREAD + 4 * t + col + 1] - s[:, ST_THREAD + 4 * t + col] for t in range(nt)], 1).max(1)
              for col in (0, 2)]
    # the step without fork, join and waits: its serial parts and the slower thread's busy time in each region,
    # what the host's load does not stretch (unless it preempts a busy thread: a low q keeps those steps out)
    out["critical"] = med((s[:, ST_A0] - s[:, ST_STEP]) + slower[0] + (s[:, ST_B0] - s[:, ST_A1]) + slower[1]
                          + (s[:, ST_END] - s[:, ST_B1]))
    whole = st[:, ST_END] - st[:, ST_STEP]
    reb = st[~plain]
    out["rebuild"] = med(reb[:, ST_A0] - reb[:, ST_STEP]) if len(reb) else 0.0
    out["rebuild_per_step"] = out["rebuild"] * len(reb) / len(st)
    out["mean_step"] = float(whole.mean())
    out["rebuilds"] = int((~plain).sum())
    return out


LAYOUTS = ("one chunk", "chunked")


def run(n: int, threads: int, steps: int, rounds: int, warmup: int, q: float = 0.5) -> dict:
    """{"1 one chunk", "1 chunked", "T chunked"} -> per-item µs (median over rounds of ``account``)."""
    import numba
    from .engine import BuiltinBackend
    from .packing import deposition_scene
    from .thread_policy import ThreadGovernor
    scene, _ = deposition_scene(n, seed=1)
    b = BuiltinBackend(scene)
    b.governor = ThreadGovernor(threads, n, adaptive=False)
    numba.set_num_threads(threads)
    b.step(warmup)
    snap = b.snapshot()
    rate = cycles_per_us()
    cases = [(1, 1), (threads, 1), (threads, threads)]      # (layout's threads, threads run)
    runs: dict = {c: [] for c in cases}
    for r in range(rounds):
        for lay, nt in (cases if r % 2 == 0 else cases[::-1]):
            b.restore(snap)
            b.governor = ThreadGovernor(lay, n, adaptive=False)
            b.governor.chosen = nt                      # a chunked layout run on one thread when nt < lay
            b.step(1)                                   # layout, compile, threads started
            b.stamps = np.zeros((steps, ST_THREAD + 4 * nt), np.int64)
            c0 = time.process_time()
            b.step(steps)
            cpu = (time.process_time() - c0) / steps * 1e6
            st = b.stamps.astype(float) / rate
            b.stamps = np.zeros((0, ST_THREAD), np.int64)
            runs[(lay, nt)].append(account(st, nt, cpu, q))
    out = {}
    for (lay, nt), accs in runs.items():
        out[f"{nt} {LAYOUTS[lay > 1]}"] = {k: (statistics.median(a[k] for a in accs) if isinstance(accs[0][k], float) else accs[0][k])
                   for k in accs[0]}
    return out


ROWS = [("whole step (no rebuild)", "step"), ("  serial before A (drift, share)", "before_A"),
        ("  region A", "A_region"), ("    fork (-> later thread starts)", "A_fork"), ("    busy thread 0", "A_busy_t0"),
        ("    busy thread 1", "A_busy_t1"), ("    busy summed over threads", "A_busy_sum"),
        ("    wait for the slower thread", "A_wait_slower"), ("    join (-> master continues)", "A_join"),
        ("  serial between A and B", "between"), ("  region B", "B_region"), ("    fork", "B_fork"),
        ("    busy thread 0", "B_busy_t0"), ("    busy thread 1", "B_busy_t1"), ("    busy summed", "B_busy_sum"),
        ("    wait for the slower thread", "B_wait_slower"), ("    join", "B_join"),
        ("  serial after B (speeds, drift, energy)", "after_B"),
        ("critical path (serial + slower thread's busy)", "critical"),
        ("slower thread's busy / mean busy, A (median)", "A_slower_share"), ("  the same, B", "B_slower_share"),
        ("rebuild (list, layout, walls; per rebuild)", "rebuild"), ("  the same per step", "rebuild_per_step"),
        ("mean step incl. rebuilds", "mean_step"), ("process CPU per step", "cpu_per_step")]


def format_account(res: dict, n: int, q: float) -> str:
    cols = list(res)
    lines = [f"N {n}: µs per step (cycle stamps in the running loop, quantile {q} over steps, median over rounds)",
             f"  {'':<42}" + "".join(f"{c:>14}" for c in cols)]
    for label, key in ROWS:
        vals = [res[c].get(key) for c in cols]
        fmt = "14.3f" if key.endswith("share") else "14.1f"
        lines.append(f"  {label:<42}" + "".join(f"{v:{fmt}}" if v is not None else f"{'-':>14}" for v in vals))
    one, chunked, par = (res[c] for c in cols)
    for ref, name in ((one, cols[0]), (chunked, cols[1])):
        lines.append(f"  work inflation against {name} (busy summed / its busy): A "
                     f"{par['A_busy_sum'] / ref['A_busy_t0']:.3f}, B {par['B_busy_sum'] / ref['B_busy_t0']:.3f}")
    lines.append(f"  critical path against {cols[0]}'s: {one['critical'] / par['critical']:.3f} (the code's speedup "
                 f"without fork / join and waits; {par['threads']} = perfect)")
    lines.append(f"  speedup over {cols[0]}: step {one['step'] / par['step']:.3f}, mean step incl. rebuilds "
                 f"{one['mean_step'] / par['mean_step']:.3f} ({par['rebuilds']} rebuilds per run)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10000])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=6000)
    ap.add_argument("--q", type=float, default=0.5, help="quantile over steps (a low one on a busy box)")
    a = ap.parse_args(argv)
    for n in a.n:
        print(format_account(run(n, a.threads, a.steps, a.rounds, a.warmup, a.q), n, a.q), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
