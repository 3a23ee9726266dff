"""`mupif-lite bench scene cantilever-impact`: speed against error of the cantilever-impact scene.

    mupif-lite bench scene cantilever-impact [--time 0.2] [--refine 1 2] [--penalties 3e8 1e9 3e9]
                                             [--overhead-sizes 0 1 2 4 8] [--tables error detection overhead]
                                             [--inprocess] [--json FILE]

Every row is one run over the same simulated time (the fall, the first contact at 0.130 s and what follows),
at the stable step x 0.9 of its mesh and penalty (the given 1e-4 s is refused above 1e9 N/m^3): wall
time, the apps' compute, overhead_fraction, energy drift, max penetration, and the tip deflection
history's largest difference from the finest run (finest mesh, middle penalty), relative to its
largest deflection. A second table times the contact detection alone per step (the DEM app's
compute_time over ``--detect-steps`` steps from just before the impact) against the number of contact
surface nodes, five mesh sizes: the DEM app's own detect_time / broad_phase_time (inside the detection,
the Verlet-list rebuilds counted apart), the median of ``--repeats`` repeats, in microseconds per step
and per surface node per step, and the exponent of a least-squares fit time ~ nodes^p.
A third table runs ``--overhead-steps`` steps of the scene twice, in the fall (no contact: the FEM advances
windows of steps between detections) and from the first contact on (the impactor launched at 2 m/s so that
it hits within a few hundred steps at every size; then the bounces: a detection every step while the
bodies touch or are close); the energy monitor off (its strain energy is one FEM product per
step, inside the FEM's solveStep since the windows) with the apps as processes and in-process:
overhead_fraction = 1 - (time in which the FEM or the DEM computes) / wall time, i.e. where the compute starts
to dominate the round trips (their transfer time is never counted as compute), with the FEM's next
product formed ahead (after its reply, while the DEM detects: the time counted is then the union of the
apps' busy intervals, so overhead = wall time in which no app computes / wall time) and, as the
reference in the same run, without it ("no ahead"). Beside the process rows,
the floor of a step's two exchanges measured in the same AppSet right after the run: two bare Zenoh
get/replies (no codec, no API) and two tiny API calls (p50, interleaved).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.workflow import AppSet

from workflows.contact import SURFACE_OBJECT

from . import cantilever_impact as ci

CONTACT_FROM = 0.13     # s: the detection table times the steps from here (the first contact is at 0.130 s)
CONTACT_PHASE_SPEED = 2.0   # m/s downward: the overhead table's contact phase starts a few hundred steps in


def one_run(refine: int, penalty: float, t_end: float, mode: str) -> dict[str, Any]:
    with AppSet(mode) as apps:
        wf = ci.build(apps, steps=1, refine=refine, penalty=penalty, dt=None, progress=False, stages=False)
        wf.steps = int(np.ceil(t_end / wf.dt))
        s = wf.run()
    m = s["metrics"]
    rows = s["rows"]
    return {"refine": refine, "penalty": penalty, "steps": wf.steps, "dt": wf.dt, "surface_nodes": len(wf.ids),
            "wall_s": m["wall_s"], "fem_s": m["fem_s"], "dem_s": m["dem_s"], "overhead_fraction": m["overhead_fraction"],
            "energy_drift_rel": m["energy_drift_rel"], "max_penetration": m["max_penetration"],
            "contact_force_peak": m["contact_force_peak"],
            "t": np.array([r["time"] for r in rows]), "tip": np.array([r["tip_deflection"] for r in rows])}


def detection_table(sizes: list[int], penalty: float, steps: int, repeats: int) -> dict[str, Any]:
    """The contact detection's cost per step against the surface size (in-process, DEM-side timers)."""
    rows = []
    for r in [sizes[0], *sizes]:    # the first run warms the numba cache up (not kept)
        with AppSet("inprocess") as apps:
            wf = ci.build(apps, steps=1, refine=r, penalty=penalty, dt=None, progress=False, stages=False,
                          energy_every=10 ** 9)
            wf.windows = False            # a detection every step: the cost of one detection, not the windows' saving
            start = int(CONTACT_FROM / wf.dt)
            wf.steps = start + repeats * steps
            wf.run(start)                                          # to the impact, not timed
            dem = wf.apps["dem"]
            times, broad, rebuilds, contacts = [], [], [], []
            for k in range(repeats):
                t0, b0, n0 = (float(dem.getProperty(q, 0.0, SURFACE_OBJECT).value)
                              for q in ("detect_time", "broad_phase_time", "broad_phase_rebuilds"))
                wf.run(start + (k + 1) * steps, on_row=lambda row: contacts.append(row["contacts"]))
                t1, b1, n1 = (float(dem.getProperty(q, 0.0, SURFACE_OBJECT).value)
                              for q in ("detect_time", "broad_phase_time", "broad_phase_rebuilds"))
                times.append(t1 - t0)
                broad.append(b1 - b0)
                rebuilds.append(n1 - n0)
            s = dem._app.surfaces[SURFACE_OBJECT]
            detect = float(np.median(times)) / steps
            rows.append({"refine": r, "surface_nodes": len(wf.ids), "sample_points": len(s.pt_tri),
                         "point_face_pairs": len(s.pairs), "contacts_mean": float(np.mean(contacts)),
                         "detect_us_per_step": 1e6 * detect,
                         "detect_spread": float((max(times) - min(times)) / max(np.median(times), 1e-300)),
                         "broad_us_per_rebuild": 1e6 * sum(broad) / max(sum(rebuilds), 1),
                         "rebuilds_per_100_steps": 100.0 * sum(rebuilds) / (repeats * steps),
                         "narrow_us_per_step": 1e6 * (float(np.median(times)) - float(np.median(broad))) / steps})
    rows = rows[1:]
    nodes = np.array([d["surface_nodes"] for d in rows], float)
    fit = {"exponent_detect": float(np.polyfit(np.log(nodes), np.log([d["detect_us_per_step"] for d in rows]), 1)[0]),
           "exponent_narrow": float(np.polyfit(np.log(nodes), np.log([max(d["narrow_us_per_step"], 1e-9)
                                                                          for d in rows]), 1)[0])}
    print(f"\n{'refine':>6} {'nodes':>6} {'points':>7} {'pairs':>7} {'contacts':>8} {'detect us/step':>14} "
          f"{'spread':>6} {'us/node/step':>12} {'narrow us':>9} {'rebuild us':>10} {'rebuilds/100':>12}"
          f"   (in-process; DEM detect_time, median of {repeats} x {steps} steps from t = {CONTACT_FROM} s)")
    for d in rows:
        print(f"{d['refine']:6d} {d['surface_nodes']:6d} {d['sample_points']:7d} {d['point_face_pairs']:7d} "
              f"{d['contacts_mean']:8.1f} {d['detect_us_per_step']:14.1f} {d['detect_spread']:6.2f} "
              f"{d['detect_us_per_step'] / d['surface_nodes']:12.3f} {d['narrow_us_per_step']:9.1f} "
              f"{d['broad_us_per_rebuild']:10.1f} {d['rebuilds_per_100_steps']:12.2f}")
    print(f"fit detect us/step ~ nodes^p: p = {fit['exponent_detect']:.2f} (narrow phase alone: "
          f"{fit['exponent_narrow']:.2f}); linear is 1")
    return {"rows": rows, **fit}


