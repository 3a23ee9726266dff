"""`mupif-lite bench scene uniaxial-strain`: speed against error over the RVE size, and the tangents.

    mupif-lite bench scene uniaxial-strain [--cells 0.006 0.008 0.012 0.02] [--steps 5] [--no-tangents] [--json F]
    (until the scene CLI dispatches it: python -m workflows.scenes.uniaxial_strain bench ...)

Size table: the seed layout (uniaxial strain at every Gauss point, dedup on: 2 RVE runs), -5e-4 per step,
analytic tangent, one row per RVE cell size (particles per RVE): wall time, each material's oedometric
modulus M and its change against the largest RVE, M / eq. 17 C33, the materials' ratio.
Tangent table: the layered layout (the interface is free, so Newton iterates) on the smallest RVE, into
the frictional range (``--nl-strain``), with the analytic (eq. 17), numerical and secant tangents:
Newton iterations per step. Every row runs in a fresh process (apps as processes).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def run_scene(args: list[str]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        cmd = [sys.executable, "-m", "workflows.scenes.uniaxial_strain", *args, "--out", tmp, "--json", str(out),
               "--no-output"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            last = done.stderr.strip().splitlines()[-1:] or done.stdout.strip().splitlines()[-1:]
            return {"failure": " ".join(last)}
        return json.loads(out.read_text())["metrics"]


def size_rows(cells: list[float], steps: int) -> list[dict]:
    rows = []
    for cell in sorted(cells):
        m = run_scene(["--layout", "seed", "--tangent", "analytic", "--cell", str(cell), "--steps", str(steps),
                       "--strain", str(-5e-4 * steps)])
        if "failure" in m:
            raise RuntimeError(f"bench scene uniaxial-strain: cell {cell} failed: {m['failure']}")
        rows.append({"cell": cell, "spheres": m["rve_spheres"]["soft"], "wall_s": m["wall_s"],
                     "modulus_soft": m["modulus_soft"], "modulus_stiff": m["modulus_stiff"],
                     "ratio": m["modulus_ratio_materials"], "m_over_c33": m["modulus_soft"] / m["eq17_oedometric"]["soft"]})
        print(f"  done: cell {cell}: {rows[-1]['spheres']} spheres, {m['wall_s']:.2f} s", flush=True)
    ref = rows[-1]
    for r in rows:
        r["change_vs_largest"] = r["modulus_soft"] / ref["modulus_soft"] - 1
    return rows


def tangent_rows(cell: float, strain: float, steps: int, rtol: float) -> list[dict]:
    rows = []
    for tangent in ("numerical", "analytic", "secant"):
        m = run_scene(["--layout", "layered", "--tangent", tangent, "--cell", str(cell), "--steps", str(steps),
                       "--strain", str(strain), "--rtol", str(rtol)])
        row = {"tangent": tangent, "failure": m.get("failure", "")}
        if not row["failure"]:
            row.update(newton=m["newton_iterations"], newton_mean=m["newton_iterations_mean"], wall_s=m["wall_s"])
        rows.append(row)
        print(f"  done: {tangent} tangent: {row.get('newton', row['failure'])}", flush=True)
    return rows


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene uniaxial-strain", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=("uniaxial-strain",))
    p.add_argument("--cells", type=float, nargs="+", default=[0.006, 0.008, 0.012, 0.02])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--no-tangents", action="store_true", help="skip the tangent table")
    p.add_argument("--nl-strain", type=float, default=-0.05, help="sample strain of the tangent table")
    p.add_argument("--nl-steps", type=int, default=10)
    p.add_argument("--nl-rtol", type=float, default=1e-4)
    p.add_argument("--json", help="write {rows, metrics} here")
    a = p.parse_args(argv)
    rows = size_rows(a.cells, a.steps)
    print(f"\n{'cell m':>7} {'spheres':>7} {'wall s':>7} {'M soft MPa':>10} {'M stiff MPa':>11} {'ratio':>7} "
          f"{'M/C33':>6} {'vs largest':>10}")
    for r in rows:
        print(f"{r['cell']:7.3f} {r['spheres']:7d} {r['wall_s']:7.2f} {r['modulus_soft'] / 1e6:10.3f} "
              f"{r['modulus_stiff'] / 1e6:11.3f} {r['ratio']:7.4f} {r['m_over_c33']:6.3f} {r['change_vs_largest']:10.2%}")
    metrics: dict[str, Any] = {"ratio_largest": rows[-1]["ratio"], "modulus_soft_largest": rows[-1]["modulus_soft"]}
    tangents = []
    if not a.no_tangents:
        tangents = tangent_rows(min(a.cells), a.nl_strain, a.nl_steps, a.nl_rtol)
        print(f"\nlayered, cell {min(a.cells)}, strain {a.nl_strain} in {a.nl_steps} steps, rtol {a.nl_rtol}:")
        for t in tangents:
            print(f"  {t['tangent']:>9}: " + (t["failure"] or f"Newton iterations {t['newton']} (mean {t['newton_mean']:.2f}), "
                                             f"{t['wall_s']:.1f} s"))
            if not t["failure"]:
                metrics[f"newton_mean_{t['tangent']}"] = t["newton_mean"]
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "tangents": tangents, "metrics": metrics}, indent=1))
    return 0
