"""Cantilever impact (seed §4.4, codes 4 and 8): a beam falls onto the free end of a clamped cantilever.

    mupif-lite run cantilever-impact [--quick] [--inprocess] [--out DIR] [--json FILE] [--steps N]
                                     [--penalty K] [--speed V] [--refine R] [--dt DT] [--damping C] [--friction MU]
                                     [--layout fine|seed] [--no-ahead]

Geometry, from code 4 (testcontact.oofem.in) as far as it can be read: 90 nodes, 32 lspace (hex8)
elements whose node numbering (1 + i + 3 j + 9 k) gives 3 x 3-node (2 x 2-element) cross-sections
along both beams, 8 elements along the two axes together; node 1 at the origin, clamped; node 90 at
(1.7235, 1.744, -0.1); IsoLE d 1000, E 1e8, n 0.2; deadweight 10; DEIDynamic deltaT 1e-4, 12000 steps.
The deck's other node coordinates are elided in the paper, so the layout here is ours, close to it:
cantilever 1.6 x 0.2 x 0.2 m along x (clamped at x = 0), impactor 0.2 x 0.6 x 0.2 m lying across its
free end along y, over x in [1.35, 1.55], y in [-0.15, 0.45], its bottom ``GAP`` = 0.05 m above the
cantilever's top (the cantilever sags under its weight meanwhile: the first contact is at t = 0.130 s,
at about 1.3 m/s; ``--speed`` adds an initial downward speed); gravity 10 m/s^2 in -z (the deck's +z
with z pointing down). Two layouts (``--layout``): ``seed``, the deck's 32 elements (5 x 2 x 2 and
2 x 3 x 2, 90 nodes), the impactor at x in [1.4, 1.6], y in [-0.2, 0.4], not shifted: every node of the
impactor that touches lies on an edge line or a corner of the cantilever's top face and the cantilever's
tip nodes on the impactor's bottom edge (node-on-edge, vertex-on-vertex: node-to-face let the impactor
sink through here; the point-to-surface narrow phase holds it, see apps/dem_app/surface_contact_kernels.py);
and ``fine`` (default), 0.1 m cubes (16 x 2 x 2 and 2 x 6 x 2, 216 nodes) with the impactor shifted by
half an element (``OFFSET``), the layout the earlier runs used. ``--refine R`` multiplies
every element count by R. Penalty 1e9 N/m^3 (about E / h), no damping (the seed's DEIDynamic has none).
Outputs in the run folder: FEM VTU/PVD (every 30 steps, the deck's tstep_step), figure.png (tip
deflection, contact force, energies against time), stages.png (Fig. 11: side views of the beams at four
stages: falling, first contact, peak force, last contact), summary.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.meshgen import box_hex8
from mupif_lite.workflow import AppSet
from workflows.contact import ContactCoupling

YOUNG, POISSON, DENSITY, GRAVITY = 1e8, 0.2, 1000.0, 10.0
DT, STEPS, QUICK_STEPS = 1e-4, 12000, 2500
PENALTY = 1e9
GAP = 0.05
OFFSET = 0.05    # half an element (the fine layout): no node of one beam on an edge of the other
LENGTH, SECTION, IMPACTOR_LENGTH = 1.6, 0.2, 0.6
OUTPUT_EVERY = 30


# element counts (cantilever, impactor) and the impactor's shift of each layout
LAYOUTS = {"fine": ((16, 2, 2), (2, 6, 2), OFFSET),     # 0.1 m cubes, shifted by half an element
           "seed": ((5, 2, 2), (2, 3, 2), 0.0)}        # code 4: 32 elements, 90 nodes, not shifted


def meshes(refine: int = 1, layout: str = "fine") -> tuple[np.ndarray, np.ndarray, int]:
    """Points and hex8 cells of both beams (cantilever first) and the cantilever's node count."""
    if layout not in LAYOUTS:
        raise ValueError(f"cantilever-impact: layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    (nc, ni, offset), r = LAYOUTS[layout], int(refine)
    pc, cc = box_hex8((LENGTH, SECTION, SECTION), tuple(r * k for k in nc))
    pi, ci = box_hex8((SECTION, IMPACTOR_LENGTH, SECTION), tuple(r * k for k in ni),
                      origin=(LENGTH - SECTION - offset, 0.5 * SECTION - 0.5 * IMPACTOR_LENGTH + offset, SECTION + GAP))
    return np.vstack([pc, pi]), np.vstack([cc, ci + len(pc)]), len(pc)


def fem_problem(refine: int = 1, speed: float = 0.0, damping: float = 0.0, layout: str = "fine") -> dict[str, Any]:
    points, cells, n_cant = meshes(refine, layout)
    eps = 1e-9
    v0 = np.zeros_like(points)
    v0[n_cant:, 2] = -speed
    return {"mesh": {"points": points, "cells": [["hexahedron", cells]]},
            "materials": {"beam": {"young": YOUNG, "poisson": POISSON, "density": DENSITY}},
            "sets": {"clamp": {"box": [[-eps, -1, -1], [eps, 1, 1]]},
                     "tip": {"box": [[LENGTH - eps, -eps, -eps], [LENGTH + eps, SECTION + eps, SECTION + eps]]},
                     "impactor": {"nodes": np.arange(n_cant, len(points))}},
            "bcs": [{"set": "clamp", "dofs": ["x", "y", "z"]}],
            "loads": [{"type": "body", "acceleration": [0.0, 0.0, -GRAVITY]}],
            "analysis": {"type": "explicit", "nsteps": 1, "dt": DT, "damping": damping},
            "initial": {"velocity": v0}}


CONTACT_BOX = ((LENGTH - 3 * SECTION, -1.0, -1.0), (LENGTH + 1.0, 1.0, 1.0))  # the cantilever's end + impactor


class CantileverImpact(ContactCoupling):
    """ContactCoupling plus the tip deflection every step and the full displacement at output steps.

    >>> from mupif_lite.workflow import AppSet
    >>> with AppSet("inprocess") as apps:
    ...     wf = build(apps, steps=20, progress=False)
    ...     rows = wf.run()["rows"]
    >>> len(rows), rows[-1]["tip_deflection"] < 0, rows[-1]["contacts"]      # sagging, not yet hit
    (20, True, 0)
    """

    app_name = "cantilever-impact"
    state_attrs = ("stages",)
    record_sets = ("tip",)
    stage_every = 0

    @property
    def probe_every(self) -> int:
        return self.stage_every

    def fem_probes(self, n: int) -> list[tuple]:
        if self.stage_every and (n - 1) % self.stage_every == 0:
            return [("getField", "displacement", (n - 1) * self.dt)]
        return []

    def record_row(self, row: dict[str, Any], records: dict[str, Any], j: int) -> None:
        row["tip_deflection"] = float(records["mean_displacement"]["tip"][j, 2])

    def record_probes(self, row: dict[str, Any], results: list[Any]) -> None:
        if results:
            self.stages.append((row["time"], np.asarray(results[0].values).copy()))

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        if self.rows:
            out["tip_deflection_min"] = min(r["tip_deflection"] for r in self.rows)
        return out

    def plot_panels(self) -> list:
        def tip(ax, rows):
            ax.plot([r["time"] for r in rows], [1e3 * r["tip_deflection"] for r in rows])
            ax.set(xlabel="time [s]", ylabel="tip deflection u_z [mm]", title="cantilever tip")
        return [tip, *super().plot_panels()]

    def write_stages(self, path: Path, points: np.ndarray, cells: np.ndarray, magnify: float = 1.0) -> Path | None:
        """Fig. 11: side view (x-z) of both beams at four stages: falling, first contact, peak force, last contact."""
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
            from matplotlib.collections import LineCollection
        except ImportError:
            return None
        if not self.stages:
            return None
        times = np.array([s[0] for s in self.stages])
        peak_t = max(self.rows, key=lambda r: r["contact_force"])["time"]
        touching = [r["time"] for r in self.rows if r["contacts"]]
        first, last = (touching[0], touching[-1]) if touching else (peak_t, peak_t)
        wanted = [0.5 * first, first, peak_t, last]
        titles = ["falling", "first contact", "peak contact force", "last contact"]
        fig, ax = plt.subplots(1, 4, figsize=(16, 3.6), sharey=True)
        edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])
        for a, tw, title in zip(ax, wanted, titles):
            k = int(np.argmin(abs(times - tw)))
            x = points + magnify * self.stages[k][1]
            seg = x[cells[:, edges]][..., [0, 2]].reshape(-1, 2, 2)      # every element edge, x-z
            a.add_collection(LineCollection(seg, colors="k", linewidths=0.4))   # one artist (was one plot each)
            a.set(title=f"{title}, t = {times[k]:.3f} s", xlabel="x [m]", xlim=(-0.1, 1.8), ylim=(-0.5, 0.6))
            a.set_aspect("equal")
        ax[0].set_ylabel("z [m]" + (f" (displacement x{magnify:g})" if magnify != 1 else ""))
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path