def timed_phase(wf: Any, phase: str, steps: int) -> dict[str, float]:
    """Time ``steps`` steps of a built scene: from the start (after 20 warm-up steps: the DEM's first detection
    loads its kernels) in the fall, or from the first step in contact on (the bounces: detections every step
    while touching or close, windows in between); ms per step from the run's own timers."""
    wf.steps = 10 ** 6
    wf.run(20)
    while phase == "contact" and not any(r["contacts"] for r in wf.rows):
        wf.run(wf.n + 25)
    start = wf.n
    wf.steps = start + steps
    wall, fem, dem, saved = wf.timers.wall, wf.timers.compute("fem"), wf.timers.compute("dem"), wf.dem_calls_saved
    busy = wf.timers.busy_seconds()
    wf.run()
    wall, fem, dem = wf.timers.wall - wall, wf.timers.compute("fem") - fem, wf.timers.compute("dem") - dem
    # the time in which some app computed (the FEM's product formed ahead overlaps the DEM's detection)
    busy = fem + dem if busy is None else wf.timers.busy_seconds() - busy
    return {"wall_ms_per_step": 1e3 * wall / steps, "fem_ms_per_step": 1e3 * fem / steps,
            "dem_ms_per_step": 1e3 * dem / steps, "busy_ms_per_step": 1e3 * busy / steps,
            "overhead_fraction": 1.0 - busy / wall,
            "dem_calls_per_step": 1.0 - (wf.dem_calls_saved - saved) / steps,
            "contact_steps": sum(1 for r in wf.rows[start:] if r["contacts"])}


