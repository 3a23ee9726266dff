"""Gravity-deposition bench rows for YADE: through our YadeBackend, and the raw bench_deposit.py reference.

The scene is bench_deposit.py's (``makeCloud`` rMean 0.01, rRelFuzz 0.2, seed 1, solid fraction 0.30 in
[0,L]^2 x [0,0.3], 5 frictional walls, E 1e7, ks/kn 0.3, 30 deg, density 2600, damping 0.4,
dt = 0.5 PWaveTimeStep), built as a backend-neutral Scene and run by ``YadeBackend.step``: warm-up steps
from the cloud, then timed steps in 10 chunks.

From any interpreter (the DEM bench calls these; each runs YADE in a subprocess)::

    from apps.dem_app.yade_backend.bench import yade_rows, save_cloud
    rows = yade_rows(1000, warmup=6000, steps=2000, threads=1)      # [backend row, raw row]
    row = dem_bench_row(1000, steps=4000)   # apps.dem_app.bench.run_deposition(YadeBackend, ...) in the YADE python
    save_cloud(1000, "/tmp/cloud1k.npz")   # YADE's makeCloud positions (centers, radii, L) for the builtin

or ``python -m apps.dem_app.yade_backend.bench rows --n 1000 [--json FILE]`` (prints a table).
Row keys: engine, N, threads, warmup, steps, ms_per_step, ms_median, particle_steps_per_s,
contacts_per_particle, wall_s.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .checks import deposition_box, deposition_scene
from .env import ensure_yade_python

RAW_SCRIPT = Path(__file__).with_name("bench_deposit_raw.py")
R_MEAN, FUZZ, HEIGHT, PHI0 = 0.01, 0.2, 0.3, 0.30


# --- inside the YADE python ---------------------------------------------------------------------------
def yade_cloud(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, float]:
    """YADE's SpherePack.makeCloud exactly as bench_deposit.py calls it."""
    from ._yade import yade_modules
    pack = yade_modules().pack
    L = deposition_box(n, R_MEAN, FUZZ, HEIGHT, PHI0)
    sp = pack.SpherePack()
    sp.makeCloud((0, 0, 0), (L, L, HEIGHT), rMean=R_MEAN, rRelFuzz=FUZZ, num=n, seed=seed)
    c = np.array([np.array(s[0]) for s in sp], dtype=float)
    r = np.array([s[1] for s in sp], dtype=float)
    return c, r, L


