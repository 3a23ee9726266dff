"""`mupif-lite bench scene NAME`: speed against error of a seed scene. This module holds the soil-tire
bench and dispatches the others (`three-point-bending`: :mod:`.three_point_bending_bench`,
`cantilever-impact`: :mod:`.cantilever_bench`, `uniaxial-strain`: :mod:`.uniaxial_strain_bench`).

    mupif-lite bench scene soil-tire [--steps 100] [--inprocess] [--no-yade] [--json FILE]

Knobs: particle radius, DEM steps per coupling step (substeps), staggered vs implicit. Every row is one
run (apps as processes unless --inprocess) with its wall time, overhead_fraction and peak hub force; the
error is the peak hub force against the finest run of the same table (smallest radius, most substeps,
implicit). The same scene through the YADE backend (the smallest radius, the fewest substeps) is run in
the same session, its wall time, DEM compute time and peak beside builtin's.
"""
from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from .soil_tire_setup import QUICK_SPHERE_RADIUS, SPHERE_RADIUS

SCENES = ("soil-tire",)
OTHER_BENCHES = {  # scene -> module whose bench(argv) takes the scene name and its options
    "three-point-bending": ".three_point_bending_bench",
    "cantilever-impact": ".cantilever_bench",
    "uniaxial-strain": ".uniaxial_strain_bench",
}