def overhead_table(sizes: list[int], penalty: float, steps: int) -> list[dict[str, Any]]:
    """overhead_fraction against the mesh size, apps as processes and in-process (same sizes, same run), in the
    fall (no contact: windows of FEM steps between detections) and from the first contact on."""
    out = []
    for r in sizes:
        layout, refine = ("seed", 1) if r == 0 else ("fine", r)
        for phase in ("fall", "contact"):
            row: dict[str, Any] = {"mesh": "seed 32 el." if r == 0 else f"refine {r}", "refine": r, "phase": phase}
            for key, mode, ahead in (("process", "process", True), ("serial", "process", False),
                                     ("inprocess", "inprocess", True)):
                with AppSet(mode) as apps:
                    # the contact phase: the impactor given 2 m/s hits at ~0.02 s, not after 0.13 s of fall
                    wf = ci.build(apps, steps=1, refine=refine, penalty=penalty, dt=None, progress=False,
                                  stages=False, layout=layout, energy_every=10 ** 9, ahead=ahead,
                                  speed=CONTACT_PHASE_SPEED if phase == "contact" else 0.0)
                    timing = timed_phase(wf, phase, steps)
                    if key == "process":
                        row.update(round_trip_floor(apps, wf))
                row.update({"surface_nodes": len(wf.ids), **{f"{key}_{k}": v for k, v in timing.items()}})
            out.append(row)
            print(f"  done: overhead, {row['mesh']}, {phase}: {json.dumps(row, default=float)}", flush=True)
    print(f"\n{'mesh':>12} {'phase':>7} {'nodes':>6} | {'process: wall ms/step':>21} {'fem':>6} {'dem':>6} {'rest':>6} "
          f"{'2 x bare':>8} {'2 x call':>8} {'overhead':>8} {'DEM calls/step':>14} | {'no ahead: wall':>14} {'rest':>6} "
          f"{'overhead':>8} | {'in-process: wall':>16} {'fem':>6} {'dem':>6} {'overhead':>8}   ({steps} steps, ms per step)")
    for row in out:
        rest = row["process_wall_ms_per_step"] - row["process_busy_ms_per_step"]
        serial_rest = row["serial_wall_ms_per_step"] - row["serial_busy_ms_per_step"]
        print(f"{row['mesh']:>12} {row['phase']:>7} {row['surface_nodes']:6d} | {row['process_wall_ms_per_step']:21.3f} "
              f"{row['process_fem_ms_per_step']:6.3f} {row['process_dem_ms_per_step']:6.3f} {rest:6.3f} "
              f"{2e-3 * row['bare_zenoh_us']:8.3f} {2e-3 * row['tiny_call_us']:8.3f} "
              f"{row['process_overhead_fraction']:8.3f} {row['process_dem_calls_per_step']:14.3f} | "
              f"{row['serial_wall_ms_per_step']:14.3f} {serial_rest:6.3f} {row['serial_overhead_fraction']:8.3f} | "
              f"{row['inprocess_wall_ms_per_step']:16.3f} {row['inprocess_fem_ms_per_step']:6.3f} "
              f"{row['inprocess_dem_ms_per_step']:6.3f} {row['inprocess_overhead_fraction']:8.3f}")
    print("rest = wall - the time in which the FEM or the DEM computed (their busy intervals' union: with the FEM's next "
          "product formed ahead, fem + dem exceeds wall - rest); overhead = rest / wall; no ahead: the same processes with "
          "the FEM forming its product inside the next solveStep (the reference: each app computes only while called); "
          "2 x bare: two bare Zenoh get/reply round trips (no codec, no API), "
          "2 x call: two tiny API calls (getProperty), both p50 in the same AppSet right after the run: the floor "
          "of a step's two exchanges; DEM calls/step < 1: steps inside windows (no contact could start)")
    return out


def round_trip_floor(apps: AppSet, wf: Any, calls: int = 300) -> dict[str, float]:
    """p50 of a bare Zenoh get/reply and of a tiny API call to the scene's DEM app, interleaved (us)."""
    from mupif_lite.bench_transport import BareZenoh, interleaved_latencies
    bare = BareZenoh(apps.launcher.node)
    try:
        dem = wf.apps["dem"]
        lat = interleaved_latencies({"bare": bare.get, "call": lambda: dem.getProperty("compute_time", 0.0)}, calls)
    finally:
        bare.close()
    return {"bare_zenoh_us": float(np.median(lat["bare"]) * 1e6), "tiny_call_us": float(np.median(lat["call"]) * 1e6)}


