"""`mupif-lite bench farm`: the RVE farm's throughput with 1 and 2 worker processes, dedup off and on.

    mupif-lite bench farm [--cell 0.012] [--steps 8] [--json FILE]

Every row is the uniaxial-strain scene (seed layout: 16 Gauss points, every DOF prescribed, analytic
tangent: one RVE solve per Gauss point per load step) run in a fresh process with its apps as processes.
RVE-steps/s = RVE solves (restore, strain, relax, stress, eq. 17) in the load steps / wall time of the
load steps. Parallel efficiency = (rate with 2 workers) / (2 x rate with 1 worker), dedup off (16 RVEs).
Timings are only comparable inside one run of the bench (the machine may be shared).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def run_row(workers: int, dedup: bool, cell: float, steps: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        cmd = [sys.executable, "-m", "workflows.scenes.uniaxial_strain", "--tangent", "analytic", "--layout", "seed",
               "--cell", str(cell), "--steps", str(steps), "--strain", str(-5e-4 * steps), "--workers", str(workers),
               "--out", tmp, "--json", str(out), "--no-output"] + ([] if dedup else ["--no-dedup"])
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"bench farm: {' '.join(cmd[2:])} failed: {done.stderr.strip().splitlines()[-3:]}")
        m = json.loads(out.read_text())["metrics"]
    return {"workers": workers, "dedup": dedup, "rve_runs": m["rve_runs"], "spheres": m["rve_spheres"]["soft"],
            "rve_solves": m["rve_evaluations_run"], "wall_s": m["wall_s"], "overhead_fraction": m["overhead_fraction"],
            "rve_steps_per_s": m["rve_evaluations_run"] / m["wall_s"], "placement": m.get("placement")}


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench farm", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cell", type=float, default=0.012, help="RVE cell size (0.012: ~260 spheres of r = 1 mm)")
    p.add_argument("--steps", type=int, default=8, help="load steps of every row")
    p.add_argument("--json", help="write {rows, metrics} here")
    a = p.parse_args(argv)
    plan = [(1, False), (2, False), (1, True), (2, True)]
    rows = []
    for workers, dedup in plan:
        rows.append(run_row(workers, dedup, a.cell, a.steps))
        r = rows[-1]
        print(f"  done: {workers} worker(s), dedup {'on' if dedup else 'off'}: {r['wall_s']:.2f} s", flush=True)
    one = rows[0]["rve_steps_per_s"]
    print(f"\n{'workers':>7} {'dedup':>5} {'rve runs':>8} {'spheres':>7} {'solves':>6} {'wall s':>7} {'RVE-steps/s':>11} "
          f"{'speedup':>7} {'overhead':>8}")
    for r in rows:
        r["speedup_vs_1_no_dedup"] = (rows[0]["wall_s"] / r["wall_s"])
        print(f"{r['workers']:7d} {'on' if r['dedup'] else 'off':>5} {r['rve_runs']:8d} {r['spheres']:7d} {r['rve_solves']:6d} "
              f"{r['wall_s']:7.2f} {r['rve_steps_per_s']:11.1f} {r['speedup_vs_1_no_dedup']:7.2f} {r['overhead_fraction']:8.3f}")
    metrics = {"rve_steps_per_s_1": one, "rve_steps_per_s_2": rows[1]["rve_steps_per_s"],
               "parallel_efficiency_2": rows[1]["rve_steps_per_s"] / (2 * one),
               "dedup_wall_speedup_1": rows[0]["wall_s"] / rows[2]["wall_s"]}
    print(f"\nparallel efficiency with 2 workers (dedup off, 16 RVEs): {metrics['parallel_efficiency_2']:.3f}; "
          f"dedup (16 -> 2 RVE runs) makes 1 worker {metrics['dedup_wall_speedup_1']:.2f}x faster")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "metrics": metrics}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] != "bench":
        print("usage: mupif-lite bench farm [options]  (see --help)", file=sys.stderr)
        return 2
    return bench(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
