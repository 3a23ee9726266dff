"""`mupif-lite bench scene cantilever-impact`: speed against error of the cantilever-impact scene.

    mupif-lite bench scene cantilever-impact [--time 0.2] [--refine 1 2] [--penalties 3e8 1e9 3e9]
                                             [--inprocess] [--json FILE]

Every row is one run over the same simulated time (the fall, the impact at 0.115 s and what follows),
at the stable step x 0.9 of its mesh and penalty (the given 1e-4 s is refused above 1e9 N/m^3): wall
time, the apps' compute, overhead_fraction, energy drift, max penetration, and the tip deflection
history's largest difference from the finest run (finest mesh, middle penalty), relative to its
largest deflection. A second table times the contact detection alone per step (the DEM app's
compute_time over ``--detect-steps`` steps from just before the impact) against the number of contact
surface nodes, three mesh sizes.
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

CONTACT_FROM = 0.11     # s: the detection table times the steps from here (the impact is at 0.115 s)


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


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene cantilever-impact", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=("cantilever-impact",))
    p.add_argument("--time", type=float, default=0.2, help="simulated time of every run, s")
    p.add_argument("--refine", type=int, nargs="+", default=[1, 2], help="mesh refinement factors")
    p.add_argument("--penalties", type=float, nargs="+", default=[3e8, 1e9, 3e9], help="N/m^3, at the coarsest mesh")
    p.add_argument("--detect-sizes", type=int, nargs="+", default=[1, 2, 3], help="refinements for the detection table")
    p.add_argument("--detect-steps", type=int, default=300)
    p.add_argument("--inprocess", action="store_true")
    p.add_argument("--json", help="write {rows, detection} here")
    a = p.parse_args(argv)
    mode = "inprocess" if a.inprocess else "process"
    refine = sorted(a.refine)
    mid = sorted(a.penalties)[len(a.penalties) // 2]
    plan = [(refine[0], k) for k in sorted(a.penalties)] + [(r, mid) for r in refine[1:]]
    runs = []
    for r, k in plan:
        runs.append(one_run(r, k, a.time, mode))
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
    detection = []
    for r in [a.detect_sizes[0], *a.detect_sizes]:    # the first run warms the numba cache up (not kept)
        with AppSet("inprocess") as apps:
            wf = ci.build(apps, steps=1, refine=r, penalty=mid, dt=None, progress=False, stages=False,
                          energy_every=10 ** 9)
            wf.steps = int(CONTACT_FROM / wf.dt) + a.detect_steps
            wf.run(int(CONTACT_FROM / wf.dt))                 # to the impact, not timed
            before, contacts = wf.timers.compute("dem"), []
            wf.run(on_row=lambda row: contacts.append(row["contacts"]))
            s = wf.apps["dem"]._app.surfaces[SURFACE_OBJECT]
            detection.append({"refine": r, "surface_nodes": len(wf.ids), "candidates": len(s.pairs),
                              "contacts_mean": float(np.mean(contacts)),
                              "dem_us_per_step": 1e6 * (wf.timers.compute("dem") - before) / a.detect_steps})
    detection = detection[1:]
    base = detection[0]["dem_us_per_step"] / detection[0]["surface_nodes"]
    print(f"\n{'refine':>6} {'nodes':>6} {'pairs':>6} {'contacts':>8} {'detect us/step':>14} {'us/node':>8} {'vs linear':>9}"
          f"   (in-process, DEM compute only, {a.detect_steps} steps from t = {CONTACT_FROM} s)")
    for d in detection:
        per = d["dem_us_per_step"] / d["surface_nodes"]
        print(f"{d['refine']:6d} {d['surface_nodes']:6d} {d['candidates']:6d} {d['contacts_mean']:8.1f} "
              f"{d['dem_us_per_step']:14.1f} {per:8.3f} {per / base:9.2f}")
    if a.json:
        plain = [{k: v for k, v in x.items() if k not in ("t", "tip")} for x in runs]
        Path(a.json).write_text(json.dumps({"rows": plain, "detection": detection}, indent=1, default=float))
    return 0
