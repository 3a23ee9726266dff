"""The DEM headline benchmark: gravity deposition (the YADE anchor's bench_deposit.py) timed, for each N,
three ways one after the other in the same run:

1. the timed backend (builtin numba engine by default) through :func:`run_deposition`;
2. YADE running the raw reference script (``yade_backend/bench_deposit_raw.py``, the anchor's
   bench_deposit.py) under the ``yade`` launcher;
3. YADE through our YadeBackend, by the same :func:`run_deposition` (same scene, warm-up and timed
   chunks as row 1), in the YADE python (``yade_backend.bench.dem_bench_row``).

Metrics: ``yade_ratio_*`` = row 1 / row 2 (vs raw YADE), ``builtin_over_yade_backend_*`` = row 1 / row 3,
``yade_backend_over_raw_*`` = row 3 / row 2 (the cost of driving YADE through the Backend API).
"""
from __future__ import annotations

import os
import time
from typing import Callable

from .backend import Backend
from .packing import deposition_scene

DEFAULT_STEPS = {1000: 4000, 10000: 600, 50000: 150}
QUICK_STEPS = {1000: 1000, 10000: 150, 50000: 40}
WARMUP = 6000
YADE_TIMEOUT_S = 3600.0
MIN_WALL_FOR_LOAD_S = 0.3     # /proc/stat counts in 10 ms ticks: shorter timings give no load figure


def contacts_per_particle(backend: Backend, n: int) -> float:
    """As the YADE script counts: (2 sphere-sphere + sphere-wall real contacts) / N."""
    c = backend.contact_counts()
    return (2.0 * c["sphere_sphere"] + c["sphere_wall"]) / n


