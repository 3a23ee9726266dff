"""Soil–tire contact (seed §4.1, codes 1 and 5) as a surface coupling: an elastic tet4 tire pushed into a
DEM soil and back.

    mupif-lite run soil-tire [--quick] [--scheme staggered|implicit] [--dem-backend builtin|yade]
                             [--inprocess] [--out DIR] [--json FILE] [--young E] [--substeps K]
                             [--relax-tol T] [--relax-max N] [--damping D] [--free-rotations] [--element-size H]

The tire (E = 100 GPa, nu = 0.4) has its hub moved along code 1's history, 0 -> 0.01 -> 0 in -y over the
coupling steps (one quasi-static FEM solve each, the stiffness factorised once: the hub DOFs stay the
fixed set, only their values change). Only the part of the tire surface that can reach the soil becomes
facets (``CONTACT_BOX``: below y = -0.27 over the soil's x range). The soil is quasi-static: each
coupling step runs ``substeps`` DEM steps that move the facets to the FEM's displacement, then the DEM
relaxes with the facets held until the soil's unbalanced-force ratio is <= ``RELAX_TOL`` (at most
RELAX_MAX extra steps; a step that hits the cap is counted in ``relax_capped_steps``). Rows carry the
ratio (``unbalanced_force``) and the extra steps (``relax_steps``) of every step. Local damping 0.8 and
blocked sphere rotations (SOIL_DAMPING, ROTATIONS_BLOCKED: why, with the measurements, below).
Outputs in the run folder: FEM and DEM VTU/PVD (tire stress incl. sigma_yy, particle displacements),
figure.png (hub force against hub displacement over loading and unloading, sigma_yy in the tire's mid
plane at peak load, the unbalanced force and iterations per step) and summary.json.
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.workflow import AppSet
from workflows.base import write_json
from workflows.surface import Box, SurfaceCoupling, interface_energy_rel

from . import soil_tire_setup as setup

CONTACT_BOX = Box((setup.SOIL_LO[0], -1.0, -1.0), (setup.SOIL_HI[0], setup.SOIL_HI[1] + 0.03, 1.0))
DEFAULT_SUBSTEPS = 20      # DEM steps per coupling step
QUICK_STEPS = 60           # coupling steps of --quick (the full run: code 1's 1000)
RELAX_TOL = 0.01           # unbalanced-force ratio the soil is relaxed to after every coupling step (0: off)
RELAX_MAX = 1000           # at most this many extra DEM steps per coupling step (a capped step is reported)
RTOL = 1e-3                # implicit tolerance on the interface residual, relative to the interface displacement


def fem_problem(mesh, hub: np.ndarray, young: float, steps: int) -> dict[str, Any]:
    """Code 1 as a problem dict: IsoLE tire, the hub prescribed along the history over FEM time 0..steps."""
    return {"mesh": {"points": mesh.points, "cells": [[n, c] for n, c in mesh.cells]},
            "materials": {"tire": {"young": young, "poisson": setup.TIRE_POISSON}},
            "sets": {"hub": {"nodes": hub}},
            "functions": {"push": {"type": "piecewise_linear", "t": [0.0, 0.5 * steps, float(steps)],
                                   "f": [0.0, setup.HUB_PEAK, 0.0]}},
            "bcs": [{"set": "hub", "dofs": ["x", "y", "z"],
                     "values": [float(v) for v in setup.HUB_DIRECTION], "function": "push"}],
            "analysis": {"type": "linear_static", "nsteps": steps}}


def soil_scene(radius: float, seed: int, damping: float | None = None,
               free_rotations: bool = False) -> tuple[dict[str, Any], np.ndarray]:
    """The soil: the cached packing, the 3 r band blocked, the other spheres' rotations blocked unless
    ``free_rotations`` (see ROTATIONS_BLOCKED)."""
    free_dofs = "" if free_rotations else "XYZ"
    centers, radii = setup.soil_packing(setup.SOIL_LO, setup.SOIL_HI, radius, seed)
    inside = centers[:, 1] + radii <= setup.SOIL_HI[1]     # the tire's rim starts at the box top, y = -0.3
    centers, radii = centers[inside], radii[inside]
    blocked = setup.blocked_particles(centers, setup.SOIL_LO, setup.SOIL_HI, setup.BLOCKED_WIDTH_FACTOR * radius)
    scene = {"materials": [dict(setup.SOIL_MATERIAL)],
             "spheres": {"center": centers, "radius": radii, "blocked": ["xyzXYZ" if b else free_dofs for b in blocked]},
             "engines": {"gravity": tuple(setup.GRAVITY), "damping": SOIL_DAMPING if damping is None else damping}}
    return scene, blocked


_RUN_IDS = itertools.count()
# Cundall (local, non-viscous) damping of the soil: 0.8, the usual value for quasi-static DEM relaxation
# (0.7-0.8; YADE's default NewtonIntegrator.damping is 0.2, its examples use 0.4 for dynamics)
SOIL_DAMPING = 0.8
# The free spheres' rotations are blocked: a stand-in for the rolling resistance of angular sand grains.
# Smooth spheres free to roll have none, and under the tire the surface grains roll away for as long as
# they are let relax: measured on --quick (damping 0.8), the peak hub force fell 23.7 -> 22.0 -> 19.3 ->
# 15.8 kN as the relaxation tolerance went 0.05 -> 0.02 -> 0.01 -> 0.005, with half of the steps at the
# relaxation cap, i.e. no quasi-static answer; with rotations blocked 40.46 / 40.27 / 40.28 kN at 0.05 /
# 0.01 / 0.002 and no step capped (`mupif-lite bench scene soil-tire`).
ROTATIONS_BLOCKED = True


class SoilTire(SurfaceCoupling):
    """The soil–tire coupling: SurfaceCoupling plus the hub force and the peak-load stress probes."""

    app_name = "soil-tire"
    state_attrs = ("peak_stress",)
    optional_state_attrs = ("peak_stress",)     # set at the peak (mid-run): none in an earlier checkpoint

    def fem_probes(self, n: int) -> list[tuple]:
        """The hub reaction (4374 rows on the default mesh) only where it is checked: at output steps, the
        peak and whenever ``probe_every`` asks (the per-step hub force is the interface force, equal to it
        in a static FEM); the tire stress at the peak."""
        t = self.fem_time_step(n).time
        probes = []
        if n == self.steps // 2 or self._output_step(n) or (self.probe_every and n % self.probe_every == 0):
            probes.append(("getField", "reaction_force", t, "hub"))
        if n == self.steps // 2:
            probes.append(("getField", "nodal_stress", t))
        return probes

    probe_every = 0

    def record_probes(self, row: dict[str, Any], results: list[Any]) -> None:
        row["hub_displacement"] = float(np.interp(self.fem_time_step(row["step"]).time,
                                                  [0, 0.5 * self.fem_steps, self.fem_steps], [0, setup.HUB_PEAK, 0]))
        if results:
            reaction = np.asarray(results[0].values).sum(axis=0)
            row["hub_reaction_x"], row["hub_reaction_y"], row["hub_reaction_z"] = (float(v) for v in reaction)
        if len(results) > 1:
            self.peak_stress = np.asarray(results[1].values)

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        if self.rows:
            out["hub_force_peak"] = max(r["force_y"] for r in self.rows)
            checked = [r for r in self.rows if "hub_reaction_y" in r]
            scale = max(abs(out["hub_force_peak"]), 1e-300)
            out["hub_reaction_vs_interface_rel"] = max(
                (abs(r["hub_reaction_y"] + r["force_y"]) / scale for r in checked), default=0.0)
            # the figure: over the loading (0 -> peak); over the whole cycle the net work is the
            # small hysteresis loop, against which the staggered scheme's one-step lag is not small
            peak = self.rows[min(len(self.rows), self.steps // 2) - 1]
            out["interface_energy_rel_cycle"] = out["interface_energy_rel"]
            out["interface_energy_rel"] = interface_energy_rel(peak["work_dem"], peak["work_fem"])
            out["work_loading_dem"], out["work_loading_fem"] = peak["work_dem"], peak["work_fem"]
        return out

    def plot(self, plt):
        rows = self.rows
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
        d = [1e3 * r["hub_displacement"] for r in rows]
        ax[0].plot(d, [r["force_y"] for r in rows], ".-", ms=2)
        ax[0].set(xlabel="hub displacement into the soil [mm]", ylabel="hub force [N]",
                  title="hub force: loading and unloading")
        stress = getattr(self, "peak_stress", None)
        if stress is not None:
            pts = self.mesh_points
            z_mid = pts[np.argmin(np.abs(pts[:, 2])), 2]        # the node layer nearest the mid plane
            mid = np.abs(pts[:, 2] - z_mid) < 1e-9
            sc = ax[1].tricontourf(pts[mid, 0], pts[mid, 1], stress[mid, 1], 30, cmap="coolwarm")
            fig.colorbar(sc, ax=ax[1], label="sigma_yy [Pa]")
            ax[1].set_aspect("equal")
            ax[1].set(title=f"tire sigma_yy at peak load (z = {z_mid:.3g})", xlabel="x [m]", ylabel="y [m]")
        steps = [r["step"] for r in rows]
        sampled = [r for r in rows if r["unbalanced_force"] is not None]
        ax[2].semilogy([r["step"] for r in sampled], [max(r["unbalanced_force"], 1e-12) for r in sampled],
                       label="unbalanced force ratio")
        ax[2].semilogy(steps, [r["iterations"] for r in rows], label="iterations per step")
        ax[2].set(xlabel="coupling step", title=f"soil state, scheme {self.scheme}")
        ax[2].legend()
        fig.tight_layout()
        return fig


def build(apps: AppSet, quick: bool = False, scheme: str = "staggered", young: float = setup.TIRE_YOUNG,
          steps: int | None = None, substeps: int = DEFAULT_SUBSTEPS, radius: float | None = None,
          element_size: float | None = None, seed: int = 1, dem_backend: str = "builtin", out_dir: Any = None,
          progress: bool | None = None, rtol: float = RTOL, damping: float | None = None,
          relax_tol: float | None = RELAX_TOL, relax_max: int = RELAX_MAX, free_rotations: bool = not ROTATIONS_BLOCKED,
          **coupling: Any) -> SoilTire:
    """The two apps (from ``apps``) and the coupler, initialised and ready to run."""
    steps = steps or (QUICK_STEPS if quick else setup.HUB_STEPS)
    radius = radius or (setup.QUICK_SPHERE_RADIUS if quick else setup.SPHERE_RADIUS)
    mesh, hub = setup.tire_mesh(element_size or (setup.QUICK_ELEMENT_SIZE if quick else setup.ELEMENT_SIZE))
    scene, blocked = soil_scene(radius, seed, damping, free_rotations)
    run_id = next(_RUN_IDS)   # unique app names: a second run in the same process must not meet the first's
    fem = apps.get("fem", name=f"soil-tire-fem-{os.getpid()}-{run_id}")
    dem = apps.get("dem", name=f"soil-tire-dem-{os.getpid()}-{run_id}", args=["--backend", dem_backend])
    wf = SoilTire(fem, dem, interface=CONTACT_BOX, scheme=scheme, substeps=substeps, out_dir=out_dir,
                  progress=progress, output_every=max(1, steps // 10), rtol=rtol,
                  relax_tol=relax_tol or None, relax_max=relax_max, **coupling)
    wf.initialize(fem_problem=fem_problem(mesh, hub, young, steps), dem_scene=scene, steps=steps)
    wf.mesh_points, wf.blocked = mesh.points, blocked
    return wf


def run(quick: bool = False, mode: str = "process", out_dir: Any = None, **options: Any) -> dict[str, Any]:
    with AppSet(mode, run_dir=out_dir) as apps:
        wf = build(apps, quick=quick, out_dir=out_dir, **options)
        m = wf.sub
        rate = setup.HUB_PEAK / (0.5 * wf.steps * m.dt)
        print(f"soil-tire: {len(wf.blocked)} particles ({int(wf.blocked.sum())} blocked), {len(wf.tris)} facets, "
              f"{wf.steps} coupling steps x {m.k} DEM steps of {m.dt_dem:.3g} s (critical {m.dt_dem_critical:.3g} s): "
              f"hub rate {rate:.3g} m/s; scheme {wf.scheme}; {'processes' if mode == 'process' else 'in-process'}")
        summary = wf.run()
    summary["metrics"]["particles"] = len(wf.blocked)
    summary["metrics"]["hub_rate_m_s"] = rate
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite run soil-tire", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help=f"coarse soil and tire, {QUICK_STEPS} coupling steps")
    p.add_argument("--scheme", choices=("staggered", "implicit"), default="staggered")
    p.add_argument("--dem-backend", choices=("builtin", "yade"), default="builtin")
    p.add_argument("--inprocess", action="store_true", help="apps in this process instead of separate processes")
    p.add_argument("--out", help="run folder (VTU/PVD of both codes, figure.png, summary.json, app logs)")
    p.add_argument("--json", help="write the summary {rows, metrics} here too")
    p.add_argument("--young", type=float, default=setup.TIRE_YOUNG, help="tire Young's modulus, Pa")
    p.add_argument("--steps", type=int, help="coupling steps (default 1000, --quick 60)")
    p.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS, help="DEM steps per coupling step")
    p.add_argument("--radius", type=float, help="particle radius, m")
    p.add_argument("--rtol", type=float, default=RTOL, help="implicit: |u_FEM - u_DEM| <= rtol * |u| (interface)")
    p.add_argument("--accelerator", choices=("aitken", "iqn-ils"), default="aitken", help="implicit iterations")
    p.add_argument("--relax-tol", type=float, default=RELAX_TOL,
                   help=f"relax the soil after each coupling step to this unbalanced-force ratio (default {RELAX_TOL}; 0: off)")
    p.add_argument("--relax-max", type=int, default=RELAX_MAX, help="cap of the extra DEM steps per coupling step")
    p.add_argument("--damping", type=float, help=f"Cundall damping of the soil (default {SOIL_DAMPING})")
    p.add_argument("--free-rotations", action="store_true", help="let the soil's spheres roll (default: blocked)")
    p.add_argument("--element-size", type=float, help="tire element size away from the contact, m")
    p.add_argument("--unbalanced-every", type=int, default=1,
                   help="read the soil's unbalanced-force ratio every N coupling steps (default every step)")
    a = p.parse_args(argv)
    out = a.out or str(Path("runs") / ("soil-tire-quick" if a.quick else "soil-tire"))
    summary = run(a.quick, "inprocess" if a.inprocess else "process", out, scheme=a.scheme, young=a.young,
                  steps=a.steps, substeps=a.substeps, radius=a.radius, dem_backend=a.dem_backend,
                  rtol=a.rtol, accelerator=a.accelerator, unbalanced_every=a.unbalanced_every, relax_tol=a.relax_tol,
                  relax_max=a.relax_max, damping=a.damping, element_size=a.element_size,
                  free_rotations=a.free_rotations)
    m = summary["metrics"]
    print(f"soil-tire: hub force peak {m['hub_force_peak']:.4g} N; wall {m['wall_s']:.2f} s = fem {m['fem_s']:.2f} + "
          f"dem {m['dem_s']:.2f} + rest (overhead_fraction {m['overhead_fraction']:.3f}); force/moment balance "
          f"{m['force_balance_rel']:.1e}/{m['moment_balance_rel']:.1e}; interface work over the loading DEM "
          f"{m['work_loading_dem']:.4g} J vs FEM {m['work_loading_fem']:.4g} J (rel {m['interface_energy_rel']:.2e}, "
          f"whole cycle {m['interface_energy_rel_cycle']:.2e}); unbalanced force max "
          f"{m['unbalanced_force_max']:.3g}" + (f" (relaxed to {m['relax_tol']}: {m['relax_steps_total']} extra DEM "
          f"steps, max {m['relax_steps_max']}/step, {m['relax_capped_steps']} steps capped at {m['relax_max']})"
          if "relax_tol" in m else "") + f"; iterations/step mean {m['iterations_mean']:.2f} max {m['iterations_max']}; "
          f"run folder {out}")
    if a.json:
        write_json(a.json, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
