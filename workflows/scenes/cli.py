"""`mupif-lite bench scene NAME`: speed against error of a seed scene. This module holds the soil-tire
bench and dispatches the others (`three-point-bending`: :mod:`.three_point_bending_bench`,
`cantilever-impact`: :mod:`.cantilever_bench`, `uniaxial-strain`: :mod:`.uniaxial_strain_bench`,
`arlequin-penalty`: :mod:`.arlequin_penalty_bench`, `wave-bar`: :mod:`.wave_bar`, `wave-zone`: :mod:`.wave_zone`).

    mupif-lite bench scene soil-tire [--steps 60] [--radius R] [--relax-tols T ...] [--substeps K ...]
                                     [--steps-list S ...] [--element-sizes H ...] [--inprocess] [--no-yade]
                                     [--json FILE]

One knob at a time around a base run (the --quick scene: r = 9 mm, the scene's default relaxation
tolerance, substeps, coupling steps and tire mesh): the soil's relaxation tolerance (0: no relaxation,
the k DEM steps only), DEM steps per coupling step, coupling steps (the loading rate), the tire element
size, the implicit scheme, and the YADE backend. Every row is one run in a fresh process (apps as
processes unless --inprocess) with its wall time, overhead_fraction, DEM steps and peak hub force; the
error is the peak against the finest run of the same knob (tightest tolerance, most substeps, most
coupling steps, finest mesh; scheme and backend rows against the base).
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

from .soil_tire import DEFAULT_SUBSTEPS, QUICK_STEPS, RELAX_TOL
from .soil_tire_setup import ELEMENT_SIZE, QUICK_ELEMENT_SIZE, QUICK_SPHERE_RADIUS

SCENES = ("soil-tire",)
OTHER_BENCHES = {  # scene -> module whose bench(argv) takes the scene name and its options
    "three-point-bending": ".three_point_bending_bench",
    "cantilever-impact": ".cantilever_bench",
    "uniaxial-strain": ".uniaxial_strain_bench",
    "arlequin-penalty": ".arlequin_penalty_bench",
    "wave-bar": ".wave_bar",
    "wave-zone": ".wave_zone",
}
OPTIONS = {"radius": "--radius", "substeps": "--substeps", "steps": "--steps", "scheme": "--scheme",
           "backend": "--dem-backend", "relax_tol": "--relax-tol", "element_size": "--element-size"}


def run_scene(inprocess: bool = False, **knobs: Any) -> dict[str, Any]:
    """One `mupif-lite run soil-tire --quick ...` in a fresh process (fair timings, no state shared
    between runs: no warm caches or compiled kernels carried from one row to the next), its metrics from
    --json. ``knobs``: keys of OPTIONS."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "workflows.scenes.soil_tire", "--quick", "--out", tmp, "--json", str(out)]
        for key, value in knobs.items():
            cmd += [OPTIONS[key], str(value)]
        cmd += ["--inprocess"] if inprocess else []
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"bench scene: {' '.join(cmd[2:])} failed: {done.stderr.strip().splitlines()[-1:]}")
        return json.loads(out.read_text())["metrics"]


