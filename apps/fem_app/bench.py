"""`mupif-lite bench fem`: the cantilever of shared/anchors/fem.md, element x mesh, plus three ratios.

Cantilever 10 x 1 x 1, E = 1e5, nu = 0.3, x = 0 clamped, unit shear traction t_z = 1 on the tip face;
w = the traction-weighted mean tip u_z (f_tip . u / total force). Reference w = 0.040040 (anchors/fem.md).

Metrics (ratios of timings taken in the same run, so machine noise mostly cancels):
- hex8_assembly_speedup: skfem's generic ``asm(linear_elasticity)`` (intorder 3, 2x2x2) / our batched
  assembly, same hex8 mesh; target >= 4.
- resolve_ratio: a re-solve with the kept factor / the first solve (factorise + solve); target <= 0.05.
- explicit_step_ratio: our central-difference step / a bare scipy CSR ``K @ u``, same mesh; target <= 1.2;
  beside it the same step by scipy's CSR product into a reused buffer (the step before the 3 x 3 blocks) and
  whether both end at the same u.
- amg_over_superlu_95k: AMG-CG (setup + solve) / SuperLU (factorise + solve) on the 95k-DOF hex8
  cantilever (solver rows, :mod:`.bench_solvers`); target <= 0.05, with the AMG-CG tip deflection within
  1e-6 (relative) of the direct one.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mupif_lite.timestep import TimeStep

from .app import FemApp
from .meshes import box_mesh
from .model import FemModel
from .problem import problem_from_dict
from .bench_solvers import SOLVER_HEADER, format_solver_row, solver_metrics, solver_rows
from .solvers import CentralDifference, ConstrainedSystem, stable_time_step

REFERENCE_W = 0.040040
E, NU, LENGTH = 1e5, 0.3, 10.0
FULL = {"hexahedron": [6, 10, 14], "tetra": [6, 10, 14], "tetra10": [3, 5, 7], "hexahedron20": [3, 5, 7],
        "hexahedron27": [3, 5, 7]}
QUICK = {"hexahedron": [2, 3], "tetra": [2], "tetra10": [2], "hexahedron20": [1], "hexahedron27": [1]}
SKFEM_ELEMENTS = ("hexahedron", "tetra", "tetra10", "hexahedron27")  # hex20: skfem reads no meshio hexahedron20
SKFEM_MAX_DOFS = {"hexahedron27": 40_000}  # skfem loops over 81 x 81 local pairs: keep the run short
SKFEM_MAX_DOFS_DEFAULT = 120_000


def cantilever(element: str, n: int, density: float = 0.0) -> dict:
    points, conn = box_mesh(element, (LENGTH, 1.0, 1.0), (10 * n, n, n))
    return {
        "mesh": {"points": points, "cells": [(element, conn)]},
        "materials": {"m": {"young": E, "poisson": NU, "density": density}},
        "sets": {"clamp": {"box": [[-1, -1, -1], [0, 2, 2]]}, "tip": {"box": [[LENGTH, -1, -1], [LENGTH + 1, 2, 2]]}},
        "bcs": [{"set": "clamp", "dofs": ["x", "y", "z"], "values": [0, 0, 0]}],
        "loads": [{"type": "surface", "set": "tip", "traction": [0, 0, 1.0]}],
    }


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def skfem_assembly_time(element: str, points: np.ndarray, conn: np.ndarray) -> float:
    import meshio
    import skfem
    import skfem.io
    from skfem.models.elasticity import lame_parameters, linear_elasticity
    mesh = skfem.io.from_meshio(meshio.Mesh(points, [(element, conn)]))
    elem, order = {"hexahedron": (skfem.ElementHex1(), 3), "tetra": (skfem.ElementTetP1(), 2),
                   "tetra10": (skfem.ElementTetP2(), 2), "hexahedron27": (skfem.ElementHex2(), 4)}[element]
    t0 = time.perf_counter()
    basis = skfem.Basis(mesh, skfem.ElementVector(elem), intorder=order)
    skfem.asm(linear_elasticity(*lame_parameters(E, NU)), basis)
    return time.perf_counter() - t0


def cantilever_row(element: str, n: int, with_skfem: bool) -> tuple[dict, dict]:
    desc = cantilever(element, n)
    problem = problem_from_dict(desc)
    t0 = time.perf_counter()
    model = FemModel(problem)
    k = model.stiffness
    t_asm = time.perf_counter() - t0
    f = model.load(1.0)
    fixed = model.fixed_dofs
    t0 = time.perf_counter()
    system = ConstrainedSystem(k, fixed)
    u = system.solve(f, np.zeros(len(fixed)))
    t_solve = time.perf_counter() - t0
    w = float(f @ u / f.sum())
    t_skfem = None
    if with_skfem and element in SKFEM_ELEMENTS and model.n_dofs <= SKFEM_MAX_DOFS.get(element, SKFEM_MAX_DOFS_DEFAULT):
        pts, conn = desc["mesh"]["points"], desc["mesh"]["cells"][0][1]
        t_skfem = skfem_assembly_time(element, pts, conn)
    resolve = []
    for scale in (2.0, 3.0, 0.5):
        t0 = time.perf_counter()
        system.solve(scale * f, np.zeros(len(fixed)))
        resolve.append(time.perf_counter() - t0)
    row = {"element": element, "divisions": [10 * n, n, n], "dofs": model.n_dofs, "assembly_s": t_asm,
           "skfem_asm_s": t_skfem, "solve_s": t_solve, "resolve_s": min(resolve), "w": w,
           "error_pct": 100.0 * (w - REFERENCE_W) / REFERENCE_W,
           "solver": system.method}
    return row, {"model": model, "system": system}


def explicit_ratio(n: int, steps: int, repeats: int) -> dict:
    problem = problem_from_dict(cantilever("hexahedron", n, density=1.0))
    model = FemModel(problem)
    k, mass, fixed = model.stiffness, model.lumped_mass, model.fixed_dofs
    dt_crit, lam, method = stable_time_step(k, mass, fixed)
    cd = CentralDifference(k, mass, fixed, 0.9 * dt_crit, 0.0, np.zeros(model.n_dofs), np.zeros(model.n_dofs))
    cd.set_force(model.load(0.0))
    csr = CentralDifference(k, mass, fixed, 0.9 * dt_crit, 0.0, np.zeros(model.n_dofs), np.zeros(model.n_dofs),
                            blocks=False)      # the same step by scipy's csr_matvec into a reused buffer
    csr.set_force(model.load(0.0))
    app = FemApp()  # the same step through the Application API (solveStep bookkeeping included)
    app.initialize(problem=dict(cantilever("hexahedron", n, density=1.0), analysis={"type": "explicit", "dt": 1.0}))
    app.solveStep(TimeStep(1, 0.9 * dt_crit, 0.9 * dt_crit))
    u = np.random.default_rng(0).standard_normal(model.n_dofs)
    ours, by_csr, bare, via_app = [], [], [], []
    for _ in range(repeats):  # interleaved, best of: the machine is shared
        t0 = time.perf_counter()
        for _ in range(steps):
            cd.step()
        ours.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for _ in range(steps):
            csr.step()
        by_csr.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for _ in range(steps):
            y = k @ u
        bare.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for i in range(steps):
            app.solveStep(TimeStep(i + 2, (i + 2) * 0.9 * dt_crit, 0.9 * dt_crit))
        via_app.append((time.perf_counter() - t0) / steps)
    del y
    return {"dofs": model.n_dofs, "nnz": int(k.nnz), "dt_crit": dt_crit, "dt_method": method,
            "step_ms": 1e3 * min(ours), "bare_kx_ms": 1e3 * min(bare), "ratio": min(ours) / min(bare),
            "csr_step_ms": 1e3 * min(by_csr), "blocks_over_csr": min(ours) / min(by_csr),
            "same_bits_as_csr": bool(np.array_equal(cd.u, csr.u)),
            "app_step_ms": 1e3 * min(via_app), "app_ratio": min(via_app) / min(bare)}


def run(quick: bool = False, progress: bool = False, solvers: list[str] | None = None,
        skip_superlu_above: int | None = None) -> dict:
    sizes = QUICK if quick else FULL
    rows, largest_hex = [], None
    if progress:
        print(HEADER, flush=True)
    for element, ns in sizes.items():
        for n in ns:
            row, parts = cantilever_row(element, n, with_skfem=True)
            rows.append(row)
            if progress:
                print(format_row(row), flush=True)
            if element == "hexahedron":
                largest_hex = row
    hex_rows = [r for r in rows if r["element"] == "hexahedron" and r["skfem_asm_s"]]
    speed_row = max(hex_rows, key=lambda r: r["dofs"])
    expl = explicit_ratio(3 if quick else 6, 300, 5 if quick else 7)
    metrics = {
        "hex8_assembly_speedup": speed_row["skfem_asm_s"] / speed_row["assembly_s"],
        "hex8_assembly_speedup_dofs": speed_row["dofs"],
        "resolve_ratio": largest_hex["resolve_s"] / largest_hex["solve_s"],
        "resolve_ratio_dofs": largest_hex["dofs"],
        "explicit_step_ratio": expl["ratio"],
        "explicit_step_ms": expl["step_ms"], "bare_kx_ms": expl["bare_kx_ms"], "explicit_dofs": expl["dofs"],
        "explicit_csr_step_ms": expl["csr_step_ms"], "explicit_blocks_over_csr": expl["blocks_over_csr"],
        "explicit_same_bits_as_csr": expl["same_bits_as_csr"],
        "explicit_app_step_ratio": expl["app_ratio"], "explicit_app_step_ms": expl["app_step_ms"],
        "reference_w": REFERENCE_W, "solver": largest_hex["solver"],
    }
    if progress:
        print(SOLVER_HEADER, flush=True)
    srows = solver_rows(quick, solvers, REFERENCE_W, skip_superlu_above, progress)
    metrics.update(solver_metrics(srows))
    return {"rows": rows, "solver_rows": srows, "metrics": metrics}


HEADER = (f"cantilever 10x1x1, E={E:g}, nu={NU}, unit tip shear traction; reference w = {REFERENCE_W:.6f}\n"
          f"{'element':<12} {'mesh':>12} {'DOFs':>8} {'assembly s':>11} {'skfem asm s':>12} {'solve s':>9} "
          f"{'re-solve s':>11} {'w':>10} {'error %':>8}")


def format_row(r: dict) -> str:
    sk = f"{r['skfem_asm_s']:.3f}" if r["skfem_asm_s"] else "-"
    mesh = "x".join(map(str, r["divisions"]))
    return (f"{r['element']:<12} {mesh:>12} {r['dofs']:>8} {r['assembly_s']:>11.3f} {sk:>12} {r['solve_s']:>9.3f} "
            f"{r['resolve_s']:>11.4f} {r['w']:>10.6f} {r['error_pct']:>8.3f}")


def print_table(result: dict, rows: bool = True) -> None:
    if rows:
        print(HEADER)
        for r in result["rows"]:
            print(format_row(r))
    m = result["metrics"]
    print(f"hex8_assembly_speedup  {m['hex8_assembly_speedup']:.2f}  (skfem generic asm / batched, {m['hex8_assembly_speedup_dofs']} DOFs; target >= 4)")
    print(f"resolve_ratio          {m['resolve_ratio']:.4f}  (re-solve with kept {m['solver']} factor / first solve, "
          f"{m['resolve_ratio_dofs']} DOFs; target <= 0.05)")
    print(f"explicit_step_ratio    {m['explicit_step_ratio']:.3f}  (step {m['explicit_step_ms']:.4f} ms / bare K@u "
          f"{m['bare_kx_ms']:.4f} ms, {m['explicit_dofs']} DOFs; target <= 1.2)")
    print(f"  through FemApp.solveStep: {m['explicit_app_step_ms']:.4f} ms per step, ratio {m['explicit_app_step_ratio']:.3f}")
    print(f"  by 3 x 3 blocks / by scipy's CSR product into a reused buffer: {m['explicit_blocks_over_csr']:.3f} "
          f"({m['explicit_step_ms']:.4f} / {m['explicit_csr_step_ms']:.4f} ms; same u: {m['explicit_same_bits_as_csr']})")
    if rows and result.get("solver_rows"):
        print(SOLVER_HEADER)
        for r in result["solver_rows"]:
            print(format_solver_row(r))
    tag = "_95k" if "amg_over_superlu_95k" in m or "amg_over_cholmod_95k" in m else ""
    if "amg_over_superlu" + tag in m:
        print(f"amg_over_superlu{tag:<6} {m['amg_over_superlu' + tag]:.4f}  (AMG-CG setup+solve / SuperLU factorise+solve, "
              f"{m['solver_rows_dofs']} DOFs; target <= 0.05 at 95k)")
    if "amg_over_cholmod" + tag in m:
        print(f"amg_over_cholmod{tag:<6} {m['amg_over_cholmod' + tag]:.4f}")
    if m.get("amg_w_rel_diff_direct" + tag) is not None:
        print(f"amg tip deflection vs direct: {m['amg_w_rel_diff_direct' + tag]:.2e} relative (CG stops at relative "
              f"residual {m['amg_rtol']:.0e}; target <= 1e-6)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench fem", description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="FILE", help="write {rows, metrics} JSON")
    p.add_argument("--quick", action="store_true", help="small meshes only (a few seconds)")
    p.add_argument("--solver", action="append", choices=("cholmod", "superlu", "amg-cg"),
                   help="solver rows to time (repeatable; default: superlu, cholmod where installed, amg-cg)")
    p.add_argument("--skip-superlu-95k", action="store_true", help="no SuperLU row at 95k DOFs (it takes minutes)")
    args = p.parse_args(argv)
    result = run(quick=args.quick, progress=True, solvers=args.solver,
                 skip_superlu_above=50_000 if args.skip_superlu_95k else None)
    print_table(result, rows=False)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)
    return 0