def run_deposition(backend_cls: Callable[..., Backend], n: int, steps: int, warmup: int = WARMUP,
                   seed: int = 1, chunks: int = 10) -> dict:
    """Build the deposition scene, warm up ``warmup`` steps from the cloud, 50 untimed steps, then time
    ``steps`` in ``chunks`` pieces. Returns one result row (the backend's name in ``engine``)."""
    scene, _ = deposition_scene(n, seed=seed)
    t0 = time.perf_counter()
    backend = backend_cls(scene)
    backend.step(1)                      # includes the numba compile / cache load of a builtin backend
    setup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    backend.step(warmup - 1)
    warm_s = time.perf_counter() - t0
    backend.step(50)
    cpp0 = contacts_per_particle(backend, n)
    per = max(1, steps // chunks)
    times = []
    busy0, own0 = _busy_core_s(), _own_cpu_s()
    for _ in range(chunks):
        t0 = time.perf_counter()
        backend.step(per)
        times.append(time.perf_counter() - t0)
    busy1, own1 = _busy_core_s(), _own_cpu_s()
    cpp1 = contacts_per_particle(backend, n)
    wall = sum(times)
    ms = sorted(1e3 * t / per for t in times)
    row = {"engine": backend.name, "N": n, "steps": per * chunks, "dt": backend.dt, "wall_s": wall,
           "ms_per_step": 1e3 * wall / (per * chunks), "ms_min": ms[0], "ms_median": ms[len(ms) // 2],
           "particle_steps_per_s": n * per * chunks / wall, "contacts_per_particle_avg": 0.5 * (cpp0 + cpp1),
           "setup_s": setup_s, "warmup_s": warm_s}
    if busy0 is not None and busy1 is not None and wall >= MIN_WALL_FOR_LOAD_S:
        # as the raw YADE script measures it: cores kept busy by OTHER processes while timing
        row["other_procs_cores"] = max(0.0, ((busy1 - busy0) - (own1 - own0)) / wall)
    counters = getattr(backend, "counters", None)
    if counters is not None:
        row["rebuilds"] = int(counters[1])
    return row


def _busy_core_s() -> float | None:
    """System-wide busy core-seconds from /proc/stat (USER_HZ 100), None where there is none."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return (sum(v) - v[3] - v[4]) / 100.0


def _own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def run_yade_raw(n: int, steps: int, threads: int = 1, warmup: int = WARMUP) -> dict:
    """The raw reference script, unchanged but for its state-file path: prep ``warmup``, then time ``steps``."""
    from .yade_backend.bench import raw_row
    row = raw_row(n, warmup=warmup, steps=steps, threads=threads, timeout=YADE_TIMEOUT_S)
    row["contacts_per_particle_avg"] = row.pop("contacts_per_particle")
    if row["wall_s"] < MIN_WALL_FOR_LOAD_S:
        row.pop("other_procs_cores", None)
    row["engine"] = "yade-raw"
    return row


def run_yade_backend(n: int, steps: int, threads: int = 1, warmup: int = WARMUP) -> dict:
    """:func:`run_deposition` with YadeBackend, in the YADE python (this interpreter never imports yade)."""
    from .yade_backend.bench import dem_bench_row
    return dem_bench_row(n, steps, warmup=warmup, threads=threads, timeout=YADE_TIMEOUT_S)


def yade_skip_reasons() -> dict[str, str | None]:
    """Why each YADE row cannot run here (None: it can)."""
    from .yade_backend.bench import raw_missing_reason
    from .yade_backend.env import yade_missing_reason
    return {"yade-raw": raw_missing_reason(), "yade-backend": yade_missing_reason()}


def bench(sizes: list[int], backend: str | Callable[..., Backend] = "builtin", threads: int = 1,
          with_yade: bool = True, quick: bool = False, log: Callable[[str], None] = print,
          warmup: int = WARMUP, steps: int | None = None) -> dict:
    """Time each N: ``backend`` (a Backend class run here, or "builtin" / "yade"), then, unless
    ``with_yade`` is false, the raw YADE script and YadeBackend. ``steps`` overrides the timed steps of
    every N (default DEFAULT_STEPS / QUICK_STEPS). Returns {"rows", "metrics"}."""
    steps_for = QUICK_STEPS if quick else DEFAULT_STEPS
    timed_is_yade = backend == "yade"
    if backend == "builtin":
        from .engine import BuiltinBackend
        backend = BuiltinBackend
    reasons = yade_skip_reasons()
    if timed_is_yade and reasons["yade-backend"] is not None:
        raise RuntimeError(f"--backend yade: {reasons['yade-backend']}")
    if timed_is_yade:
        del reasons["yade-backend"]                          # row 1 is that row
    if not with_yade:
        reasons = dict.fromkeys(reasons, "--no-yade")
    for what, why in reasons.items():
        if why is not None:
            log(f"{what} rows not run: {why}")
    run_raw = reasons["yade-raw"] is None
    run_via_backend = reasons.get("yade-backend", "") is None
    rows, metrics = [], {}
    log(f"gravity deposition, {threads} thread(s), warm-up {warmup} steps, then the timed steps in 10 chunks; "
        f"load average at start {_loadavg()}")
    for n in sizes:
        timed = steps or steps_for.get(n, max(20, int(4e6 / n)))
        tag = _tag(n)
        main = (run_yade_backend(n, timed, threads, warmup) if timed_is_yade
                else run_deposition(backend, n, timed, warmup=warmup))
        block = [_stamp(main, threads)]
        metrics[f"particle_steps_per_s_{tag}"] = main["particle_steps_per_s"]
        metrics[f"contacts_per_particle_{tag}"] = main["contacts_per_particle_avg"]
        raw = via = None
        if run_raw:
            raw = _stamp(run_yade_raw(n, timed, threads, warmup), threads)
            block.append(raw)
            metrics[f"yade_particle_steps_per_s_{tag}"] = raw["particle_steps_per_s"]
            metrics[f"yade_contacts_per_particle_{tag}"] = raw["contacts_per_particle_avg"]
            metrics[f"yade_ratio_{tag}"] = main["particle_steps_per_s"] / raw["particle_steps_per_s"]
            # the same from the median chunk of each run: less sensitive to other processes' bursts
            metrics[f"yade_ratio_median_{tag}"] = raw["ms_median"] / main["ms_median"]
        if timed_is_yade:
            via = main
        elif run_via_backend:
            via = _stamp(run_yade_backend(n, timed, threads, warmup), threads)
            block.append(via)
            metrics[f"builtin_over_yade_backend_{tag}"] = main["particle_steps_per_s"] / via["particle_steps_per_s"]
            metrics[f"builtin_over_yade_backend_median_{tag}"] = via["ms_median"] / main["ms_median"]
        if via is not None:
            metrics[f"yade_backend_particle_steps_per_s_{tag}"] = via["particle_steps_per_s"]
            metrics[f"yade_backend_contacts_per_particle_{tag}"] = via["contacts_per_particle_avg"]
            if raw is not None:
                metrics[f"yade_backend_over_raw_{tag}"] = via["particle_steps_per_s"] / raw["particle_steps_per_s"]
        rows.extend(block)
        log(format_block(block, metrics, tag))
    return {"rows": rows, "metrics": metrics}


def _stamp(row: dict, threads: int) -> dict:
    row.setdefault("threads", threads)
    row["loadavg_after"] = _loadavg()
    return row


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _tag(n: int) -> str:
    return f"{n // 1000}k" if n % 1000 == 0 else str(n)


def format_block(rows: list[dict], metrics: dict, tag: str) -> str:
    """One N: the rows side by side, then the ratios measured in this run. ``load``: 1-min load average
    after the row; ``other``: cores used by other processes while the row was timed (2 cores here)."""
    head = (f"{'engine':>13} {'N':>6} {'steps':>5} {'ms/step':>8} {'median':>8} {'p-steps/s':>10} "
            f"{'cont/p':>6} {'load':>5} {'other':>5}")
    lines = ["", head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['engine']:>13} {r['N']:6d} {r['steps']:5d} {r['ms_per_step']:8.3f} {r['ms_median']:8.3f} "
                     f"{r['particle_steps_per_s']:10.3e} {r['contacts_per_particle_avg']:6.3f} "
                     f"{r['loadavg_after'][0]:5.2f} {r.get('other_procs_cores', float('nan')):5.2f}")
    name = rows[0]["engine"]
    shown = set()
    for key, label in ((f"yade_ratio_{tag}", f"{name} / yade-raw"),
                       (f"builtin_over_yade_backend_{tag}", f"{name} / yade-backend"),
                       (f"yade_backend_over_raw_{tag}", "yade-backend / yade-raw")):
        if key in metrics and label not in shown:
            shown.add(label)
            median = metrics.get(key.replace(f"_{tag}", f"_median_{tag}"))
            extra = f"  (median chunks {median:.2f}x)" if median is not None else ""
            lines.append(f"  {label:>28}: {metrics[key]:6.2f}x{extra}")
    return "\n".join(lines)
