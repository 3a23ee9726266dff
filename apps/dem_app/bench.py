"""The DEM headline benchmark: gravity deposition (the YADE anchor's bench_deposit.py) on any backend,
side by side with YADE running the anchor script itself in the same run."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable

from .backend import Backend
from .packing import deposition_scene

ANCHOR = Path(__file__).resolve().parents[2].parent / "shared" / "anchors" / "yade" / "bench_deposit.py"
DEFAULT_STEPS = {1000: 4000, 10000: 600, 50000: 150}
QUICK_STEPS = {1000: 1000, 10000: 150, 50000: 40}
WARMUP = 6000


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
    for _ in range(chunks):
        t0 = time.perf_counter()
        backend.step(per)
        times.append(time.perf_counter() - t0)
    cpp1 = contacts_per_particle(backend, n)
    wall = sum(times)
    ms = sorted(1e3 * t / per for t in times)
    row = {"engine": backend.name, "N": n, "steps": per * chunks, "dt": backend.dt, "wall_s": wall,
           "ms_per_step": 1e3 * wall / (per * chunks), "ms_min": ms[0], "ms_median": ms[len(ms) // 2],
           "particle_steps_per_s": n * per * chunks / wall, "contacts_per_particle_avg": 0.5 * (cpp0 + cpp1),
           "setup_s": setup_s, "warmup_s": warm_s}
    counters = getattr(backend, "counters", None)
    if counters is not None:
        row["rebuilds"] = int(counters[1])
    return row


def run_yade_anchor(n: int, steps: int, threads: int = 1, warmup: int = WARMUP, timeout: float = 3600) -> dict:
    """Run the anchor script unchanged (copied to a temp dir): prep N warmup, then time N steps."""
    yade = shutil.which("yade")
    if yade is None:
        raise FileNotFoundError("yade is not on PATH")
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", OMP_NUM_THREADS=str(threads))
    with tempfile.TemporaryDirectory(prefix="demb_") as tmp:
        script = Path(tmp) / "bench_deposit.py"
        shutil.copy(ANCHOR, script)
        env["BENCH_OUT"] = str(Path(tmp) / "out.jsonl")
        t0 = time.perf_counter()
        subprocess.run([yade, "-n", "-x", "-j2", str(script), "prep", str(n), str(warmup)], cwd=tmp, env=env,
                       check=True, capture_output=True, text=True, timeout=timeout)
        prep_s = time.perf_counter() - t0
        out = subprocess.run([yade, "-n", "-x", f"-j{threads}", str(script), "time", str(n), str(steps)], cwd=tmp,
                             env=env, check=True, capture_output=True, text=True, timeout=timeout)
    res = None
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            res = json.loads(line[len("RESULT "):])
    if res is None:
        raise RuntimeError(f"YADE bench printed no RESULT line:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}")
    return {"engine": "yade-anchor", "N": res["N"], "steps": res["steps"], "dt": res["dt"], "wall_s": res["wall_s"],
            "ms_per_step": res["ms_per_step"], "ms_min": res["ms_min"], "ms_median": res["ms_median"],
            "particle_steps_per_s": res["particle_steps_per_s"],
            "contacts_per_particle_avg": res["contacts_per_particle_avg"], "prep_s": prep_s,
            "collider_runs_per_step": res["collider_runs_per_step"], "threads": res["threads"],
            "other_procs_cores": res["other_procs_cores"]}


def bench(sizes: list[int], backend_cls: Callable[..., Backend], threads: int = 1, with_yade: bool = True,
          quick: bool = False, log: Callable[[str], None] = print) -> dict:
    steps_for = QUICK_STEPS if quick else DEFAULT_STEPS
    rows, metrics = [], {}
    yade_ok = with_yade and shutil.which("yade") is not None and ANCHOR.exists()
    if with_yade and not yade_ok:
        log("YADE not run (yade not on PATH or anchor script missing)")
    for n in sizes:
        steps = steps_for.get(n, max(20, int(4e6 / n)))
        row = run_deposition(backend_cls, n, steps)
        row["threads"] = threads
        rows.append(row)
        tag = _tag(n)
        metrics[f"particle_steps_per_s_{tag}"] = row["particle_steps_per_s"]
        metrics[f"contacts_per_particle_{tag}"] = row["contacts_per_particle_avg"]
        log(_fmt(row))
        if yade_ok:
            yrow = run_yade_anchor(n, steps, threads=threads)
            rows.append(yrow)
            ratio = row["particle_steps_per_s"] / yrow["particle_steps_per_s"]
            metrics[f"yade_particle_steps_per_s_{tag}"] = yrow["particle_steps_per_s"]
            metrics[f"yade_contacts_per_particle_{tag}"] = yrow["contacts_per_particle_avg"]
            metrics[f"yade_ratio_{tag}"] = ratio
            # the same from the median chunk of each run: less sensitive to other processes' bursts
            metrics[f"yade_ratio_median_{tag}"] = yrow["ms_median"] / row["ms_median"]
            log(_fmt(yrow))
            log(f"  -> {row['engine']} / YADE at N={n}, {threads} thread(s): {ratio:.2f}x "
                f"(median chunks: {metrics[f'yade_ratio_median_{tag}']:.2f}x)")
    return {"rows": rows, "metrics": metrics}


def _tag(n: int) -> str:
    return f"{n // 1000}k" if n % 1000 == 0 else str(n)


def _fmt(row: dict) -> str:
    return (f"{row['engine']:>12} N={row['N']:>6} steps={row['steps']:>5} ms/step={row['ms_per_step']:8.3f} "
            f"(median {row['ms_median']:.3f}) particle-steps/s={row['particle_steps_per_s']:10.3e} "
            f"contacts/particle={row['contacts_per_particle_avg']:.3f}")