def build(apps: AppSet, quick: bool = False, steps: int | None = None, penalty: float = PENALTY, speed: float = 0.0,
          refine: int = 1, dt: float | None = DT, damping: float = 0.0, friction: float = 0.0, out_dir: Any = None,
          progress: bool | None = None, energy_every: int = 1, stages: bool = True,
          layout: str = "fine", node_rows: bool = True, ahead: bool = True) -> CantileverImpact:
    steps = steps or (QUICK_STEPS if quick else STEPS)
    wf = CantileverImpact(apps.get("fem", name="cantilever-fem"), apps.get("dem", name="cantilever-dem"),
                          penalty=penalty, dt=dt, contact_box=CONTACT_BOX, friction=friction, energy_every=energy_every,
                          output_every=OUTPUT_EVERY if out_dir is not None else 0, out_dir=out_dir, progress=progress,
                          node_rows=node_rows, ahead=ahead)
    wf.stages = []
    wf.stage_every = max(1, steps // 200) if stages else 0
    wf.initialize(fem_problem=fem_problem(refine, speed, damping, layout), steps=steps)
    return wf


def run(quick: bool = False, mode: str = "process", out_dir: Any = None, refine: int = 1, layout: str = "fine",
        **options: Any) -> dict[str, Any]:
    with AppSet(mode, run_dir=out_dir) as apps:
        wf = build(apps, quick=quick, out_dir=out_dir, refine=refine, layout=layout, **options)
        print(f"cantilever-impact: {wf.steps} steps of {wf.dt:.3g} s (stable {wf.dt_stable:.3g} s: FEM critical "
              f"{wf.dt_fem:.3g} s, contact critical {wf.dt_contact:.3g} s), {len(wf.ids)} contact surface nodes, "
              f"penalty {wf.penalty:.3g} N/m^3; {'processes' if mode == 'process' else 'in-process'}", flush=True)
        summary = wf.run()
        if out_dir is not None:
            points, cells, _ = meshes(refine, layout)
            wf.write_stages(Path(out_dir) / "stages.png", points, cells)
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite run cantilever-impact", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help=f"{QUICK_STEPS} steps (the impact and the first swing)")
    p.add_argument("--inprocess", action="store_true", help="apps in this process instead of separate processes")
    p.add_argument("--out", help="run folder (VTU/PVD, figure.png, stages.png, summary.json, app logs)")
    p.add_argument("--json", help="write the metrics here")
    p.add_argument("--steps", type=int, help=f"time steps (default {STEPS}, --quick {QUICK_STEPS})")
    p.add_argument("--penalty", type=float, default=PENALTY, help="contact penalty per unit area, N/m^3")
    p.add_argument("--speed", type=float, default=0.0, help="initial downward speed of the impactor, m/s")
    p.add_argument("--refine", type=int, default=1, help="element counts times R")
    p.add_argument("--dt", type=float, default=DT, help="time step (0: the stable step x safety)")
    p.add_argument("--damping", type=float, default=0.0, help="mass damping C = c M, 1/s")
    p.add_argument("--friction", type=float, default=0.0, help="Coulomb friction coefficient of the contact")
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="fine",
                   help="fine: 0.1 m cubes, impactor shifted half an element (default); seed: code 4's 32 elements")
    p.add_argument("--no-ahead", action="store_true",
                   help="the FEM forms its product inside each solveStep, not after its reply (the same results; the "
                        "reference for what the overlap gains)")
    a = p.parse_args(argv)
    out = a.out or str(Path("runs") / ("cantilever-impact-quick" if a.quick else "cantilever-impact"))
    summary = run(a.quick, "inprocess" if a.inprocess else "process", out, refine=a.refine, steps=a.steps,
                  penalty=a.penalty, speed=a.speed, dt=a.dt or None, damping=a.damping, friction=a.friction,
                  layout=a.layout, ahead=not a.no_ahead)
    m = summary["metrics"]
    print(f"cantilever-impact: tip deflection min {1e3 * m['tip_deflection_min']:.3f} mm; contact force peak "
          f"{m['contact_force_peak']:.4g} N; max penetration {m['max_penetration']:.3g} m; energy drift "
          f"{m['energy_drift_rel']:.2e} of {m['energy_scale_J']:.4g} J; force/moment balance "
          f"{m['force_balance_max']:.1e}/{m['moment_balance_max']:.1e}; wall {m['wall_s']:.2f} s, fem {m['fem_s']:.2f}, "
          f"dem {m['dem_s']:.2f}, some app computing {m.get('busy_s', m['fem_s'] + m['dem_s']):.2f} (overhead_fraction "
          f"{m['overhead_fraction']:.3f}, {m['overhead_basis']}); {m['detections']} detections, "
          f"{m['detections_saved']} steps inside windows (no contact could start); run folder {out}")
    if a.json:
        from workflows.base import _plain
        keys = ("energy_drift_rel", "max_penetration", "contact_force_peak", "wall_s", "overhead_fraction",
                "tip_deflection_min", "fem_s", "dem_s", "dt", "dt_stable", "force_balance_max", "moment_balance_max",
                "detections", "detections_saved", "busy_s", "overhead_basis")
        Path(a.json).write_text(json.dumps(_plain({k: m[k] for k in keys if k in m}), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