def run_scene(radius: float, k: int, scheme: str, backend: str, steps: int, inprocess: bool) -> dict[str, Any]:
    """One `mupif-lite run soil-tire --quick ...` in a fresh process (fair timings, no state shared
    between runs; a second process-mode AppSet in one process can hang in its first large call, see the
    README), its metrics from --json."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "workflows.scenes.soil_tire", "--quick", "--steps", str(steps), "--substeps",
               str(k), "--radius", str(radius), "--scheme", scheme, "--dem-backend", backend, "--out", tmp,
               "--json", str(out)] + (["--inprocess"] if inprocess else [])
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"bench scene: {' '.join(cmd[2:])} failed: {done.stderr.strip().splitlines()[-1:]}")
        return json.loads(out.read_text())["metrics"]


def soil_tire_rows(steps: int, inprocess: bool, yade: bool, radii: list[float], substeps: list[int]) -> list[dict]:
    plan = [(r, k, "staggered", "builtin") for r in radii for k in substeps]
    plan += [(radii[0], substeps[0], "implicit", "builtin"), (radii[-1], substeps[-1], "implicit", "builtin")]
    if yade:
        plan.append((radii[-1], substeps[0], "staggered", "yade"))   # the scene's own radius
    rows = []
    for radius, k, scheme, backend in plan:
        m = run_scene(radius, k, scheme, backend, steps, inprocess and backend == "builtin")
        row = {"radius": radius, "substeps": k, "scheme": scheme, "backend": backend, "wall_s": m["wall_s"],
               "fem_s": m["fem_s"], "dem_s": m["dem_s"], "overhead_fraction": m["overhead_fraction"],
               "hub_force_peak": m["hub_force_peak"], "particles": m["particles"],
               "iterations_mean": m["iterations_mean"], "unbalanced_force_max": m["unbalanced_force_max"]}
        rows.append(row)
        print(f"  done: r {radius * 1e3:.1f} mm, k {k}, {scheme}, {backend}: {m['wall_s']:.2f} s, "
              f"peak {m['hub_force_peak']:.4g} N", flush=True)
    builtin = [r for r in rows if r["backend"] == "builtin"]
    finest = min(builtin, key=lambda r: (r["radius"], -r["substeps"], r["scheme"] != "implicit"))
    for r in rows:
        r["peak_error"] = abs(r["hub_force_peak"] / finest["hub_force_peak"] - 1)
        r["reference"] = r is finest
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"\n{'radius mm':>9} {'k':>4} {'scheme':>9} {'backend':>7} {'particles':>9} {'wall s':>8} {'dem s':>7} "
          f"{'overhead':>8} {'it/step':>7} {'unbal max':>9} {'peak N':>10} {'error':>8}")
    for r in rows:
        error = "(ref)" if r["reference"] else f"{r['peak_error']:.2%}"
        print(f"{r['radius'] * 1e3:9.1f} {r['substeps']:4d} {r['scheme']:>9} {r['backend']:>7} {r['particles']:9d} "
              f"{r['wall_s']:8.2f} {r['dem_s']:7.2f} {r['overhead_fraction']:8.3f} {r['iterations_mean']:7.2f} "
              f"{r['unbalanced_force_max']:9.3g} {r['hub_force_peak']:10.4g} "
              f"{error:>8}")


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=SCENES)
    p.add_argument("--steps", type=int, default=100, help="coupling steps of every run (0 -> 0.01 -> 0)")
    p.add_argument("--radii", type=float, nargs="+", default=[QUICK_SPHERE_RADIUS, SPHERE_RADIUS])
    p.add_argument("--substeps", type=int, nargs="+", default=[10, 20, 40])
    p.add_argument("--inprocess", action="store_true")
    p.add_argument("--no-yade", action="store_true", help="skip the YADE backend row")
    p.add_argument("--json", help="write {rows, metrics} here")
    a = p.parse_args(argv)
    yade = not a.no_yade
    if yade:
        from apps.dem_app.yade_backend.env import yade_missing_reason
        reason = yade_missing_reason()
        if reason:
            print(f"bench scene: no YADE row ({reason})")
            yade = False
    radii = sorted(a.radii, reverse=True)
    rows = soil_tire_rows(a.steps, a.inprocess, yade, radii, sorted(a.substeps))
    print_table(rows)
    metrics: dict[str, Any] = {}
    yrows = [r for r in rows if r["backend"] == "yade"]
    if yrows:
        twin = next(r for r in rows if r["backend"] == "builtin" and r["radius"] == yrows[0]["radius"]
                    and r["substeps"] == yrows[0]["substeps"] and r["scheme"] == yrows[0]["scheme"])
        metrics = {"yade_wall_s": yrows[0]["wall_s"], "builtin_wall_s": twin["wall_s"],
                   "yade_dem_s": yrows[0]["dem_s"], "builtin_dem_s": twin["dem_s"],
                   "dem_speedup_vs_yade": yrows[0]["dem_s"] / twin["dem_s"],
                   "yade_hub_force_peak": yrows[0]["hub_force_peak"], "builtin_hub_force_peak": twin["hub_force_peak"],
                   "yade_peak_rel_diff": abs(yrows[0]["hub_force_peak"] / twin["hub_force_peak"] - 1)}
        print(f"\nYADE vs builtin (same packing, r {twin['radius'] * 1e3:.1f} mm, k {twin['substeps']}): DEM compute "
              f"{yrows[0]['dem_s']:.2f} s vs {twin['dem_s']:.2f} s ({metrics['dem_speedup_vs_yade']:.1f}x), peak hub "
              f"force {yrows[0]['hub_force_peak']:.4g} vs {twin['hub_force_peak']:.4g} N "
              f"({metrics['yade_peak_rel_diff']:.2%})")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "metrics": metrics}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    names = ", ".join(["soil-tire", *OTHER_BENCHES])
    if not argv or argv[0] != "bench" or len(argv) < 2:
        print(f"usage: mupif-lite bench scene NAME [options]  (NAME: {names}; see NAME --help)", file=sys.stderr)
        return 2
    scene = argv[1]
    if scene in OTHER_BENCHES:
        return importlib.import_module(OTHER_BENCHES[scene], __package__).bench(argv[1:])
    if scene not in SCENES:
        print(f"mupif-lite bench scene: unknown scene {scene!r}; known: {names}", file=sys.stderr)
        return 2
    return bench(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
