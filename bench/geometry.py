"""Benchmark of point location + interpolation + spread, side by side with scikit-fem's probes (reference).

    python -m bench.geometry [--points 100000] [--reference-points 1000] [--json FILE]

Per cell type: the time of the first locate (search structure built), of a repeated locate (cached), of
interpolate and spread, and the largest error of interpolating the coordinates (exact for every cell type).
For tet4 a subset of the points is also located by scikit-fem's ``Basis.probes`` in the same run, each side
both cold and warm on the same points: cold = a fresh mesh (our bounding-box grid / scikit-fem's cKDTree of
cell centres is built inside the timed call), warm = the same call repeated, best of 3 (the search structure
cached on the mesh; scikit-fem 12 caches its tree as ``mesh._cached_tree``). ``skfem/ours`` is the ratio of
the two at the same temperature.
Not a test: timings go to the table and the JSON, never into assertions.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mupif_lite import Mesh, interpolation
from mupif_lite.interpolation import interpolate, locate, spread

from tests.core.meshgen import (hex27_mesh, hex_mesh, points_in_cells, quad_mesh, random_reference_points, tet10_mesh,
                                tet_mesh, triangle_mesh)


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t0, out


def _reference_rows(mesh: Mesh, x: np.ndarray) -> dict[str, float]:
    """Ours and scikit-fem's point location + P1 interpolation matrix on the same tetrahedra, cold then warm
    (scikit-fem's hexahedron finder splits cells into tetrahedra, which misses points of distorted trilinear
    cells, so tets only); warm is the best of 3 repeats. scikit-fem needs ~0.7 GB per 1000 points here,
    hence a small subset."""
    import skfem
    interpolation._CACHE.pop(mesh, None)
    ours_cold, _ = _timed(locate, mesh, x)
    ours_warm = min(_timed(locate, mesh, x)[0] for _ in range(3))
    basis = skfem.Basis(skfem.MeshTet(np.ascontiguousarray(mesh.points.T), np.ascontiguousarray(mesh.cells[0][1].T)),
                        skfem.ElementTetP1())
    basis.mesh.__dict__.pop("_cached_tree", None)           # cold: the tree is built inside the first call
    skfem_cold, _ = _timed(basis.probes, x.T)
    skfem_warm = min(_timed(basis.probes, x.T)[0] for _ in range(3))
    probe = basis.probes(x.T)
    return {"locate_cold_s": ours_cold, "locate_warm_s": ours_warm, "skfem_cold_s": skfem_cold,
            "skfem_warm_s": skfem_warm, "skfem_over_ours_cold": skfem_cold / ours_cold,
            "skfem_over_ours_warm": skfem_warm / ours_warm,
            "skfem_error": float(np.abs(probe @ mesh.points[:, 0] - x[:, 0]).max())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--reference-points", type=int, default=1000, help="points for the scikit-fem reference")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    meshes = {"hexahedron": hex_mesh(20, rng), "hexahedron27": hex27_mesh(10, rng), "tetra": tet_mesh(12, rng),
              "tetra10": tet10_mesh(8, rng, curvature=0.03), "triangle": triangle_mesh(100, rng),
              "quad": quad_mesh(100, rng)}
    rows = []
    print(f"{'cell':12s} {'cells':>6s} {'points':>7s} {'1st locate s':>12s} {'locate s':>9s} {'interp ms':>9s} "
          f"{'spread ms':>9s} {'max err':>8s}")
    for name, mesh in meshes.items():
        conn = mesh.cells[0][1]
        cells = rng.integers(0, len(conn), args.points)
        x = points_in_cells(mesh, 0, cells, random_reference_points(name, args.points, rng, margin=0.0))
        interpolation._CACHE.pop(mesh, None)
        first_s, _ = _timed(locate, mesh, x)
        again_s, loc = _timed(locate, mesh, x)
        interp_s, values = _timed(interpolate, mesh, loc, mesh.points)
        spread_s, _ = _timed(spread, mesh, loc, np.ones((args.points, 3)))
        row = {"cell": name, "cells": mesh.n_cells, "points": args.points, "first_locate_s": first_s,
               "locate_s": again_s, "interpolate_ms": 1e3 * interp_s, "spread_ms": 1e3 * spread_s,
               "max_error": float(np.abs(values - x).max())}
        rows.append(row)
        print(f"{name:12s} {mesh.n_cells:6d} {args.points:7d} {first_s:12.3f} {again_s:9.3f} "
              f"{row['interpolate_ms']:9.1f} {row['spread_ms']:9.1f} {row['max_error']:8.1e}", flush=True)
    tet = meshes["tetra"]
    sub = points_in_cells(tet, 0, rng.integers(0, tet.n_cells, args.reference_points),
                          random_reference_points("tetra", args.reference_points, rng, margin=0.0))
    ref = {"cell": "tetra", "points": args.reference_points, **_reference_rows(tet, sub)}
    print(f"\nreference: tetra, {args.reference_points} points (cold = search structure built in the call, "
          f"warm = repeated call)")
    print(f"{'':6s} {'ours s':>9s} {'skfem s':>9s} {'skfem/ours':>10s}")
    for temp in ("cold", "warm"):
        print(f"{temp:6s} {ref[f'locate_{temp}_s']:9.4f} {ref[f'skfem_{temp}_s']:9.4f} "
              f"{ref[f'skfem_over_ours_{temp}']:10.1f}")
    print(f"skfem max error {ref['skfem_error']:.1e}")
    if args.json:
        with open(args.json, "w") as fh:
            metrics = {r["cell"] + "_locate_s": r["locate_s"] for r in rows}
            metrics.update({f"tetra_skfem_over_ours_{t}": ref[f"skfem_over_ours_{t}"] for t in ("cold", "warm")})
            json.dump({"rows": rows, "reference": ref, "metrics": metrics}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
