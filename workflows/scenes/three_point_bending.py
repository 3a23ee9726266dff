"""`mupif-lite run three-point-bending`: the seed's §4.2 (codes 2 and 6) — a simply supported concrete beam,
FEM everywhere, DEM in the region of largest tensile stress at midspan, coupled by volume (master/slave).

    mupif-lite run three-point-bending [--method master-slave|arlequin] [--quick] [--dem-backend builtin|yade]
                                       [--inprocess] [--out DIR] [--json FILE] [--radius R] [--layer T] [--zone W]

Beam 6 x 0.3 x 0.4 m, E = 40 GPa, nu = 0.2, hex8 50 x 6 x 6 (1800 elements; the seed's deck has 1764 of a
mesh it does not list). Supports: the bottom edges at x = 0 (pinned: x, y, z) and x = 6 (roller: z). The
midspan section (x = 3) above the DEM box is pushed down to 1e-2 m over 50 steps (code 2's load function;
the part of the section inside the DEM box has no FEM elements to hold). DEM: code 6's box mirrored to
the bottom, where the fibres are in tension: (2.8, 0, 0)-(3.2, 0.3, 0.28), a bonded simple cubic lattice
of spheres r = 0.02. Calibration: kN = E d (E_lattice = kN / d) and kT = kN / (1 + nu) (G_lattice = kT /
(2 d) = the beam's G); the lattice's Poisson ratio is 0 whatever kT. Both are measured in the same run on a
periodic cell of the lattice through the DEM app (rve_tangent): the summary's packing_E, packing_nu,
packing_G.

The same mesh without DEM (every element, linear static, another FEM app) is solved at every step in the
same run: force_error_vs_fem. Beam theory (Timoshenko, kappa = 5/6): F = delta / (L^3/(48 E I) + L/(4 kappa
G A)): force_error_vs_theory. Output (``--out``): summary.json, figure.png (force against deflection,
sigma_xx of the FEM in the y = 0.15 plane with the DEM's per-particle sigma_xx on it, as the seed's Fig. 9c),
app logs.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite import Field, TimeStep
from mupif_lite.errors import InvalidInput
from mupif_lite.field import Location
from mupif_lite.meshgen import box_mesh
from mupif_lite.workflow import AppSet

from ..base import _plain
from ..arlequin import ArlequinCoupling
from ..arlequin_penalty import DEFAULT_PENALTY, ArlequinPenaltyCoupling
from ..volume import Box, MasterSlaveCoupling, lattice_scene

LENGTH, WIDTH, DEPTH = 6.0, 0.3, 0.4
YOUNG, POISSON = 40e9, 0.2
DIVISIONS = (50, 6, 6)
DEFLECTION, STEPS, QUICK_STEPS = 1e-2, 50, 5
RADIUS = 0.02
DEM_BOX = Box((2.8, 0.0, 0.0), (3.2, 0.3, 0.28))
KAPPA = 5.0 / 6.0
METHODS = ("master-slave", "arlequin")
TIES = ("strong", "penalty")
ZONE = 0.1     # Arlequin bridging zone, m (alpha at element centroids: the top element layer of the box, alpha_DEM 0.47)
ARLEQUIN_OMEGA = 0.05   # the zone elements enter the FEM matrix with alpha_FEM E only: 0.15 and Aitken oscillate and grow
# coupling iterations until the slave displacements change by < 1e-5 of the largest and the slave loads by
# < 1e-2; each DEM relaxation to an unbalanced force ratio < 1e-6 (the midspan force then moves by < 1e-4
# between iterations: see the rows' change_f)
TOLERANCES = {"rtol": 1e-5, "ftol": 1e-2, "relax_tol": 1e-6}


def timoshenko_force(delta: float) -> float:
    """Midspan force of a simply supported rectangular beam for a midspan deflection delta."""
    inertia = WIDTH * DEPTH ** 3 / 12
    shear_modulus = YOUNG / (2 * (1 + POISSON))
    area = WIDTH * DEPTH
    return delta / (LENGTH ** 3 / (48 * YOUNG * inertia) + LENGTH / (4 * KAPPA * shear_modulus * area))


def beam_problem(steps: int, load_top: float) -> dict[str, Any]:
    """Code 2 on a structured mesh: supports, the midspan section above ``load_top`` pushed down."""
    mesh = box_mesh("hex8", (LENGTH, WIDTH, DEPTH), DIVISIONS)
    eps = 1e-9
    sets = {"left": {"box": [[-eps, -1, -eps], [eps, 1, eps]]},
            "right": {"box": [[LENGTH - eps, -1, -eps], [LENGTH + eps, 1, eps]]},
            "midspan": {"box": [[LENGTH / 2 - eps, -1, load_top - eps], [LENGTH / 2 + eps, 1, DEPTH + eps]]}}
    return {"mesh": {"points": mesh.points, "cells": [[t, c] for t, c in mesh.cells]},
            "materials": {"concrete": {"young": YOUNG, "poisson": POISSON, "density": 2400.0}}, "sets": sets,
            "functions": {"ramp": {"type": "piecewise_linear", "t": [0, steps], "f": [0, 1]}},
            "bcs": [{"set": "left", "dofs": ["x", "y", "z"], "values": [0, 0, 0]},
                    {"set": "right", "dofs": ["z"], "values": [0]},
                    {"set": "midspan", "dofs": ["z"], "values": [-DEFLECTION], "function": "ramp"}],
            "analysis": {"type": "linear_static", "nsteps": steps}}


def midspan_nodes(problem: dict[str, Any]) -> np.ndarray:
    pts = np.asarray(problem["mesh"]["points"])
    (lo, hi) = (np.asarray(v) for v in problem["sets"]["midspan"]["box"])
    return np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))


class BeamRows:
    """The coupled beam's per-step midspan force (FEM reaction of the loaded section) and figure, mixed into
    either coupling (:class:`MasterSlaveBeam`, :class:`ArlequinBeam`; ``build`` makes them):

    >>> from workflows.scenes.three_point_bending import ArlequinBeam, DEFLECTION, MasterSlaveBeam, timoshenko_force
    >>> round(timoshenko_force(DEFLECTION)), MasterSlaveBeam.app_name, ArlequinBeam.__mro__[2].__name__
    (140425, 'three-point-bending', 'ArlequinCoupling')
    """

    app_name = "three-point-bending"

    def coupling_step(self, n: int) -> dict[str, Any]:
        row = super().coupling_step(n)
        row["deflection"] = DEFLECTION * n / self.steps
        row["midspan_force"] = -row["reaction"]["midspan"][2]
        return row

    def progress_text(self, row: dict[str, Any]) -> str:
        return f"F {row['midspan_force']:.4g} N, {row['iterations']} it"

    def plot(self, plt) -> Any:
        rows = self.rows
        fig, ax = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [1, 2.2]})
        d = np.array([0.0] + [r["deflection"] for r in rows])
        ax[0].plot(d * 1e3, [0.0] + [r["midspan_force"] / 1e3 for r in rows], "o-", ms=3, label=f"FEM + DEM ({self.method})")
        if getattr(self, "reference_force", None) is not None:
            ref = np.concatenate([[0.0], self.reference_force[:len(rows)]])
            ax[0].plot(d * 1e3, ref / 1e3, "--", label="FEM alone (same mesh)")
        ax[0].plot(d * 1e3, [timoshenko_force(x) / 1e3 for x in d], ":", label="Timoshenko beam")
        ax[0].set(xlabel="midspan deflection [mm]", ylabel="midspan force [kN]", title="force against deflection")
        ax[0].legend()
        if getattr(self, "fem_sxx", None) is not None:
            cx, cz, s = self.fem_sxx
            sc = ax[1].scatter(cx, cz, c=s / 1e6, marker="s", s=40, cmap="coolwarm")
            xp, sp = self.particle_sxx
            ax[1].scatter(xp[:, 0], xp[:, 2], c=sp / 1e6, s=14, cmap="coolwarm", norm=sc.norm, edgecolors="k",
                          linewidths=0.3)
            fig.colorbar(sc, ax=ax[1], label="sigma_xx [MPa]")
            ax[1].set(xlim=(1.8, 4.2), aspect="equal", xlabel="x [m]", ylabel="z [m]",
                      title="sigma_xx at full deflection: FEM elements (squares), DEM particles (dots), mid-width")
        fig.tight_layout()
        return fig


class MasterSlaveBeam(BeamRows, MasterSlaveCoupling):
    """The beam with master/slave coupling (example: :class:`BeamRows`)."""


class ArlequinBeam(BeamRows, ArlequinCoupling):
    """The beam with Arlequin coupling (example: :class:`BeamRows`)."""


class ArlequinPenaltyBeam(BeamRows, ArlequinPenaltyCoupling):
    """The beam with Arlequin coupling tied by a penalty (example: :class:`BeamRows`)."""


def measure_packing(dem: Any, radius: float, young: float, shear_ratio: float, n: int = 5,
                    strain: float = 1e-6) -> dict[str, float]:
    """E, nu, G of the lattice, measured through the DEM app on a separate n^3 block of it (objectID
    "calibration"): uniaxial stretch (the two end planes in x slaved to u = (e x, 0, 0), the rest free) and
    simple shear (every boundary particle slaved to u = (g/2 y, g/2 x, 0)); the stress is the Love-Weber
    stress of the central particle (volume d^3), the lateral strain that of the free particles' displacements.
    ``dem`` is a DEM app of its own (its solveStep advances every scene it holds); each case replaces scene 0."""
    d = 2 * radius
    scene = lattice_scene((0, 0, 0), (n * d,) * 3, radius, young, shear_ratio, damping=0.7)
    x0 = np.asarray(scene["spheres"]["center"])
    centre = int(np.argmin(np.linalg.norm(x0 - n * d / 2, axis=1)))
    out = {}
    for case in ("stretch", "shear"):
        oid = 0
        dem.initialize(scene=scene, objectID=oid)
        dt = float(dem.getProperty("time_step", 0.0, objectID=oid).value)
        if case == "stretch":
            ids = np.flatnonzero((x0[:, 0] < d) | (x0[:, 0] > (n - 1) * d))
            u = np.zeros((len(ids), 3))
            u[:, 0] = strain * x0[ids, 0]
        else:
            ids = np.flatnonzero(np.any((x0 < d) | (x0 > (n - 1) * d), axis=1))
            u = np.stack([strain / 2 * x0[ids, 1], strain / 2 * x0[ids, 0], np.zeros(len(ids))], axis=1)
        dem.setField(Field("prescribed_displacement", u, Location.PARTICLE, indices=ids), objectID=oid)
        t = 0.0
        for _ in range(200):
            t += 500 * dt
            dem.solveStep(TimeStep(1, t, 500 * dt))
            if float(dem.getProperty("unbalanced_force", t, objectID=oid).value) < 1e-9:
                break
        force = np.asarray(dem.getField("contact_force", t, objectID=oid).values)
        pair = np.asarray(dem.getField("contact_ids", t, objectID=oid).values).reshape(-1, 2)
        at = (pair[:, 0] == centre) | (pair[:, 1] == centre)
        branch = x0[pair[at, 1]] - x0[pair[at, 0]]
        sigma = -0.5 * np.einsum("ci,cj->ij", force[at], branch) / d ** 3
        if case == "stretch":
            pos = np.asarray(dem.getField("particle_position", t, objectID=oid).values)
            free = np.setdiff1d(np.arange(len(x0)), ids)
            uy = pos[free, 1] - x0[free, 1]
            lateral = np.polyfit(x0[free, 1], uy, 1)[0]
            out.update(packing_E=float(sigma[0, 0] / strain), packing_nu=float(-lateral / strain))
        else:
            out["packing_G"] = float(sigma[0, 1] / strain)
    return out


def build(apps: AppSet, quick: bool = False, method: str = "master-slave", radius: float = RADIUS,
          layer: float | None = None, zone: float = ZONE, steps: int | None = None, dem_backend: str = "builtin",
          out_dir: Any = None, tie: str = "strong", penalty: float | None = None,
          progress: bool | None = None) -> BeamRows:
    if method not in METHODS:
        raise InvalidInput(f"three-point-bending: method {method!r} is not one of {', '.join(METHODS)}")
    steps = steps or (QUICK_STEPS if quick else STEPS)
    problem = beam_problem(steps, load_top=DEM_BOX.hi[2])
    shear_ratio = 1.0 / (1.0 + POISSON)
    scene = lattice_scene(DEM_BOX.lo, DEM_BOX.hi, radius, YOUNG, shear_ratio,
                          offset=(radius, (WIDTH - 2 * radius * int(WIDTH / (2 * radius))) / 2 + radius, radius))
    fem = apps.get("fem", name="tpb-fem")
    dem = apps.get("dem", name="tpb-dem", args=["--backend", dem_backend])
    if tie not in TIES or (tie == "penalty" and method != "arlequin"):
        raise InvalidInput(f"three-point-bending: tie {tie!r} must be one of {', '.join(TIES)}; 'penalty' needs "
                           f"--method arlequin (master/slave is the strong tie by definition)")
    common = dict(out_dir=out_dir, progress=progress, **TOLERANCES)
    if method == "arlequin" and tie == "penalty":
        wf = ArlequinPenaltyBeam(fem, dem, region=DEM_BOX, zone=zone, omega0=ARLEQUIN_OMEGA,
                                 penalty=DEFAULT_PENALTY if penalty is None else penalty, **common)
    elif method == "arlequin":
        wf = ArlequinBeam(fem, dem, region=DEM_BOX, zone=zone, omega0=ARLEQUIN_OMEGA, **common)
    else:
        wf = MasterSlaveBeam(fem, dem, region=DEM_BOX, layer=layer, **common)
    wf.method = method
    wf.initialize(fem_problem=problem, dem_scene=scene, steps=steps)
    wf.packing = measure_packing(apps.get("dem", name="tpb-calibration", args=["--backend", dem_backend]), radius,
                                 YOUNG, shear_ratio)
    wf.problem = problem
    return wf


def reference(apps: AppSet, problem: dict[str, Any], steps: int) -> tuple[np.ndarray, float]:
    """Midspan force of the same mesh without DEM at every step (linear static), and its wall time."""
    t0 = time.perf_counter()
    ref = apps.get("fem", name="tpb-fem-alone")
    ref.initialize(problem=problem)
    loaded = midspan_nodes(problem)
    forces = []
    for n in range(1, steps + 1):
        out = ref.batch([("solveStep", TimeStep(n, float(n), 1.0, float(steps))), ("getField", "reaction_force", float(n))])
        forces.append(float(-np.asarray(out[-1].values)[loaded, 2].sum()))
    return np.array(forces), time.perf_counter() - t0


def run(quick: bool = False, mode: str = "process", out_dir: Any = None, **options: Any) -> dict[str, Any]:
    with AppSet(mode, run_dir=out_dir) as apps:
        wf = build(apps, quick=quick, out_dir=out_dir, **options)
        wf.reference_force, ref_s = reference(apps, wf.problem, wf.steps)
        print(f"three-point-bending: {len(wf.x0)} spheres r = {wf.rad.max():.3g} m ({len(wf.slaves)} slaves, layer "
              f"{wf.layer_used:.3g} m), {wf.mesh.n_cells} hex8 ({len(wf.core_cells)} removed in the DEM core), "
              f"{wf.steps} steps; packing E = {wf.packing['packing_E']:.4g} Pa, nu = {wf.packing['packing_nu']:.3g}; "
              f"{'processes' if mode == 'process' else 'in-process'}", flush=True)
        summary = wf.run()
        _final_stresses(wf)
        if out_dir is not None:
            wf.write_outputs()
    m = summary["metrics"]
    f, f_ref, f_th = wf.rows[-1]["midspan_force"], float(wf.reference_force[-1]), timoshenko_force(DEFLECTION)
    m.update(wf.packing, method=wf.method, midspan_force=f, midspan_force_fem_alone=f_ref, midspan_force_theory=f_th,
             force_error_vs_fem=abs(f / f_ref - 1), force_error_vs_theory=abs(f / f_th - 1),
             fem_alone_error_vs_theory=abs(f_ref / f_th - 1), force_balance_rel=m["force_balance_rel_max"],
             reference_fem_s=ref_s, spheres=len(wf.x0))
    return summary


def _final_stresses(wf: BeamRows) -> None:
    """sigma_xx at the end: FEM cell means of the middle element layer in y, DEM particles of the middle plane."""
    fem = wf.apps["fem"]
    t = float(wf.steps)
    stress = np.asarray(fem.getField("stress", t).values)
    conn = np.asarray(wf.mesh.cells[0][1])
    ng = len(stress) // len(conn)
    cell_sxx = np.empty(len(conn))
    cell_sxx[wf.cell_order] = stress[:, 0].reshape(len(conn), ng).mean(axis=1)   # FEM block order -> mine
    centroid = np.asarray(wf.mesh.points)[conn].mean(axis=1)
    keep = np.ones(len(conn), bool)
    keep[wf.core_cells] = False
    hy = WIDTH / DIVISIONS[1]
    mid = keep & (np.abs(centroid[:, 1] - WIDTH / 2 - hy / 2) < hy / 2)
    wf.fem_sxx = (centroid[mid, 0], centroid[mid, 2], cell_sxx[mid])
    d = 2 * wf.rad.max()
    sxx = wf.particle_stress(d ** 3)[:, 0]
    y_mid = wf.x0[np.argmin(np.abs(wf.x0[:, 1] - WIDTH / 2)), 1]
    plane = np.abs(wf.x0[:, 1] - y_mid) < 1e-9
    wf.particle_sxx = (wf.x0[plane], sxx[plane])
    free_bottom = wf.free[np.argmin(wf.x0[wf.free, 2])] if len(wf.free) else None
    if free_bottom is not None:
        wf.rows[-1]["dem_bottom_sxx"] = float(sxx[free_bottom])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite run three-point-bending", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", choices=("master-slave", "arlequin"), default="master-slave")
    p.add_argument("--quick", action="store_true", help=f"{QUICK_STEPS} load steps instead of {STEPS} (same mesh and packing)")
    p.add_argument("--steps", type=int, help="load steps")
    p.add_argument("--dem-backend", choices=("builtin", "yade"), default="builtin")
    p.add_argument("--inprocess", action="store_true", help="apps in this process instead of separate processes")
    p.add_argument("--radius", type=float, default=RADIUS, help="sphere radius, m")
    p.add_argument("--layer", type=float, help="master-slave: slave layer thickness, m (default 2.5 radii)")
    p.add_argument("--zone", type=float, default=ZONE, help=f"arlequin: bridging zone width, m (default {ZONE})")
    p.add_argument("--tie", choices=TIES, default="strong", help="arlequin: strong (zone particles slaves) or penalty")
    p.add_argument("--penalty", type=float, help=f"arlequin --tie penalty: kappa / kN (default {DEFAULT_PENALTY:g})")
    p.add_argument("--out", help="run folder (summary.json, figure.png, app logs)")
    p.add_argument("--json", help="write the summary {rows, metrics} here too")
    a = p.parse_args(argv)
    summary = run(quick=a.quick, mode="inprocess" if a.inprocess else "process", out_dir=a.out, method=a.method,
                  radius=a.radius, layer=a.layer, zone=a.zone, steps=a.steps, dem_backend=a.dem_backend,
                  tie=a.tie, penalty=a.penalty)
    m = summary["metrics"]
    print(f"{'step':>5} {'deflection mm':>13} {'force kN':>10} {'iterations':>10} {'unbalanced':>10} {'balance':>9}")
    for r in summary["rows"]:
        print(f"{r['step']:5d} {r['deflection'] * 1e3:13.3f} {r['midspan_force'] / 1e3:10.4g} {r['iterations']:10d} "
              f"{r['unbalanced_force']:10.2g} {r['force_balance_rel']:9.2g}")
    print(f"midspan force {m['midspan_force']:.6g} N; FEM alone {m['midspan_force_fem_alone']:.6g} N "
          f"(error {m['force_error_vs_fem']:.3%}); Timoshenko {m['midspan_force_theory']:.6g} N (error "
          f"{m['force_error_vs_theory']:.3%}; FEM alone {m['fem_alone_error_vs_theory']:.3%}); packing E "
          f"{m['packing_E']:.4g} Pa, nu {m['packing_nu']:.3g}, G {m['packing_G']:.4g} Pa; balance "
          f"{m['force_balance_rel']:.2g}; wall {m['wall_s']:.2f} s (fem {m['fem_s']:.2f}, dem {m['dem_s']:.2f}, "
          f"overhead {m['overhead_fraction']:.3f}); {m['iterations_mean']:.2f} iterations/step, "
          f"{m['round_trips']} round trips")
    if a.json:
        Path(a.json).write_text(json.dumps(_plain(summary), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
