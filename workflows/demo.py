"""Demo: DEM spheres settle on an elastic FEM block (the simplest surface coupling), as two processes.

The top face of the FEM block is the floor of the DEM box: its boundary triangles become DEM facets.
Every coupling step (a staggered scheme):

1. DEM: facet nodes moved to the FEM top surface (x0 + u), ``substeps`` DEM steps, facet node forces out;
2. FEM: those forces as external nodal forces on the top nodes, a quasi-static solve (the block's
   stiffness is factorised once; each step is one back-substitution), top displacements out.

Each app is asked in ONE round trip per step (``batch``). What is known and checked at the end: once
the spheres are at rest, the force the DEM puts on the FEM surface equals their weight, and the FEM
reaction at the clamped base balances it (Newton's third law across the interface, and equilibrium).

    mupif-lite run demo [--spheres 400] [--steps 1200] [--substeps 10] [--inprocess] [--out DIR]
                        [--dem-backend builtin|yade]
    mupif-lite run demo --sweep [5 10 20 40]      # wall time vs error over the coupling interval
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from mupif_lite import Field, TimeStep
from mupif_lite.errors import InvalidInput
from mupif_lite.meshgen import box_mesh
from mupif_lite.workflow import AppSet
from workflows.base import Workflow

BLOCK = (0.2, 0.2, 0.04)          # m
YOUNG_BLOCK, POISSON_BLOCK = 2e7, 0.3
SPHERE_DENSITY, SPHERE_YOUNG = 2600.0, 1e6
G = 9.81
WEIGHT_TOL = 0.02  # at rest the side walls hold ~1 % of the weight by friction (measured 0.9 %)
REST_WINDOW = 0.1  # the at-rest check averages the surface force over this last fraction of the coupling steps


def sphere_cloud(n: int, r_min: float, r_max: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping spheres on a jittered lattice above the block (centres at least 2 r_max apart)."""
    rng = np.random.default_rng(seed)
    pitch = 2.2 * r_max
    nx = int((BLOCK[0] - 2 * r_max) // pitch) + 1
    layers = -(-n // (nx * nx))
    ijk = np.stack(np.meshgrid(np.arange(nx), np.arange(nx), np.arange(layers), indexing="ij"), -1).reshape(-1, 3)[:n]
    centres = r_max * 1.05 + ijk * pitch + rng.uniform(-0.05, 0.05, (n, 3)) * r_max
    centres[:, 2] += BLOCK[2] + 0.2 * r_max
    return centres, rng.uniform(r_min, r_max, n)


def top_surface(surface: Field, z_top: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The triangles of the FEM boundary that lie on the top face: (node coords, triangles, FEM node ids)."""
    pts, tris = surface.mesh.points, surface.mesh.cells[0][1]
    on_top = np.all(np.abs(pts[tris, 2] - z_top) < 1e-9, axis=1)
    used, local = np.unique(tris[on_top], return_inverse=True)
    return pts[used], local.reshape(-1, 3), surface.indices[used]


class DemoCoupling(Workflow):
    """The demo's staggered step on the Workflow base (its loop, timers, checkpoints): DEM with the facets
    at the last FEM displacement, then the FEM with the DEM's facet node forces; one batch per app.

    >>> from mupif_lite.workflow import AppSet
    >>> with AppSet("inprocess") as apps:
    ...     wf = DemoCoupling(apps.get("fem"), apps.get("dem"), n_spheres=20, substeps=10, report_every=5,
    ...                       progress=False)
    ...     wf.initialize(steps=10)
    ...     rows = wf.run()["rows"]
    >>> [r["step"] for r in rows], rows[-1]["reaction_ratio"] == rows[-1]["reaction_ratio"]
    ([5, 10], True)
    """

    app_name = "demo"
    state_attrs = ("u_top", "f_top", "tail_force")
    optional_state_attrs = ("tail_force",)

    def __init__(self, fem: Any, dem: Any, n_spheres: int, substeps: int, report_every: int,
                 dem_backend: str = "builtin", out_dir: str | None = None, progress: bool | None = None):
        super().__init__({"fem": fem, "dem": dem}, out_dir=out_dir, progress=progress)
        self.n_spheres, self.substeps, self.report_every, self.dem_backend = n_spheres, substeps, report_every, dem_backend

    def _setup(self, duration: float | None = None) -> None:
        fem, dem = self.apps["fem"], self.apps["dem"]
        out_dir = None if self.out_dir is None else str(self.out_dir)
        self.mesh = box_mesh("hex8", BLOCK, (8, 8, 2))
        problem = {
            "mesh": {"points": self.mesh.points, "cells": [[n, c] for n, c in self.mesh.cells]},
            "materials": {"block": {"young": YOUNG_BLOCK, "poisson": POISSON_BLOCK, "density": 1000.0}},
            "material": "block",
            "sets": {"base": {"box": [[-1, -1, -1e-9], [1, 1, 1e-9]]},
                     "top": {"box": [[-1, -1, BLOCK[2] - 1e-9], [1, 1, BLOCK[2] + 1e-9]]}},
            "bcs": [{"set": "base", "dofs": ["x", "y", "z"], "values": [0, 0, 0]}],
            "analysis": {"type": "linear_static", "nsteps": self.steps},
        }
        centres, radii = sphere_cloud(self.n_spheres, 0.004, 0.006)
        self.weight = float(np.sum(SPHERE_DENSITY * 4 / 3 * np.pi * radii ** 3) * G)
        fem.initialize(problem=problem, out_dir=out_dir, output_every=self.report_every)
        nodes, self.tris, self.fem_ids = top_surface(fem.getField("position", 0.0, objectID="surface"), BLOCK[2])
        scene = {
            "materials": [{"type": "FrictMat", "young": SPHERE_YOUNG, "poisson": 0.3,
                           "friction_angle": float(np.radians(30)), "density": SPHERE_DENSITY}],
            "spheres": {"center": centres, "radius": radii},
            "facets": {"nodes": nodes, "triangles": self.tris},
            "walls": [{"axis": a, "position": p} for a in (0, 1) for p in (0.0, BLOCK[a])],
            "engines": {"gravity": (0.0, 0.0, -G), "damping": 0.4},
        }
        dem.initialize(scene=scene, out_dir=out_dir, output_every=self.report_every)
        self.dt_dem = float(dem.getProperty("time_step", 0.0).value)
        self.engine = dem.getMetadata().extra["backends"]["0"]          # what the DEM app really runs
        self.dt = self.substeps * self.dt_dem
        if duration is not None:
            self.steps = max(1, int(round(duration / self.dt)))
            self.report_every = min(self.report_every, self.steps)
        self.x0 = nodes.copy()
        self.u_top = np.zeros_like(nodes)
        self.f_top = np.zeros_like(nodes)
        self.tail_force = np.zeros(2)   # sum and count of the surface force over the last REST_WINDOW of the steps

    def time_step(self, n: int) -> TimeStep:
        return TimeStep(n, n * self.dt, self.dt, self.steps * self.dt)

    def coupling_step(self, k: int) -> dict[str, Any]:
        ts = self.time_step(k)
        fem, dem = self.apps["fem"], self.apps["dem"]
        _, _, f_nodes = self.exchange("dem", [("setField", Field("facet_node_position", self.x0 + self.u_top, time=ts.time)),
                                              ("solveStep", ts), ("getField", "facet_node_force", ts.time)])
        self.f_top = np.asarray(f_nodes.values)
        force = Field("external_force", self.f_top, indices=self.fem_ids, meta={"mode": "replace"}, time=ts.time)
        _, _, u = self.exchange("fem", [("setField", force), ("solveStep", ts), ("getField", "displacement", ts.time, "top")])
        self.u_top = _rows_for(u, self.fem_ids)
        if k > self.steps * (1 - REST_WINDOW):
            self.tail_force += (-self.f_top[:, 2].sum(), 1.0)
        if not (k % self.report_every == 0 or k == self.steps):
            return {}
        fem.finishStep(ts)
        dem.finishStep(ts)
        ke = float(dem.getProperty("kinetic_energy", ts.time).value)
        reaction = fem.getField("reaction_force", ts.time).values
        return {"step": k, "time": ts.time, "kinetic_energy": ke,
                "surface_force_ratio": float(-self.f_top[:, 2].sum() / self.weight),
                "reaction_ratio": float(reaction[:, 2].sum() / self.weight),
                "max_deflection": float(np.abs(self.u_top[:, 2]).max()),
                # the time average over the last steps: a rattler's impact in the very last step is not the weight
                "surface_force_ratio_tail": float(self.tail_force[0] / max(self.tail_force[1], 1.0) / self.weight)}


def run(n_spheres: int = 400, steps: int = 1200, substeps: int = 10, mode: str = "process",
        out_dir: str | None = None, report_every: int = 50, duration: float | None = None,
        dem_backend: str = "builtin") -> dict[str, float]:
    """``duration`` (s), when given, sets the number of coupling steps from the DEM time step. Every
    ``report_every`` coupling steps a row is printed and, with ``out_dir``, both apps write a VTU (the
    same output_every: time-aligned fem.pvd and dem_0.pvd). ``dem_backend`` "yade" needs mode "process"
    (YADE runs in its own python)."""
    if dem_backend == "yade" and mode != "process":
        raise InvalidInput("demo: dem_backend 'yade' runs the DEM app as a process (YADE has its own python); "
                           "use mode 'process' (drop --inprocess)")
    with AppSet(mode, run_dir=out_dir) as apps:
        wf = DemoCoupling(apps.get("fem", name="demo-fem"), apps.get("dem", name="demo-dem", args=["--backend", dem_backend]),
                          n_spheres, substeps, report_every, dem_backend, out_dir=out_dir, progress=False)
        wf.initialize(steps=steps, duration=duration)
        print(f"demo: {n_spheres} spheres (weight {wf.weight:.4f} N) on an FEM block of {len(wf.mesh.points)} nodes; "
              f"{len(wf.tris)} facets; DEM ({wf.engine}) dt {wf.dt_dem:.3g} s, coupling dt {wf.dt:.3g} s, {wf.steps} steps "
              f"({'processes over Zenoh' if mode == 'process' else 'in-process'})")
        print(f"{'step':>5} {'time s':>8} {'DEM KE J':>10} {'F_surface/W':>11} {'R_base/W':>9} {'max |u_z| m':>12}")

        def show(row: dict[str, Any]) -> None:
            if row:
                print(f"{row['step']:5d} {row['time']:8.4f} {row['kinetic_energy']:10.3e} {row['surface_force_ratio']:11.5f} "
                      f"{row['reaction_ratio']:9.5f} {row['max_deflection']:12.4e}", flush=True)
        summary = wf.run(on_row=show)
        row = dict(summary["rows"][-1], wall_s=summary["metrics"]["wall_s"])
    balance = abs(row["surface_force_ratio_tail"] - 1.0)
    equilibrium = abs(row["reaction_ratio"] - row["surface_force_ratio"])
    print(f"demo: {row['wall_s']:.2f} s; over the last {REST_WINDOW:.0%} of the steps the surface carries "
          f"{row['surface_force_ratio_tail']:.4f} W on average (|1 - F/W| = {balance:.2e}, the part of the weight still "
          f"in motion or on the side walls; {row['surface_force_ratio']:.4f} W in the last step) and the base reaction "
          f"balances the last step's to {equilibrium:.1e} W")
    return row


def _rows_for(u: Field, fem_ids: np.ndarray) -> np.ndarray:
    """Displacements of ``fem_ids`` from a nodal field of a node subset (its ``indices``)."""
    where = {int(n): i for i, n in enumerate(u.indices)} if u.indices is not None else None
    rows = [where[int(n)] for n in fem_ids] if where is not None else fem_ids
    return np.asarray(u.values)[rows]


def sweep(n_spheres: int, duration: float, substeps_list: list[int], mode: str = "inprocess",
          dem_backend: str = "builtin") -> list[dict]:
    """Speed against error over the coupling interval (the knob): the same physical time with fewer or
    more DEM steps between exchanges. Errors: the interface equilibrium |1 - F/W| at the end, and the
    final mean top deflection against the run with the shortest interval (the reference)."""
    rows = []
    for sub in sorted(substeps_list):
        row = run(n_spheres, 1, sub, mode, report_every=10 ** 9, duration=duration, dem_backend=dem_backend)
        row["substeps"] = sub
        rows.append(row)
    ref = rows[0]["max_deflection"]
    print(f"\n{'substeps':>8} {'coupling steps':>14} {'wall s':>8} {'|1-F/W|':>9} {'deflection err':>14}")
    for r in rows:
        r["deflection_error"] = abs(r["max_deflection"] - ref) / ref
        print(f"{r['substeps']:8d} {r['step']:14d} {r['wall_s']:8.2f} {abs(1 - r['surface_force_ratio']):9.2e} "
              f"{r['deflection_error']:14.2e}")
    print(f"(reference: substeps {rows[0]['substeps']}; a larger interval is faster, the error shows what it costs)")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite run demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spheres", type=int, default=400)
    p.add_argument("--steps", type=int, default=1200, help="coupling steps")
    p.add_argument("--substeps", type=int, default=10, help="DEM steps per coupling step")
    p.add_argument("--inprocess", action="store_true", help="apps in this process instead of separate processes")
    p.add_argument("--out", help="folder for logs and VTU/PVD output (both apps every --report-every steps)")
    p.add_argument("--report-every", type=int, default=50, help="coupling steps between printed rows and VTU files")
    p.add_argument("--dem-backend", choices=("builtin", "yade"), default="builtin",
                   help="DEM engine: the builtin numba engine or YADE (as a process under the YADE python)")
    p.add_argument("--duration", type=float, default=0.5, help="simulated time of each --sweep run, s")
    p.add_argument("--sweep", nargs="*", type=int, metavar="SUBSTEPS",
                   help="time vs error over the coupling interval (default 5 10 20 40), same physical time")
    a = p.parse_args(argv)
    if a.sweep is not None:
        sweep(a.spheres, a.duration, a.sweep or [5, 10, 20, 40], "inprocess" if a.inprocess else "process",
              a.dem_backend)
        return 0
    row = run(a.spheres, a.steps, a.substeps, "inprocess" if a.inprocess else "process", a.out, a.report_every,
              dem_backend=a.dem_backend)
    ok = abs(row["surface_force_ratio_tail"] - 1.0) < WEIGHT_TOL and abs(row["reaction_ratio"] - row["surface_force_ratio"]) < 1e-9
    print(f"demo: {'PASS' if ok else 'FAIL'}: surface force (mean of the last {REST_WINDOW:.0%} of the steps) within "
          f"{WEIGHT_TOL:.0%} of the weight, reaction equal to the surface force")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
