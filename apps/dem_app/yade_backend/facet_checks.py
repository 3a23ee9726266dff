"""Moving facets through the DEM app's API (what a coupling does), the same on any backend, with the answer.

A facet pair driven from outside pushes a free sphere (no gravity, no damping) at a known velocity
(vx, 0, vz): the facet is kinematic (infinite mass), so in the facet's frame the sphere bounces off a
linear spring kN (the normal force does not depend on the tangential motion):

    Fn(t) = kN vz / w sin(w (t - t0))   for t0 < t < t0 + pi / w,   w = sqrt(kN / m),   t0 = gap / vz,

and the sphere leaves with 2 vz. The facet also slides at vx under it, faster than friction can bring the
contact point to rest (vx > 7 mu vz: a sphere's contact point gains 7/2 F/m), so the contact slips all the
time, the shear force is mu Fn and the sphere leaves with vx' = 2 mu vz (Coulomb, exact). Shear enters
only through the facet's velocity in the contact kinematics: what this checks on YADE's rigid facets.
The facet is moved either by its node velocities (set once) or by node
positions sent before every step, as a coupling sends an FE surface; ``getField("facet_node_position")``
must follow x0 + v t, ``getField("facet_node_force")`` gives the history, ``finishStep`` writes VTU.

    <yade venv python> -m apps.dem_app.yade_backend.facet_checks pushed --drive position --out DIR

prints one JSON line (what the tests run under YADE; the builtin engine runs :func:`run_pushed_facet`
in the test's own process).
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from mupif_lite.field import Field, Location
from mupif_lite.timestep import TimeStep

from ..scene import Engines, Facets, Material, Scene, Spheres
from .checks import sphere_mass

DRIVES = ("velocity", "position")


def pushed_facet_scene(r: float = 0.01, young: float = 1e6, gap: float = 2e-6, dt: float = 1e-5) -> Scene:
    """A square of two facets at z = 0 under a sphere a ``gap`` above it, away from the diagonal edge."""
    half = 0.1
    nodes = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    return Scene(materials=[Material(young=young, poisson=0.3, density=2600.0)],
                 spheres=Spheres(np.array([[0.03, -0.04, r + gap]]), np.array([r])),
                 facets=Facets(nodes, np.array([[0, 1, 2], [0, 2, 3]])),
                 engines=Engines(gravity=(0, 0, 0), damping=0.0, dt=dt))


def pushed_facet_analytic(t: np.ndarray, scene: Scene, v: tuple[float, float, float]) -> dict:
    """The normal force on the sphere at times t, the contact's start and duration, the exit velocity."""
    r, mat = float(scene.spheres.radius[0]), scene.materials[0]
    kn = 2 * mat.young * 2 * r * mat.young * r / (mat.young * 2 * r + mat.young * r)   # facet radius = 2 r
    m = sphere_mass(r, mat.density)
    w = math.sqrt(kn / m)
    vx, vz = float(v[0]), float(v[2])
    mu = math.tan(mat.friction_angle)
    if vx <= 7 * mu * vz:
        raise ValueError(f"pushed_facet_analytic: vx={vx} must exceed 7 mu vz = {7 * mu * vz:.4g} (slip throughout)")
    t0 = (float(scene.spheres.center[0, 2]) - r) / vz
    phase = w * (np.asarray(t, float) - t0)
    force = np.where((phase > 0) & (phase < math.pi), kn * vz / w * np.sin(phase), 0.0)
    return {"force": force, "t0": t0, "duration": math.pi / w, "peak": kn * vz / w, "exit_velocity": 2 * vz,
            "exit_velocity_x": 2 * mu * vz, "mu": mu}


def run_pushed_facet(app, drive: str = "velocity", v: tuple[float, float, float] = (0.5, 0.0, 0.05),
                     out_dir: str | None = None, output_every: int = 50) -> dict:
    """Drive the scene of :func:`pushed_facet_scene` through ``app`` (a DemApp or a proxy of one) and return
    the force history (t = the time of the configuration each force was computed from: the step's start),
    the largest deviation of the reported node positions from x0 + v t, and the sphere's final velocity."""
    if drive not in DRIVES:
        raise ValueError(f"run_pushed_facet: drive must be one of {DRIVES}, got {drive!r}")
    scene = pushed_facet_scene()
    app.initialize(scene=scene.to_dict(), out_dir=out_dir, output_every=output_every)
    dt = float(app.getProperty("time_step", 0.0).value)
    expect = pushed_facet_analytic(np.zeros(1), scene, v)
    steps = int(math.ceil((expect["t0"] + expect["duration"]) / dt)) + 40
    x0 = np.asarray(scene.facets.nodes, float)
    lift = np.array(v, float)
    if drive == "velocity":
        app.setField(Field("facet_node_velocity", np.tile(lift, (len(x0), 1)), Location.NODE))
    times, force, shear, node_error, vertex_error = [], [], [], 0.0, None
    for k in range(1, steps + 1):
        ts = TimeStep(k, k * dt, dt, steps * dt)
        if drive == "position":
            app.setField(Field("facet_node_position", x0 + lift * ts.time, Location.NODE, time=ts.time))
        app.solveStep(ts)
        times.append((k - 1) * dt)
        on_facet = app.getField("facet_node_force", ts.time).values.sum(axis=0)
        force.append(-float(on_facet[2]))            # on the sphere
        shear.append(-float(on_facet[0]))
        nodes = app.getField("facet_node_position", ts.time).values
        node_error = max(node_error, float(np.abs(nodes - (x0 + lift * ts.time)).max()))
        in_yade = getattr(getattr(app, "slots", {}).get(0), "backend", None)
        if hasattr(in_yade, "facet_vertices_in_yade"):     # YADE's rigid facet bodies against the node array
            tris = np.asarray(scene.facets.triangles)
            vertex_error = max(vertex_error or 0.0, float(np.abs(in_yade.facet_vertices_in_yade() - nodes[tris]).max()))
        app.finishStep(ts)
    meta = app.getMetadata()
    exit_v = app.getField("particle_velocity", steps * dt).values[0]
    return {"drive": drive, "v": list(v), "dt": dt, "t": times, "force": force, "shear": shear,
            "node_error": node_error, "exit_velocity": float(exit_v[2]), "exit_velocity_x": float(exit_v[0]),
            "backend": meta.extra["backends"]["0"], "yade_vertex_error": vertex_error}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.dem_app.yade_backend.facet_checks")
    p.add_argument("case", choices=["pushed"])
    p.add_argument("--drive", choices=DRIVES, default="velocity")
    p.add_argument("--out")
    p.add_argument("--backend", choices=("builtin", "yade"), default="yade")
    a = p.parse_args(argv)
    from ..app import DemApp
    res = run_pushed_facet(DemApp(default_backend=a.backend), a.drive, out_dir=a.out)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