def soil_tire_rows(base: dict[str, Any], knobs: dict[str, list], inprocess: bool, yade: bool) -> list[dict]:
    """Rows of (knob, value): each knob's values with the others at ``base``; the error of each row's peak
    against the finest value of its knob (the base for scheme and backend)."""
    plan = list(dict.fromkeys((knob, v) for knob, values in knobs.items() for v in values))
    plan.append(("scheme", "implicit"))
    if yade:
        plan.append(("backend", "yade"))
    rows, done = [], {}
    for knob, value in plan:
        setting = dict(base, **{knob: value})
        key = tuple(sorted(setting.items()))
        if key not in done:    # the base run appears in every knob's list once
            m = run_scene(inprocess and setting["backend"] == "builtin", **setting)
            done[key] = m
            print(f"  done: {knob} = {value}: {m['wall_s']:.2f} s, peak {m['hub_force_peak']:.4g} N", flush=True)
        m = done[key]
        rows.append({"knob": knob, "value": value, **setting, "wall_s": m["wall_s"], "fem_s": m["fem_s"],
                     "dem_s": m["dem_s"], "overhead_fraction": m["overhead_fraction"], "dem_steps": m["dem_steps"],
                     "hub_force_peak": m["hub_force_peak"], "particles": m["particles"],
                     "iterations_mean": m["iterations_mean"], "unbalanced_force_max": m["unbalanced_force_max"],
                     "relax_capped_steps": m.get("relax_capped_steps", 0)})
    finest = {"relax_tol": lambda v: v if v > 0 else float("inf"), "substeps": lambda v: -v, "steps": lambda v: -v,
              "element_size": lambda v: v}
    base_peak = done[tuple(sorted(base.items()))]["hub_force_peak"]
    for r in rows:
        family = [q for q in rows if q["knob"] == r["knob"]]
        ref = min(family, key=lambda q: finest[q["knob"]](q["value"])) if r["knob"] in finest else None
        ref_peak = ref["hub_force_peak"] if ref is not None else base_peak
        r["reference"] = ref is r
        r["peak_error"] = abs(r["hub_force_peak"] / ref_peak - 1)
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"\n{'knob':>12} {'value':>9} {'particles':>9} {'DEM steps':>9} {'wall s':>8} {'dem s':>7} {'overhead':>8} "
          f"{'it/step':>7} {'unbal max':>9} {'capped':>6} {'peak N':>10} {'error':>8}")
    for r in rows:
        error = "(ref)" if r["reference"] else f"{r['peak_error']:.2%}"
        print(f"{r['knob']:>12} {str(r['value']):>9} {r['particles']:9d} {r['dem_steps']:9d} {r['wall_s']:8.2f} "
              f"{r['dem_s']:7.2f} {r['overhead_fraction']:8.3f} {r['iterations_mean']:7.2f} "
              f"{r['unbalanced_force_max']:9.3g} {r['relax_capped_steps']:6d} {r['hub_force_peak']:10.4g} {error:>8}")


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=SCENES)
    p.add_argument("--steps", type=int, default=QUICK_STEPS, help="coupling steps of the base run (0 -> 0.01 -> 0)")
    p.add_argument("--radius", type=float, default=QUICK_SPHERE_RADIUS, help="particle radius of every run")
    p.add_argument("--relax-tols", type=float, nargs="*", default=sorted({0.0, 0.1, 0.05, RELAX_TOL, 0.002}, reverse=True),
                   help="relaxation tolerances (0: none)")
    p.add_argument("--substeps", type=int, nargs="*", default=[10, DEFAULT_SUBSTEPS, 40])
    p.add_argument("--steps-list", type=int, nargs="*", default=[30, QUICK_STEPS, 120], help="coupling steps")
    p.add_argument("--element-sizes", type=float, nargs="*", default=[0.03, ELEMENT_SIZE, 0.06, QUICK_ELEMENT_SIZE],
                   help="tire element sizes")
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
    base = {"radius": a.radius, "substeps": DEFAULT_SUBSTEPS, "steps": a.steps, "scheme": "staggered",
            "backend": "builtin", "relax_tol": RELAX_TOL, "element_size": QUICK_ELEMENT_SIZE}
    knobs = {"relax_tol": a.relax_tols, "substeps": a.substeps, "steps": a.steps_list, "element_size": a.element_sizes}
    rows = soil_tire_rows(base, {k: v for k, v in knobs.items() if v}, a.inprocess, yade)
    print_table(rows)
    metrics: dict[str, Any] = {}
    yrows = [r for r in rows if r["backend"] == "yade"]
    if yrows:
        twin = next(r for r in rows if r["knob"] == "relax_tol" and r["value"] == RELAX_TOL)
        y = yrows[0]
        metrics = {"yade_wall_s": y["wall_s"], "builtin_wall_s": twin["wall_s"], "yade_dem_s": y["dem_s"],
                   "builtin_dem_s": twin["dem_s"], "yade_dem_steps": y["dem_steps"], "builtin_dem_steps": twin["dem_steps"],
                   "dem_speedup_vs_yade": (y["dem_s"] / y["dem_steps"]) / (twin["dem_s"] / twin["dem_steps"]),
                   "yade_hub_force_peak": y["hub_force_peak"], "builtin_hub_force_peak": twin["hub_force_peak"],
                   "yade_peak_rel_diff": abs(y["hub_force_peak"] / twin["hub_force_peak"] - 1)}
        print(f"\nYADE vs builtin (same packing and knobs): DEM compute per DEM step {1e3 * y['dem_s'] / y['dem_steps']:.3g} "
              f"vs {1e3 * twin['dem_s'] / twin['dem_steps']:.3g} ms ({metrics['dem_speedup_vs_yade']:.1f}x), peak hub force "
              f"{y['hub_force_peak']:.4g} vs {twin['hub_force_peak']:.4g} N ({metrics['yade_peak_rel_diff']:.2%})")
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