def error_table(refine: list[int], penalties: list[float], t_end: float, mode: str) -> list[dict[str, Any]]:
    """Speed against error over mesh size and penalty (the tip history against the finest run)."""
    mid = sorted(penalties)[len(penalties) // 2]
    plan = [(refine[0], k) for k in sorted(penalties)] + [(r, mid) for r in refine[1:]]
    runs = []
    for r, k in plan:
        runs.append(one_run(r, k, t_end, mode))
        print(f"  done: refine {r}, penalty {k:.3g}: {runs[-1]['wall_s']:.2f} s", flush=True)
    finest = next(x for x in runs if x["refine"] == refine[-1] and x["penalty"] == mid)
    for x in runs:
        ref = np.interp(x["t"], finest["t"], finest["tip"])
        x["tip_error"] = float(np.abs(x["tip"] - ref).max() / np.abs(finest["tip"]).max())
        x["reference"] = x is finest
    print(f"\n{'refine':>6} {'penalty':>8} {'nodes':>6} {'dt s':>9} {'steps':>6} {'wall s':>7} {'fem s':>6} {'dem s':>6} "
          f"{'overhead':>8} {'drift':>8} {'pen mm':>7} {'peak N':>8} {'tip err':>8}")
    for x in runs:
        err = "(ref)" if x["reference"] else f"{x['tip_error']:.2%}"
        print(f"{x['refine']:6d} {x['penalty']:8.2g} {x['surface_nodes']:6d} {x['dt']:9.3g} {x['steps']:6d} {x['wall_s']:7.2f} "
              f"{x['fem_s']:6.2f} {x['dem_s']:6.2f} {x['overhead_fraction']:8.3f} {x['energy_drift_rel']:8.2e} "
              f"{1e3 * x['max_penetration']:7.3f} {x['contact_force_peak']:8.4g} {err:>8}")
    return runs


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene cantilever-impact", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=("cantilever-impact",))
    p.add_argument("--time", type=float, default=0.2, help="simulated time of every run, s")
    p.add_argument("--refine", type=int, nargs="+", default=[1, 2], help="mesh refinement factors")
    p.add_argument("--penalties", type=float, nargs="+", default=[3e8, 1e9, 3e9], help="N/m^3, at the coarsest mesh")
    p.add_argument("--detect-sizes", type=int, nargs="+", default=[1, 2, 3, 4, 5],
                   help="refinements for the detection table")
    p.add_argument("--detect-steps", type=int, default=200, help="timed steps per repeat (from the impact on)")
    p.add_argument("--repeats", type=int, default=3, help="repeats of each detection timing (the median is kept)")
    p.add_argument("--overhead-sizes", type=int, nargs="+", default=[1, 2, 3, 4],
                   help="refinements for the overhead table (0: the seed's 32-element layout)")
    p.add_argument("--overhead-steps", type=int, default=200, help="steps of each overhead run (from the start)")
    p.add_argument("--inprocess", action="store_true")
    p.add_argument("--tables", nargs="+", choices=("error", "detection", "overhead"),
                   default=["error", "detection", "overhead"], help="which of the three tables to run")
    p.add_argument("--json", help="write {rows, detection, detection_fit, overhead} here")
    a = p.parse_args(argv)
    mode = "inprocess" if a.inprocess else "process"
    runs = error_table(sorted(a.refine), a.penalties, a.time, mode) if "error" in a.tables else []
    mid = sorted(a.penalties)[len(a.penalties) // 2]
    detection = (detection_table(a.detect_sizes, mid, a.detect_steps, a.repeats) if "detection" in a.tables
                 else {"rows": []})
    overhead = overhead_table(a.overhead_sizes, mid, a.overhead_steps) if "overhead" in a.tables else []
    if a.json:
        plain = [{k: v for k, v in x.items() if k not in ("t", "tip")} for x in runs]
        fit = {k: v for k, v in detection.items() if k != "rows"}
        Path(a.json).write_text(json.dumps({"rows": plain, "detection": detection["rows"], "detection_fit": fit,
                                            "overhead": overhead}, indent=1, default=float))
    return 0
