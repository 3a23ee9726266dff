"""The seed's §4.3 (codes 3 and 7): multiscale uniaxial strain of a two-material sample.

Two hex8 elements (2x2x2 Gauss points each) stacked in z, element 1 of material "soft" (eq. 17 E =
40 MPa), element 2 of "stiff" (80 MPa: code 3's MultiScaleSMMat E values); every node's x and y are
fixed (oedometer: no lateral strain), the base z = 0 and the top goes down to ``strain`` x height in
``nsteps`` equal steps. The interface moves until both elements carry the same sigma_zz: a real
equilibrium that the FE² Newton iterations find. Each Gauss point has a periodic DEM RVE (code 7's
randomPeriPack(r=0.001, cell=0.02)); all the RVEs of a material correspond to each other (the seed's
remark), which the farm's exact deduplication turns into 2 RVE runs for 16 Gauss points.

    mupif-lite run uniaxial-strain [--quick] [--json F] [--strain -0.05] [--tangent numerical] ...
    python -m workflows.scenes.uniaxial_strain bench [--json F]     (speed against error over RVE size)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.meshgen import box_hex8

from ..base import write_json
from ..rve_farm import RvePoint
from ..multiscale_rve import DEFAULT_CACHE, MaterialRve, PackingSpec, RveMaterial, material_rve

HEIGHT = 0.1            # each element is a 0.1 m cube (code 3's node coordinates are 0.1 apart)
MATERIALS = (("soft", 40e6), ("stiff", 80e6))


LAYOUTS = ("seed", "layered")


def oedometer_problem(strain: float = -1e-2, nsteps: int = 50, rtol: float = 1e-6, layout: str = "seed") -> dict[str, Any]:
    """The FEM description: 2 hex8 elements (block 1 "soft", block 2 "stiff"), oedometric BCs.

    ``seed``: side by side in x sharing a face, every DOF prescribed (x, y = 0, z = 0 at the base and
    strain x height at the top: my reading of code 3's ``bc 3 ...`` records), so every Gauss point has
    the same uniaxial strain and all the RVEs of a material correspond to each other; the Newton check
    has no free DOF (one iteration per step).
    ``layered``: stacked in z, x and y fixed everywhere, the interface's z free: the interface moves
    until both layers carry the same sigma_zz (a real Newton problem; a random RVE's normal-shear
    coupling also tilts it slightly, so the Gauss points differ and do not share RVEs)."""
    if layout not in LAYOUTS:
        from mupif_lite.errors import InvalidInput
        raise InvalidInput(f"oedometer_problem: layout {layout!r} is not one of {LAYOUTS}")
    size, div = ((2 * HEIGHT, HEIGHT, HEIGHT), (2, 1, 1)) if layout == "seed" else ((HEIGHT, HEIGHT, 2 * HEIGHT), (1, 1, 2))
    points, conn = box_hex8(size, div)
    top = size[2]
    eps = 1e-9
    return {
        "mesh": {"points": points, "cells": [("hexahedron", conn[:1]), ("hexahedron", conn[1:])]},
        "materials": {"soft": {"young": 40e6, "poisson": 0.2}, "stiff": {"young": 80e6, "poisson": 0.2}},
        "material": ["soft", "stiff"],
        "sets": {"all": {"box": [[-1, -1, -1], [1, 1, 1]]},
                 "base": {"box": [[-1, -1, -eps], [1, 1, eps]]},
                 "top": {"box": [[-1, -1, top - eps], [1, 1, top + eps]]}},
        "functions": {"ramp": {"type": "piecewise_linear", "t": [0, nsteps], "f": [0, 1]}},
        "bcs": [{"set": "all", "dofs": ["x", "y"], "values": [0, 0]},
                {"set": "base", "dofs": ["z"], "values": [0]},
                {"set": "top", "dofs": ["z"], "values": [strain * top], "function": "ramp"}],
        "analysis": {"type": "nonlinear_static", "nsteps": nsteps, "dt": 1.0, "rtol": rtol},
    }


GAUSS_PER_ELEMENT = 8


def material_of_gauss_points() -> list[str]:
    return [m for m, _ in MATERIALS for _ in range(GAUSS_PER_ELEMENT)]


def lattice_points(young: float = 1e8, n: int = 3, radius: float = 0.001) -> list[RvePoint]:
    """Every Gauss point: the same frictionless simple cubic lattice (E = kN/d = young r / 2r, nu = 0).

    The spheres overlap by 1e-9 d so that every contact is real at zero strain (eq. 17 = kN/d there);
    the prestress this gives changes the lateral stress by (overlap / d) x the axial one: 1e-9."""
    from apps.dem_app.packing import simple_cubic
    from apps.dem_app.scene import Engines, Material, Scene
    sp, cell = simple_cubic(n, radius, gap=-2e-9 * radius)
    scene = Scene(materials=[Material(young=young, poisson=0.0, friction_angle=0.0)], spheres=sp, cell=cell,
                  engines=Engines(damping=0.4)).to_dict()
    return [RvePoint(f"lattice-{young:g}-{n}", scene)] * (2 * GAUSS_PER_ELEMENT)


def material_rves(cell: float = 0.02, pressure: float = 1e5, seed: int = 1, friction_deg: float = 30.0,
                  cache_dir: str | Path | None = DEFAULT_CACHE) -> dict[str, MaterialRve]:
    spec = PackingSpec(cell=cell, pressure=pressure, seed=seed, friction_deg=friction_deg)
    return {name: material_rve(RveMaterial(name, modulus, spec), cache_dir) for name, modulus in MATERIALS}


def rve_points(rves: dict[str, MaterialRve]) -> list[RvePoint]:
    return [RvePoint(rves[m].key, rves[m].scene) for m in material_of_gauss_points()]


def oedometric_modulus(rows: list[dict], material: str) -> float:
    """Least-squares slope of sigma_zz against eps_zz (through the origin) over the steps."""
    e = np.array([r[material]["eps_zz"] for r in rows])
    s = np.array([r[material]["sigma_zz"] for r in rows])
    return float(e @ s / (e @ e))


# --- the run -----------------------------------------------------------------------------------------
def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mupif-lite run uniaxial-strain", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small RVEs (0.008 cell, ~80 spheres) and 10 steps")
    p.add_argument("--strain", type=float, default=-1e-2, help="total eps_zz of the sample (default -1e-2)")
    p.add_argument("--steps", type=int, default=None, help="load steps (default 50, 10 with --quick)")
    p.add_argument("--tangent", choices=("analytic", "numerical", "secant"), default="numerical")
    p.add_argument("--tangent-scheme", choices=("forward", "central"), default="forward",
                   help="difference of the numerical tangent (central: twice the relaxations)")
    p.add_argument("--layout", choices=LAYOUTS, default="seed", help="seed: side by side, every DOF prescribed "
                   "(16 Gauss points -> 2 RVE runs); layered: stacked, the interface free (Newton iterates)")
    p.add_argument("--cell", type=float, default=None, help="RVE cell size (default 0.02; 0.008 with --quick)")
    p.add_argument("--pressure", type=float, default=1e5, help="confining pressure of the packing [Pa]")
    p.add_argument("--workers", type=int, default=None, help="DEM processes (default: one per core; with "
                   "`mupif-lite run --cluster`: one per dem slot of the Dask cluster)")
    p.add_argument("--no-dedup", action="store_true", help="one RVE per Gauss point (16 runs)")
    p.add_argument("--rtol", type=float, default=1e-6, help="FEM Newton tolerance (relative residual)")
    p.add_argument("--relax-tol", type=float, default=1e-9, help="RVE relaxation: unbalanced force below this "
                   "(its stress noise must stay below the Newton tolerance)")
    p.add_argument("--backend", choices=("builtin", "yade"), default="builtin")
    p.add_argument("--inprocess", action="store_true", help="apps in this process (no Zenoh)")
    p.add_argument("--out", default="uniaxial_strain_out", help="run folder")
    p.add_argument("--json", default=None, help="write the metrics here")
    p.add_argument("--no-output", action="store_true", help="no VTU/PVD and no PNG (timing runs)")
    p.add_argument("--cache", default=str(DEFAULT_CACHE), help="folder of the packings (HDF5, by input hash)")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from mupif_lite.workflow import AppSet, default_mode
    from ..multiscale import FE2
    from ..rve_farm import RveFarm, start_workers
    steps = args.steps or (10 if args.quick else 50)
    cell = args.cell or (0.008 if args.quick else 0.02)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rves = material_rves(cell=cell, pressure=args.pressure, cache_dir=args.cache)
    for r in rves.values():
        print(r.describe(), flush=True)
    with AppSet("inprocess" if args.inprocess else default_mode(), run_dir=out / "logs") as apps:
        workers = start_workers(apps, args.workers, backend=args.backend)
        farm = RveFarm(workers, tangent="numerical" if args.tangent == "numerical" else "analytical",
                       dedup=not args.no_dedup, relax_tol=args.relax_tol, tangent_scheme=args.tangent_scheme,
                       **({} if args.no_output else {"out_dir": str(out.resolve() / "rve")}))
        fe2 = FE2({"fem": apps.get("fem")}, farm, out_dir=out)
        fe2.initialize(steps=steps, problem=oedometer_problem(args.strain, steps, args.rtol, args.layout), points=rve_points(rves),
                       materials=material_of_gauss_points(), tangent=args.tangent, fem_output=not args.no_output)
        summary = fe2.run(on_row=lambda r: print(_row_text(r), flush=True))
    m = summary["metrics"]
    moduli = {name: oedometric_modulus(summary["rows"], name) for name, _ in MATERIALS}
    m.update(modulus_soft=moduli["soft"], modulus_stiff=moduli["stiff"],
             modulus_ratio_materials=moduli["stiff"] / moduli["soft"],
             eq17_oedometric={n: float(r.eq17[2, 2]) for n, r in rves.items()},
             eq17_young={n: r.eq17_young for n, r in rves.items()}, rve_spheres={n: r.n_spheres for n, r in rves.items()},
             prestress_kpa={n: -float(np.mean(r.prestress[:3])) / 1e3 for n, r in rves.items()})
    print(f"gauss_points {m['gauss_points']}, rve_runs {m['rve_runs']}, Newton iterations per step "
          f"{m['newton_iterations']} (mean {m['newton_iterations_mean']:.2f}, tangent {args.tangent})")
    print(f"oedometric modulus M (FE2, slope of sigma_zz vs eps_zz): soft {moduli['soft'] / 1e6:.4g} MPa, stiff "
          f"{moduli['stiff'] / 1e6:.4g} MPa, ratio {m['modulus_ratio_materials']:.4f}; eq. 17 C33: "
          + ", ".join(f"{n} {v / 1e6:.4g} MPa" for n, v in m["eq17_oedometric"].items()))
    print(f"wall {m['wall_s']:.2f} s, overhead fraction {m['overhead_fraction']:.3f}; outputs in {out}")
    if not args.no_output:
        write_figure(summary["rows"], rves, out / "uniaxial_strain.png")
    if args.json:
        write_json(args.json, {"rows": summary["rows"], "metrics": m})
    return summary


def _row_text(r: dict) -> str:
    s, h = r["soft"], r["stiff"]
    return (f"step {r['step']:3d}  newton {r['newton']}  eps_zz soft {s['eps_zz']:.4e} stiff {h['eps_zz']:.4e}  "
            f"sigma_zz {s['sigma_zz'] / 1e3:9.3f} / {h['sigma_zz'] / 1e3:9.3f} kPa  lateral {s['sigma_lateral'] / 1e3:8.3f}"
            f" / {h['sigma_lateral'] / 1e3:8.3f} kPa")


def write_figure(rows: list[dict], rves: dict[str, MaterialRve], path: Path) -> Path | None:
    """sigma_zz and lateral stress against eps_zz per material, Newton iterations per step, and one
    RVE per material (spheres of the packing seen along y: the seed's Fig. 10)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(1, 4, figsize=(17, 4.2))
    for name, _ in MATERIALS:
        e = [-r[name]["eps_zz"] for r in rows]
        ax[0].plot(e, [-r[name]["sigma_zz"] / 1e3 for r in rows], "o-", ms=3, label=f"{name} -sigma_zz")
        ax[0].plot(e, [-r[name]["sigma_lateral"] / 1e3 for r in rows], "s--", ms=3, label=f"{name} -sigma_lateral")
    ax[0].set_xlabel("-eps_zz of the material")
    ax[0].set_ylabel("stress change from the prestress [kPa]")
    ax[0].legend(fontsize=7)
    ax[1].bar([r["step"] for r in rows], [r["newton"] for r in rows])
    ax[1].set_xlabel("load step")
    ax[1].set_ylabel("Newton iterations")
    for a, (name, _) in zip(ax[2:], MATERIALS):
        rv = rves[name]
        sp = rv.scene["spheres"]
        cell = np.asarray(rv.scene["cell"])
        y_mid = 0.5 * cell[1, 1]
        for c, rad in zip(np.asarray(sp["center"]), np.asarray(sp["radius"])):
            dy = (c[1] - y_mid + 0.5 * cell[1, 1]) % cell[1, 1] - 0.5 * cell[1, 1]   # nearest periodic image
            if abs(dy) < rad:                        # the section of the sphere by the plane y = mid-cell
                for sx in (-1, 0, 1):
                    for sz in (-1, 0, 1):
                        a.add_patch(plt.Circle((c[0] % cell[0, 0] + sx * cell[0, 0], c[2] % cell[2, 2] + sz * cell[2, 2]),
                                               np.sqrt(rad ** 2 - dy ** 2), alpha=0.6,
                                               color="tab:blue" if name == "soft" else "tab:red"))
        a.set_xlim(0, cell[0, 0])
        a.set_ylim(0, cell[2, 2])
        a.set_aspect("equal")
        a.set_title(f"RVE {name}: {rv.n_spheres} spheres, E17 {rv.eq17_young / 1e6:.0f} MPa (section y = mid)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        from .uniaxial_strain_bench import bench
        return bench(["uniaxial-strain", *argv[1:]])
    run(parse(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
