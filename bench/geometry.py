"""Benchmark of point location + interpolation + spread, side by side with scikit-fem's probes (reference).

    python -m bench.geometry [--points 100000] [--json FILE]

Per cell type: the time of the first locate (search structure built), of a repeated locate (cached), of
interpolate and spread, and the largest error of interpolating the coordinates (exact for every cell type).
For tet4 a subset of the points is also located by scikit-fem's ``Basis.probes`` in the same run.
Not a test: timings go to the table and the JSON, never into assertions.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mupif_lite import interpolation
from mupif_lite.interpolation import interpolate, locate, spread

from tests.core.meshgen import hex_mesh, points_in_cells, quad_mesh, random_reference_points, tet10_mesh, tet_mesh, triangle_mesh


def _skfem_probe_seconds(mesh, x: np.ndarray) -> tuple[float, float]:
    """scikit-fem's point location + P1 interpolation matrix on the same tetrahedra (its hexahedron finder
    splits cells into tetrahedra, which misses points of distorted trilinear cells, so tets only). It needs
    ~0.7 GB per 1000 points here, hence a small subset."""
    import skfem
    basis = skfem.Basis(skfem.MeshTet(mesh.points.T, mesh.cells[0][1].T), skfem.ElementTetP1())
    t0 = time.perf_counter()
    probe = basis.probes(x.T)
    seconds = time.perf_counter() - t0
    return seconds, float(np.abs(probe @ mesh.points[:, 0] - x[:, 0]).max())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--reference-points", type=int, default=1000, help="points for the scikit-fem reference")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    meshes = {"hexahedron": hex_mesh(20, rng), "tetra": tet_mesh(12, rng), "tetra10": tet10_mesh(8, rng, curvature=0.03),
              "triangle": triangle_mesh(100, rng), "quad": quad_mesh(100, rng)}
    rows = []
    print(f"{'cell':11s} {'cells':>6s} {'points':>7s} {'1st locate s':>12s} {'locate s':>9s} {'interp ms':>9s} "
          f"{'spread ms':>9s} {'max err':>8s} | {'subset':>6s} {'ours s':>7s} {'skfem s':>7s} {'skfem err':>9s}")
    for name, mesh in meshes.items():
        conn = mesh.cells[0][1]
        cells = rng.integers(0, len(conn), args.points)
        x = points_in_cells(mesh, 0, cells, random_reference_points(name, args.points, rng, margin=0.0))
        interpolation._CACHE.pop(mesh, None)
        t0 = time.perf_counter()
        locate(mesh, x)
        t1 = time.perf_counter()
        loc = locate(mesh, x)
        t2 = time.perf_counter()
        values = interpolate(mesh, loc, mesh.points)
        t3 = time.perf_counter()
        spread(mesh, loc, np.ones((args.points, 3)))
        t4 = time.perf_counter()
        ref_s = ref_err = ours_s = float("nan")
        if name == "tetra":
            sub = x[: args.reference_points]
            ref_s, ref_err = _skfem_probe_seconds(mesh, sub)
            t5 = time.perf_counter()
            locate(mesh, sub)
            ours_s = time.perf_counter() - t5
        row = {"cell": name, "cells": mesh.n_cells, "points": args.points, "first_locate_s": t1 - t0,
               "locate_s": t2 - t1, "interpolate_ms": 1e3 * (t3 - t2), "spread_ms": 1e3 * (t4 - t3),
               "max_error": float(np.abs(values - x).max()), "reference_points": args.reference_points,
               "locate_subset_s": ours_s, "skfem_probes_subset_s": ref_s, "skfem_error": ref_err}
        rows.append(row)
        print(f"{name:11s} {mesh.n_cells:6d} {args.points:7d} {row['first_locate_s']:12.3f} {row['locate_s']:9.3f} "
              f"{row['interpolate_ms']:9.1f} {row['spread_ms']:9.1f} {row['max_error']:8.1e} | "
              f"{args.reference_points:6d} {ours_s:7.3f} {ref_s:7.3f} {ref_err:9.1e}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "metrics": {r["cell"] + "_locate_s": r["locate_s"] for r in rows}}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
