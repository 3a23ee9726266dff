"""Is the penalty-tied beam's DEM path dependent? `python3 -m workflows.scenes.three_point_bending_path [--k1 1 --k2 5]
[--block-spins]` (in-process, a few minutes).

The bending scene's DEM with its ties and bond weights (``--method arlequin --tie penalty``) gets the tie targets
x0 + P u (u: the same beam without DEM, linear static, at full deflection) on its initial state in k1 and in k2
equal increments, each relaxed by the DEM app to the run's ``relax_tol``, then ``--settle`` more solveSteps at the
final targets. A path-independent (elastic) DEM gives the same state both ways; printed: the largest difference of
the tie forces and of the particle displacements, and (with every spin blocked, where it is the whole tangential
motion) how far each bond's shear force is from -k_T times its total tangential displacement. The same path twice
is compared too (the control: 0). Measured numbers: README, three-point bending, "Cause, measured".
"""
from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from mupif_lite import Field, Property, TimeStep
from mupif_lite.field import Location
from mupif_lite.workflow import AppSet

from . import three_point_bending as tpb


def relax_path(wf: Any, u_s: np.ndarray, increments: int, settle: int) -> dict[str, Any]:
    """The DEM restored to its snapshot, the tie targets moved to x0 + u_s in ``increments`` steps, relaxed."""
    dem = wf.apps["dem"]
    dem.setProperty(Property("state_action", "restore"), 0)
    t, chunk = 0.0, wf.relax_chunk * wf.dt_dem
    for m in range(1, increments + settle + 1):
        t += chunk
        if m <= increments:
            target = wf.x0[wf.slaves] + (m / increments) * u_s
            dem.setField(Field("tie_target_position", target, Location.PARTICLE, indices=wf.slaves))
        dem.solveStep(TimeStep(m, t, chunk))
    b = dem._app.slot(0).backend if hasattr(dem, "_app") else None
    out = {"tie_force": np.asarray(dem.getField("tie_force", t).values),
           "displacement": np.asarray(dem.getField("particle_position", t).values) - wf.x0,
           "unbalanced": float(dem.getProperty("unbalanced_force", t).value)}
    if b is not None:       # the bonds' stored shear force against -kT x the total tangential displacement
        i, j = b.bij[:, 0], b.bij[:, 1]
        d = b.pos[j] - b.pos[i]
        n = d / np.linalg.norm(d, axis=1)[:, None]
        ref = b.scene.spheres.center
        us = d - (ref[b.perm[j]] - ref[b.perm[i]])
        ut = us - (us * n).sum(1)[:, None] * n
        out["shear_off_total"] = float(np.abs(b.bf[:, 0:3] + b.bf[:, 7:8] * ut).max())
        out["shear_max"] = float(np.abs(b.bf[:, 0:3]).max())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k1", type=int, default=1)
    ap.add_argument("--k2", type=int, default=5)
    ap.add_argument("--settle", type=int, default=10, help="solveSteps at the final targets after the path")
    ap.add_argument("--block-spins", action="store_true", help="block every particle's rotation (not only the zone's)")
    a = ap.parse_args(argv)
    if a.block_spins:
        from workflows.volume import MasterSlaveCoupling

        def all_blocked(self, scene):
            return dict(scene, spheres=dict(scene["spheres"], blocked=["XYZ"] * len(self.x0)))
        MasterSlaveCoupling._slaved_scene = all_blocked
    with AppSet("inprocess") as apps:
        wf = tpb.build(apps, steps=1, method="arlequin", tie="penalty", progress=False)
        ref = apps.get("fem", name="tpb-fem-alone")
        ref.initialize(problem=wf.problem)
        ref.solveStep(TimeStep(1, 1.0, 1.0, 1.0))
        u_s = wf.P @ np.asarray(ref.getField("displacement", 1.0).values)[wf.nodes]
        wf.apps["dem"].setProperty(Property("state_action", "snapshot"), 0)
        runs = [(k, relax_path(wf, u_s, k, a.settle)) for k in (a.k1, a.k1, a.k2)]
    for k, r in runs:
        extra = (f", bond shear force off -kT u_t by {r['shear_off_total']:.4g} N (largest {r['shear_max']:.4g} N)"
                 if "shear_off_total" in r else "")
        print(f"{k:3d} increments: unbalanced {r['unbalanced']:.2e}{extra}")
    for name, (_, x), (_, y) in (("same path twice", runs[0], runs[1]), (f"{a.k1} vs {a.k2} increments", runs[0], runs[2])):
        df = np.abs(x["tie_force"] - y["tie_force"]).max() / np.abs(x["tie_force"]).max()
        du = np.abs(x["displacement"] - y["displacement"]).max() / np.abs(x["displacement"]).max()
        print(f"{name}: tie forces differ by {df:.3e} of the largest, particle displacements by {du:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
