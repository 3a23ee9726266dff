"""`mupif-lite bench scene three-point-bending`: speed against error of the volume-coupled beam.

    mupif-lite bench scene three-point-bending [--steps 5] [--radii 0.02 0.01] [--layers ...] [--zones ...]
                                               [--methods master-slave arlequin] [--inprocess] [--json FILE]

Knobs: particle radius, slave layer (master/slave) or bridging zone width (Arlequin), method, and with
``--penalties K ...`` Arlequin tied by a penalty kappa = K kN. Every row is one
run (apps as processes unless --inprocess) over ``--steps`` load steps to the full deflection: wall time,
FEM and DEM compute, overhead_fraction, coupling iterations, the midspan force and its error against the same
mesh without DEM (same run) and against Timoshenko beam theory.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from ..base import _plain
from . import three_point_bending as tpb


def run_row(knobs: dict[str, Any], steps: int, inprocess: bool) -> dict[str, Any]:
    """One `mupif-lite run three-point-bending` in a fresh process (fair timings: nothing warm is carried
    from one row to the next), its metrics from --json."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "workflows.scenes.three_point_bending", "--steps", str(steps), "--json", str(out),
               "--method", knobs["method"], "--radius", str(knobs["radius"])]
        for key in ("layer", "zone", "dem_backend", "tie", "penalty"):
            if knobs.get(key) is not None:
                cmd += [f"--{key.replace('_', '-')}", str(knobs[key])]
        done = subprocess.run(cmd + (["--inprocess"] if inprocess else []), capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"bench scene: {' '.join(cmd[2:])} failed: {done.stderr.strip().splitlines()[-1:]}")
        return json.loads(out.read_text())["metrics"]


def rows_for(plan: list[dict[str, Any]], steps: int, inprocess: bool) -> list[dict[str, Any]]:
    rows = []
    for knobs in plan:
        try:
            m = run_row(knobs, steps, inprocess)
        except RuntimeError as exc:          # a refused setup (e.g. no core element left): say so, go on
            print(f"  refused: {knobs}: {exc}", flush=True)
            continue
        row = dict(knobs, spheres=m["spheres"], wall_s=m["wall_s"], fem_s=m["fem_s"], dem_s=m["dem_s"],
                   overhead_fraction=m["overhead_fraction"], iterations_mean=m["iterations_mean"],
                   midspan_force=m["midspan_force"], force_error_vs_fem=m["force_error_vs_fem"],
                   force_error_vs_theory=m["force_error_vs_theory"])
        rows.append(row)
        print(f"  done: {knobs}: {m['wall_s']:.1f} s, F {m['midspan_force']:.6g} N", flush=True)
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    print(f"\n{'method':>22} {'radius':>7} {'layer/zone':>10} {'spheres':>7} {'wall s':>7} {'fem s':>6} {'dem s':>6} "
          f"{'overhead':>8} {'it/step':>7} {'force N':>10} {'vs FEM':>8} {'vs theory':>9}")
    for r in rows:
        width = r.get("zone") if r["method"] == "arlequin" else r.get("layer")
        name = r["method"] + (f" penalty {r['penalty']:g}" if r.get("tie") == "penalty" else "")
        print(f"{name:>22} {r['radius']:7.3f} {('default' if width is None else f'{width:.3f}'):>10} "
              f"{r['spheres']:7d} {r['wall_s']:7.1f} {r['fem_s']:6.1f} {r['dem_s']:6.1f} {r['overhead_fraction']:8.3f} "
              f"{r['iterations_mean']:7.1f} {r['midspan_force']:10.6g} {r['force_error_vs_fem']:8.3%} "
              f"{r['force_error_vs_theory']:9.3%}")


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene three-point-bending", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=("three-point-bending",))
    p.add_argument("--steps", type=int, default=tpb.QUICK_STEPS, help="load steps of every run")
    p.add_argument("--radii", type=float, nargs="+", default=[tpb.RADIUS, tpb.RADIUS / 2])
    p.add_argument("--layers", type=float, nargs="+", default=[0.05, 0.08], help="master/slave slave layers, m")
    p.add_argument("--zones", type=float, nargs="+", default=[tpb.ZONE], help="Arlequin zone widths, m")
    p.add_argument("--methods", nargs="+", choices=tpb.METHODS, default=list(tpb.METHODS))
    p.add_argument("--penalties", type=float, nargs="*", default=[],
                   help="also Arlequin rows tied by a penalty kappa / kN (each radius, each zone)")
    p.add_argument("--inprocess", action="store_true")
    p.add_argument("--json", help="write {rows, metrics} here")
    a = p.parse_args(argv)
    plan: list[dict[str, Any]] = []
    for method in a.methods:
        for radius in a.radii:
            widths = a.layers if method == "master-slave" else a.zones
            key = "layer" if method == "master-slave" else "zone"
            plan += [{"method": method, "radius": radius, key: w} for w in widths]
            if method == "arlequin":
                plan += [{"method": method, "radius": radius, "zone": w, "tie": "penalty", "penalty": k}
                         for w in widths for k in a.penalties]
    rows = rows_for(plan, a.steps, a.inprocess)
    print_table(rows)
    metrics = {"overhead_fraction_max": max(r["overhead_fraction"] for r in rows),
               "force_error_vs_fem_max": max(r["force_error_vs_fem"] for r in rows)}
    print(f"\nmetrics: {metrics}")
    if a.json:
        Path(a.json).write_text(json.dumps(_plain({"rows": rows, "metrics": metrics}), indent=1))
    return 0
