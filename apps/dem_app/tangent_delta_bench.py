"""Error of the RVE numerical tangent over its strain step ``tangent_delta``.

    python3 -m apps.dem_app.tangent_delta_bench [--deltas 1e-4 ... 1e-8] [--spheres 300] [--relaxed 400] [--json F]

Table 1 (known answer): the affine frictionless packing of :mod:`apps.dem_app.affine_reference`, relaxation off,
whose exact tangent is eq. 17 plus the prestress terms; max |D(delta) - D_exact| / max |D17| for the forward
difference (the default scheme) and the central one. Too large a delta: truncation and contacts that open or
close inside the step (barely touching ones first); too small: round-off of the stress over delta.
Table 2 (no closed form): the frictional random RVE relaxed after each perturbation, as the DEM app computes
``rve_tangent`` (relax_tol 1e-3, its default): the relaxation leaves a stress error of its own, which the
difference divides by delta; measured as D(relax_tol 1e-3) - D(relax_tol 1e-5) at the same delta, with the
diagonal against the eq. 17 (Voigt) bound. The last column adds the affine truncation error of the same delta.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from . import periodic as P
from .affine_reference import RADIUS, YOUNG, affine_packing, exact_tangent
from .packing import periodic_packing
from .scene import Material

DELTAS = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8)


def affine_rows(deltas: list[float], spheres: int) -> list[dict]:
    b = affine_packing(spheres, seed=2)
    exact = exact_tangent(b)
    scale = np.abs(P.analytical_stiffness(b.contacts(), abs(np.linalg.det(b.cell())))).max()
    rows = []
    for d in deltas:
        fwd = P.numerical_tangent(b, delta=d, nsteps=10, relax_each=False)
        cen = P.numerical_tangent(b, delta=d, nsteps=10, relax_each=False, scheme="central")
        rows.append({"delta": d, "forward_err": float(np.abs(fwd - exact).max() / scale),
                     "central_err": float(np.abs(cen - exact).max() / scale)})
    return rows


def relaxed_rows(deltas: list[float], spheres: int, packing_tol: float = 1e-3, relax_tol: float = 1e-3,
                 tight_tol: float = 1e-5) -> list[dict]:
    mat = Material(young=YOUNG, poisson=0.3, friction_angle=math.radians(30))
    b = periodic_packing(spheres, RADIUS, 0.2, mat, pressure=1e5, tol=packing_tol, seed=2)
    d17 = P.analytical_stiffness(b.contacts(), abs(np.linalg.det(b.cell())))
    scale = np.abs(d17).max()
    rows = []
    for d in deltas:
        fwd = P.numerical_tangent(b, delta=d, nsteps=10, tol=relax_tol, max_steps=100_000)   # the app's max steps
        tight = P.numerical_tangent(b, delta=d, nsteps=10, tol=tight_tol, max_steps=400_000)
        rows.append({"delta": d, "relax_noise": float(np.abs(fwd - tight).max() / scale),
                     "diag_over_eq17_min": float((np.diag(fwd) / np.diag(d17)).min()),
                     "diag_over_eq17_max": float((np.diag(fwd) / np.diag(d17)).max()),
                     "tight_diag_over_eq17_max": float((np.diag(tight) / np.diag(d17)).max())})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m apps.dem_app.tangent_delta_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--deltas", type=float, nargs="+", default=list(DELTAS))
    p.add_argument("--spheres", type=int, default=300, help="spheres of the affine packing (table 1)")
    p.add_argument("--relaxed", type=int, default=400, help="spheres of the relaxed frictional RVE (table 2; 0: skip)")
    p.add_argument("--packing-tol", type=float, default=1e-3,
                   help="unbalanced force the relaxed RVE is prepared to (the FE² packings: 1e-3)")
    p.add_argument("--relax-tol", type=float, default=1e-3, help="the tangent's relaxation (the DEM app's default)")
    p.add_argument("--tight-tol", type=float, default=1e-5, help="the reference relaxation (tighter)")
    p.add_argument("--json", help="write {affine, relaxed} here")
    a = p.parse_args(argv)
    affine = affine_rows(a.deltas, a.spheres)
    print("affine frictionless packing, relaxation off: max |D(delta) - (eq.17 + prestress)| / max |D17|")
    print(f"{'delta':>8} {'forward':>10} {'central':>10}")
    for r in affine:
        print(f"{r['delta']:8.0e} {r['forward_err']:10.2e} {r['central_err']:10.2e}", flush=True)
    relaxed = relaxed_rows(a.deltas, a.relaxed, a.packing_tol, a.relax_tol, a.tight_tol) if a.relaxed else []
    if relaxed:
        print(f"frictional random RVE relaxed after each perturbation (forward), as the DEM app computes rve_tangent: "
              f"relaxation error max |D(tol {a.relax_tol:g}) - D(tol {a.tight_tol:g})| / max |D17|, diagonal D / D17 "
              f"(tol {a.relax_tol:g}; the bound: <= 1), largest diagonal D / D17 at tol {a.tight_tol:g}")
        print(f"{'delta':>8} {'noise':>10} {'diag min':>9} {'diag max':>9} {'tight max':>9} {'affine + noise':>15}")
        for r, f in zip(relaxed, affine):
            print(f"{r['delta']:8.0e} {r['relax_noise']:10.2e} {r['diag_over_eq17_min']:9.4f} "
                  f"{r['diag_over_eq17_max']:9.4f} {r['tight_diag_over_eq17_max']:9.4f} {f['forward_err'] + r['relax_noise']:15.2e}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"affine": affine, "relaxed": relaxed}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
