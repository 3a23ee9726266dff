"""Cohesive-bond (CohFrictMat) verification scenes, run the same way on any Backend.

Two bonded spheres: sphere 0 fixed, sphere 1 a slave moved in ``n_inc`` increments, either straight away
from sphere 0 (tension) or along a circle around it at the initial distance (shear, the normal force
stays at its initial value). Every increment records the gap / arc length the forces were computed at
(the slave reaches its target at the end of the step, the forces are those of the step's start) and the
normal and shear force on sphere 1. Nothing here imports YADE or numba; under the YADE python::

    <yade venv python> -m apps.dem_app.bond_checks      # prints one JSON line {"tension": ..., "shear": ...}
"""
from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable

import numpy as np

from .backend import Backend
from .scene import Engines, Material, Scene, Spheres

MakeBackend = Callable[[Scene], Backend]
R, YOUNG, OVERLAP = 0.01, 1e7, 1e-4      # radius [m], E [Pa], initial overlap as a fraction of 2 r


def bonded_pair_scene(cohesion: float = 1e5, friction_deg: float = 30.0, verlet_skin: float = 0.5) -> Scene:
    mat = Material(type="CohFrictMat", young=YOUNG, poisson=0.3, friction_angle=math.radians(friction_deg),
                   normal_cohesion=cohesion, shear_cohesion=cohesion)
    x1 = 2 * R * (1 - OVERLAP)
    return Scene(materials=[mat], spheres=Spheres(np.array([[0.0, 0, 0], [x1, 0, 0]]), np.array([R, R]),
                                                  blocked=["xyzXYZ", "XYZ"]),
                 engines=Engines(dt=1e-6, verlet_skin=verlet_skin))


def run_bond_pull(make_backend: MakeBackend, mode: str = "tension", cohesion: float = 1e5, friction_deg: float = 30.0,
                  n_inc: int = 600, beyond: float = 1.2, verlet_skin: float = 0.5) -> dict:
    """Load the bond up to ``beyond`` times its elastic limit in ``n_inc`` increments (then as many
    increments again at the final position, to see what is left of the contact)."""
    if mode not in ("tension", "shear"):
        raise ValueError(f"mode: 'tension' or 'shear', got {mode!r}")
    scene = bonded_pair_scene(cohesion, friction_deg, verlet_skin)
    b = make_backend(scene)
    kn, ks = YOUNG * R, 0.3 * YOUNG * R
    strength = cohesion * R * R
    d0 = float(scene.spheres.center[1, 0])
    travel = beyond * strength / (kn if mode == "tension" else ks)
    x_ref = scene.spheres.center[1]
    rows = []
    for k in range(1, 2 * n_inc + 1):
        s = travel * min(k, n_inc) / n_inc
        x1 = b.positions()[1]
        nrm = x1 / np.linalg.norm(x1)
        at = float(np.linalg.norm(x1) - d0) if mode == "tension" else float(d0 * math.atan2(x1[1], x1[0]))
        target = (np.array([d0 + s, 0, 0]) if mode == "tension"
                  else d0 * np.array([math.cos(s / d0), math.sin(s / d0), 0.0]))
        b.prescribe_displacements(np.array([1]), (target - x_ref)[None, :])
        b.step(1)
        f = b.forces()[1]
        fn = float(f @ nrm)                                   # > 0 compression
        fs = float(np.linalg.norm(f - fn * nrm))
        rows.append((at, fn, fs, b.contact_counts()["sphere_sphere"]))
    at, fn, fs, cnt = (np.array(c) for c in zip(*rows))
    load = -fn if mode == "tension" else fs
    peak_k = int(np.argmax(load))
    pre = slice(0, max(2, peak_k - 1))
    slope = float(np.polyfit(at[pre], (-fn if mode == "tension" else fs)[pre], 1)[0])
    return {"mode": mode, "peak": float(load[peak_k]), "peak_normal_force": float(fn[peak_k]),
            "analytic_strength": strength, "resolution": beyond * strength / n_inc, "slope": slope,
            # shear: YADE's getIncidentVel scales the centres' velocity by (r1 + r2) / distance
            "analytic_slope": kn if mode == "tension" else ks / (1 - OVERLAP), "tan_phi": math.tan(math.radians(friction_deg)),
            "broken_at": int(np.argmax(cnt == 0)) if (cnt == 0).any() else -1, "peak_at": peak_k,
            "at": at.tolist(), "normal_force": fn.tolist(), "shear_force": fs.tolist(), "contacts": cnt.tolist(),
            "rebuilds": int(getattr(b, "counters", [0, -1])[1])}


def run_in_yade(timeout: float = 300.0) -> dict:
    """Both pulls with YadeBackend in the YADE venv python (see yade_backend.env); returns their results."""
    import os
    import subprocess
    from pathlib import Path
    from .yade_backend.env import ensure_yade_python
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    env.pop("PYTHONPATH", None)
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([ensure_yade_python(), "-m", "apps.dem_app.bond_checks"], capture_output=True, text=True,
                         env=env, cwd=root, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"bond_checks under YADE failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    from .yade_backend.backend import YadeBackend
    res = {mode: run_bond_pull(YadeBackend, mode) for mode in ("tension", "shear")}
    sys.stdout.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