def run_backend_deposit(n: int, warmup: int = 6000, steps: int = 2000, chunks: int = 10) -> dict:
    from .backend import YadeBackend
    centers, radii, L = yade_cloud(n)
    b = YadeBackend(deposition_scene(centers, radii, L, side_friction=True))
    t0 = time.perf_counter()
    b.step(warmup)
    warm_s = time.perf_counter() - t0

    def cpp() -> float:
        c = b.contact_counts()
        return (2.0 * c["sphere_sphere"] + c["sphere_wall"]) / len(radii)

    b.step(50)
    c0 = cpp()
    per = max(1, steps // chunks)
    ms = []
    for _ in range(chunks):
        t = time.perf_counter()
        b.step(per)
        ms.append(1e3 * (time.perf_counter() - t) / per)
    c1 = cpp()
    total = per * chunks
    wall = sum(ms) * per / 1e3
    s = sorted(ms)
    return {"engine": "yade via YadeBackend", "N": len(radii), "threads": int(os.environ.get("OMP_NUM_THREADS", "1")),
            "warmup": warmup, "steps": total, "ms_per_step": 1e3 * wall / total,
            "ms_median": 0.5 * (s[(chunks - 1) // 2] + s[chunks // 2]), "particle_steps_per_s": len(radii) * total / wall,
            "contacts_per_particle": 0.5 * (c0 + c1), "wall_s": wall, "warmup_s": warm_s, "dt": b.dt}


# --- from any python ----------------------------------------------------------------------------------
def _yade_env(threads: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OMP_WAIT_POLICY="PASSIVE")
    env.pop("PYTHONPATH", None)
    return env


def backend_row(n: int, warmup: int = 6000, steps: int = 2000, threads: int = 1, timeout: float = 900) -> dict:
    """The deposition timed through YadeBackend (a subprocess in the YADE python)."""
    out = subprocess.run([ensure_yade_python(), "-m", "apps.dem_app.yade_backend.bench", "backend", "--n", str(n),
                          "--warmup", str(warmup), "--steps", str(steps)],
                         capture_output=True, text=True, env=_yade_env(threads), timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"YADE backend bench failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def dem_bench_row(n: int, steps: int, warmup: int = 6000, threads: int = 1, seed: int = 1,
                  timeout: float = 3600) -> dict:
    """The DEM bench's own protocol and scene (apps.dem_app.bench.run_deposition) with YadeBackend, run in
    the YADE python: the row to put beside the builtin's, made by the same code."""
    out = subprocess.run([ensure_yade_python(), "-m", "apps.dem_app.yade_backend.bench", "dem-row", "--n", str(n),
                          "--warmup", str(warmup), "--steps", str(steps), "--seed", str(seed)],
                         capture_output=True, text=True, env=_yade_env(threads), timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"YadeBackend DEM-bench row failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row.update(engine="yade-backend", threads=threads)
    return row


def yade_launcher() -> str:
    return os.environ.get("MUPIF_LITE_YADE_LAUNCHER", "yade")


def raw_missing_reason() -> str | None:
    """None if the raw script can run here, else why not (for the bench's skip message)."""
    if shutil.which(yade_launcher()) is None:
        return f"the yade launcher {yade_launcher()!r} is not on PATH (apt-get install yade)"
    if not RAW_SCRIPT.is_file():
        return f"the raw reference script {RAW_SCRIPT} is missing"
    return None


def raw_row(n: int, warmup: int = 6000, steps: int = 2000, threads: int = 1, timeout: float = 900) -> dict:
    """The same deposition by the raw reference script under the ``yade`` launcher (prep, then time)."""
    yade = yade_launcher()
    with tempfile.TemporaryDirectory(prefix="mupif-lite-ydep-") as tmp:
        env = _yade_env(threads)
        env.update(YDEP_FILE=os.path.join(tmp, f"ydep_{n}.yade.gz"), BENCH_OUT=os.path.join(tmp, "out.jsonl"))
        t0 = time.perf_counter()
        for mode, count in (("prep", warmup), ("time", steps)):
            if mode == "time":
                prep_s = time.perf_counter() - t0
            out = subprocess.run([yade, "-n", "-x", f"-j{threads}", str(RAW_SCRIPT), mode, str(n), str(count)],
                                 capture_output=True, text=True, env=env, timeout=timeout, cwd=tmp,
                                 stdin=subprocess.DEVNULL)
            if out.returncode != 0:
                raise RuntimeError(f"raw bench_deposit.py {mode} failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    res = json.loads(next(l for l in out.stdout.splitlines() if l.startswith("RESULT "))[len("RESULT "):])
    return {"engine": "yade raw bench_deposit.py", "N": res["N"], "threads": res["threads"], "warmup": warmup,
            "steps": res["steps"], "ms_per_step": res["ms_per_step"], "ms_median": res["ms_median"],
            "particle_steps_per_s": res["particle_steps_per_s"],
            "contacts_per_particle": res["contacts_per_particle_avg"], "wall_s": res["wall_s"], "dt": res["dt"],
            "ms_min": res["ms_min"], "prep_s": prep_s, "collider_runs_per_step": res["collider_runs_per_step"],
            "other_procs_cores": res["other_procs_cores"]}


def yade_rows(n: int, warmup: int = 6000, steps: int = 2000, threads: int = 1, raw: bool = True) -> list[dict]:
    """[YadeBackend row, raw bench_deposit.py row] measured one after the other (never concurrently)."""
    rows = [backend_row(n, warmup, steps, threads)]
    if raw:
        rows.append(raw_row(n, warmup, steps, threads))
    return rows


def save_cloud(n: int, path: str | os.PathLike, seed: int = 1) -> Path:
    """Write YADE's makeCloud (centers, radii, L) to ``path`` (.npz) so another backend starts from it."""
    out = subprocess.run([ensure_yade_python(), "-m", "apps.dem_app.yade_backend.bench", "cloud", "--n", str(n),
                          "--seed", str(seed), "--out", str(path)], capture_output=True, text=True, env=_yade_env(1))
    if out.returncode != 0:
        raise RuntimeError(f"YADE makeCloud failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    return Path(path)


def format_rows(rows: list[dict]) -> str:
    head = f"{'engine':28s} {'N':>7s} {'thr':>3s} {'steps':>6s} {'ms/step':>8s} {'median':>8s} {'p-steps/s':>10s} {'cont/p':>6s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['engine']:28s} {r['N']:7d} {r['threads']:3d} {r['steps']:6d} {r['ms_per_step']:8.3f} "
                     f"{r['ms_median']:8.3f} {r['particle_steps_per_s']:10.3g} {r['contacts_per_particle']:6.2f}")
    if len(rows) == 2:
        lines.append(f"YadeBackend / raw time per step: {rows[0]['ms_per_step'] / rows[1]['ms_per_step']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.dem_app.yade_backend.bench")
    p.add_argument("what", choices=["rows", "backend", "dem-row", "raw", "cloud"],
                   help="rows: both YADE rows and a table; backend: (YADE python) one YadeBackend row as JSON; "
                        "dem-row: (YADE python) apps.dem_app.bench.run_deposition with YadeBackend; "
                        "raw: the raw script row; cloud: (YADE python) save makeCloud to --out")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=6000)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", help="cloud: .npz path")
    p.add_argument("--json", help="rows: write {'rows': [...], 'metrics': {...}} here")
    a = p.parse_args(argv)
    if a.what == "backend":
        print(json.dumps(run_backend_deposit(a.n, a.warmup, a.steps)))
    elif a.what == "dem-row":
        from ..bench import run_deposition
        from .backend import YadeBackend
        print(json.dumps(run_deposition(YadeBackend, a.n, a.steps, warmup=a.warmup, seed=a.seed)))
    elif a.what == "cloud":
        c, r, L = yade_cloud(a.n, a.seed)
        np.savez(a.out, centers=c, radii=r, L=L)
        print(json.dumps({"n": len(r), "L": L, "out": a.out}))
    elif a.what == "raw":
        print(json.dumps(raw_row(a.n, a.warmup, a.steps, a.threads)))
    else:
        rows = yade_rows(a.n, a.warmup, a.steps, a.threads)
        print(format_rows(rows))
        if a.json:
            metrics = {"backend_over_raw": rows[0]["ms_per_step"] / rows[1]["ms_per_step"]}
            Path(a.json).write_text(json.dumps({"rows": rows, "metrics": metrics}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
