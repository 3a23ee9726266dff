"""`mupif-lite bench scene arlequin-penalty`: the penalty tie's stiffness kappa against its ghost forces, the DEM's
time step and the coupling's cost, on the Arlequin patch block (workflows/scenes/volume_patch.py: a zone of 0.1,
alpha_DEM 0.625 / 0.39 / 0.24 in the outer element layer of the region, 1331 spheres).

    mupif-lite bench scene arlequin-penalty [--penalties 1 10 100 1000] [--strain 1e-4] [--mode tension|shear]
                                            [--json FILE]

Each row: the block under a uniform strain (the exact answer), the tie kappa = penalty x kN, in-process apps; the
largest deviation from the uniform field at the FEM nodes, the free (core) particles and the tied (zone) particles,
relative to the largest displacement (the ghost-force error: a uniform strain stays uniform without ghost forces);
the DEM's time step against its untied step; coupling iterations, DEM steps and wall time. The last row is the
strong tie (zone particles slaves, kappa -> infinity) for reference. The strain is 1e-4 rather than the master/slave
patch test's 1e-6: a tie kappa x (target - x) between absolute positions carries kappa x (rounding of x ~ 3e-17 m),
which at 1e-6 is above the relaxation tolerance; the DEM's geometric nonlinearity (the strong-tie row) is then 1e-8.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.workflow import AppSet

from ..arlequin import ArlequinCoupling
from ..arlequin_penalty import ArlequinPenaltyCoupling
from .volume_patch import ARLEQUIN_REGION, ARLEQUIN_ZONE, arlequin_scene, exact, patch_problem

PENALTIES = (1.0, 10.0, 100.0, 1000.0)
OPTIONS = dict(rtol=1e-9, ftol=1e-5, relax_max_steps=4_000_000, progress=False)


def relax_tol(penalty: float | None) -> float:
    """The DEM relaxation tolerance of a row: 1e-8, times kappa / (10 kN) above 10 kN. A tie's force
    kappa (target - x) carries kappa x the rounding of x (~3e-17 m at 0.3 m), which the unbalanced-force ratio
    sees as (kappa / kN) x 3e-17 / (e d) ~ 1e-11 kappa / kN at e = 1e-4: the relaxation cannot go below that."""
    return 1e-8 * max(1.0, (penalty or 0.0) / 10.0)


def patch_row(penalty: float | None, mode: str = "tension", strain: float = 1e-4) -> dict[str, Any]:
    """One patch run (penalty None: the strong tie); errors relative to the largest exact displacement."""
    t0 = time.perf_counter()
    with AppSet("inprocess") as apps:
        fem, dem = apps.get("fem"), apps.get("dem")
        if penalty is None:
            wf = ArlequinCoupling(fem, dem, region=ARLEQUIN_REGION, zone=ARLEQUIN_ZONE, relax_tol=relax_tol(None),
                                  **OPTIONS)
        else:
            wf = ArlequinPenaltyCoupling(fem, dem, region=ARLEQUIN_REGION, zone=ARLEQUIN_ZONE, penalty=penalty,
                                         relax_tol=relax_tol(penalty), **OPTIONS)
        wf.initialize(fem_problem=patch_problem(mode, strain), dem_scene=arlequin_scene(), steps=1)
        summary = wf.run()
        u = np.asarray(fem.getField("displacement", 1.0).values)
        xp = np.asarray(dem.getField("particle_position", 1.0).values)
        dt = float(dem.getProperty("time_step", 1.0).value)
    m = summary["metrics"]
    scale = np.abs(exact(mode, strain, np.asarray(wf.mesh.points))).max()
    dev = np.abs(xp - wf.x0 - exact(mode, strain, wf.x0)).max(axis=1) / scale
    return {"penalty": penalty, "tie": "strong" if penalty is None else "penalty", "mode": mode, "strain": strain,
            "relax_tol": relax_tol(penalty),
            "fem_error": float(np.abs(u - exact(mode, strain, np.asarray(wf.mesh.points))).max() / scale),
            "free_error": float(dev[wf.free].max()), "tied_error": float(dev[wf.slaves].max()),
            "dem_time_step": dt, "dem_time_step_untied": m.get("dem_time_step_untied") or dt,
            "iterations": m["iterations_mean"], "dem_steps": m["dem_steps"],
            "force_balance_rel": m["force_balance_rel_max"], "moment_balance_rel": m["moment_balance_rel_max"],
            "wall_s": time.perf_counter() - t0}


def table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'kappa/kN':>9} {'FEM err':>9} {'free err':>9} {'tied err':>9} {'dt/dt_untied':>12} {'iter':>5} "
            f"{'DEM steps':>10} {'relax tol':>9} {'balance':>8} {'wall s':>7}")
    lines = [head]
    for r in rows:
        k = "strong" if r["penalty"] is None else f"{r['penalty']:g}"
        lines.append(f"{k:>9} {r['fem_error']:9.2e} {r['free_error']:9.2e} {r['tied_error']:9.2e} "
                     f"{r['dem_time_step'] / r['dem_time_step_untied']:12.3f} {r['iterations']:5.0f} {r['dem_steps']:10d} "
                     f"{r['relax_tol']:9.0e} {max(r['force_balance_rel'], r['moment_balance_rel']):8.1e} {r['wall_s']:7.1f}")
    return "\n".join(lines)


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene arlequin-penalty", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--penalties", type=float, nargs="+", default=list(PENALTIES), help="kappa / kN values")
    p.add_argument("--strain", type=float, default=1e-4)
    p.add_argument("--mode", choices=("tension", "shear"), default="tension")
    p.add_argument("--no-strong", action="store_true", help="leave out the strong-tie reference row")
    p.add_argument("--json", help="write the rows here too")
    a = p.parse_args(argv)
    rows = []
    for k in [*a.penalties, *([] if a.no_strong else [None])]:
        rows.append(patch_row(k, a.mode, a.strain))
        print(table(rows).splitlines()[-1] if len(rows) > 1 else table(rows), flush=True)
    print(table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0
