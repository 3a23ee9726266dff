"""`mupif-lite bench fem`: the cantilever of shared/anchors/fem.md, element x mesh, plus three ratios.

Cantilever 10 x 1 x 1, E = 1e5, nu = 0.3, x = 0 clamped, unit shear traction t_z = 1 on the tip face;
w = the traction-weighted mean tip u_z (f_tip . u / total force). Reference w = 0.040040 (anchors/fem.md).

Metrics (ratios of timings taken in the same run, so machine noise mostly cancels):
- hex8_assembly_speedup: skfem's generic ``asm(linear_elasticity)`` (intorder 3, 2x2x2) / our batched
  assembly, same hex8 mesh; target >= 4.
- resolve_ratio: a re-solve with the kept factor / the first solve (factorise + solve); target <= 0.05.
- explicit_step_ratio: our central-difference step / a bare scipy CSR ``K @ u``, same mesh; target <= 1.2
  (issue 3). The bare product is the best plain one a user writes: scipy's own CSR kernel (``csr_matvec``,
  what ``K @ u`` runs inside) into a reused buffer zeroed first, i.e. ``K @ u`` without its output
  allocation and checks. A numba CSR loop (one running sum a row) and scipy's BSR product were slower
  here (0.81 and 0.44 ms against 0.42 ms at 9k DOFs; medians of 9 interleaved rounds, load 0.6).
  ``csr_matvec`` is private (``scipy.sparse._sparsetools``): without it the reference falls back to
  ``K.dot(u)``, which allocates, and the table and the JSON (``explicit_reference``) say so.
  Beside it: the same step written plainly with scipy and numpy (:class:`PlainCentralDifference`, our
  step's arithmetic with the CSR product), our step over it, and whether both end at the same u.
  Every side is warmed up once, then timed interleaved; the ratios are of each side's fastest round
  (``explicit_step_ratio_median``: of the medians).
- amg_over_superlu_95k: AMG-CG (setup + solve) / SuperLU (factorise + solve) on the 95k-DOF hex8
  cantilever (solver rows, :mod:`.bench_solvers`); target <= 0.05, with the AMG-CG tip deflection within
  1e-6 (relative) of the direct one.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import scipy.sparse as sp

from mupif_lite.timestep import TimeStep

from .app import FemApp
from .meshes import box_mesh
from .model import FemModel
from .problem import problem_from_dict
from .bench_solvers import SOLVER_HEADER, format_solver_row, solver_metrics, solver_rows
from .solvers import CentralDifference, ConstrainedSystem, _csr_matvec, stable_time_step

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


REFERENCE_PRODUCT = ("scipy's csr_matvec into a reused buffer, zeroed first" if _csr_matvec is not None
                     else "K.dot(u), allocating (scipy.sparse._sparsetools.csr_matvec not importable)")


def reference_product(k: sp.csr_matrix, u: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``K @ u`` into ``out`` as a careful scipy user writes it: zero the buffer, then scipy's CSR kernel
    (it adds K u to what ``out`` holds) -- ``K @ u`` minus its allocation.

    >>> k = sp.csr_matrix(np.array([[2.0, -1.0], [-1.0, 2.0]]))
    >>> reference_product(k, np.array([1.0, 3.0]), np.full(2, 7.0))
    array([-1.,  5.])
    """
    if _csr_matvec is None:  # pragma: no cover - private scipy API moved
        out[:] = k.dot(u)
        return out
    out.fill(0.0)
    _csr_matvec(k.shape[0], k.shape[1], k.indptr, k.indices, k.data, u, out)
    return out


class PlainCentralDifference:
    """The undamped central-difference step as a careful scipy/numpy user writes it, the reference for ours.

    The arithmetic of :class:`.solvers.CentralDifference` (undamped): with w = u_{n+1} - u_n (= dt v),
    A = -dt^2 M^-1 K and g = dt^2 M^-1 f (both zero on fixed rows), a step is y = g + A u (one CSR product
    into a reused buffer that holds g), w += y, u += w: the textbook v += dt M^-1 (f - K u), u += dt v
    with dt and M^-1 folded into the matrix once, so no vector pass more than ours.

    >>> k = sp.csr_matrix(np.array([[2.0, -1.0], [-1.0, 2.0]]))
    >>> plain = PlainCentralDifference(k, np.ones(2), np.zeros(0, np.int64), 0.1, np.zeros(2), np.array([0.0, 0.01]))
    >>> ours = CentralDifference(k, np.ones(2), np.zeros(0, np.int64), 0.1, 0.0, np.array([0.0, 0.01]), np.zeros(2))
    >>> for _ in range(3): plain.step(); ours.step()
    >>> bool(np.array_equal(plain.u, ours.u))
    True
    """

    def __init__(self, k: sp.csr_matrix, mass: np.ndarray, fixed: np.ndarray, dt: float, f: np.ndarray,
                 u0: np.ndarray):
        free = np.ones(k.shape[0], bool)
        free[fixed] = False
        inv_mass = np.where(free, 1.0 / np.where(free, mass, 1.0), 0.0)
        scale = dt * dt * inv_mass
        self.a = sp.csr_matrix(sp.diags(-scale) @ k)
        self.a.eliminate_zeros()
        self.a.sort_indices()
        self.g = scale * f
        self.u = np.array(u0, float)
        self.w = np.zeros_like(self.u)     # v0 = 0
        self._y = np.empty_like(self.u)

    def step(self) -> None:
        y, a = self._y, self.a
        if _csr_matvec is None:  # pragma: no cover - private scipy API moved
            np.add(self.g, a.dot(self.u), out=y)
        else:
            y[:] = self.g
            _csr_matvec(a.shape[0], a.shape[1], a.indptr, a.indices, a.data, self.u, y)
        self.w += y
        self.u += self.w


def explicit_ratio(n: int, steps: int, repeats: int) -> dict:
    problem = problem_from_dict(cantilever("hexahedron", n, density=1.0))
    model = FemModel(problem)
    k, mass, fixed = model.stiffness, model.lumped_mass, model.fixed_dofs
    dt_crit, lam, method = stable_time_step(k, mass, fixed)
    dt, f, zeros = 0.9 * dt_crit, model.load(0.0), np.zeros(model.n_dofs)
    cd = CentralDifference(k, mass, fixed, dt, 0.0, zeros, zeros)
    cd.set_force(f)
    plain = PlainCentralDifference(k, mass, fixed, dt, f, zeros)
    app = FemApp()  # the same step through the Application API (solveStep bookkeeping included)
    app.initialize(problem=dict(cantilever("hexahedron", n, density=1.0), analysis={"type": "explicit", "dt": 1.0}))
    app.solveStep(TimeStep(1, dt, dt))
    u = np.random.default_rng(0).standard_normal(model.n_dofs)
    y = np.empty(model.n_dofs)
    cd.step()                      # warm: every side is timed the same way
    plain.step()
    reference_product(k, u, y)
    ours, by_plain, bare, via_app = [], [], [], []
    for _ in range(repeats):  # interleaved: the machine is shared
        t0 = time.perf_counter()
        for _ in range(steps):
            cd.step()
        ours.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for _ in range(steps):
            plain.step()
        by_plain.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for _ in range(steps):
            reference_product(k, u, y)
        bare.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for i in range(steps):
            app.solveStep(TimeStep(i + 2, (i + 2) * dt, dt))
        via_app.append((time.perf_counter() - t0) / steps)
    return {"dofs": model.n_dofs, "nnz": int(k.nnz), "dt_crit": dt_crit, "dt_method": method,
            "reference": REFERENCE_PRODUCT,
            "step_ms": 1e3 * min(ours), "bare_kx_ms": 1e3 * min(bare), "ratio": min(ours) / min(bare),
            "ratio_median": float(np.median(ours) / np.median(bare)),
            "plain_step_ms": 1e3 * min(by_plain), "over_plain": min(ours) / min(by_plain),
            "same_u_as_plain": bool(np.array_equal(cd.u, plain.u)),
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
        "explicit_step_ratio_median": expl["ratio_median"], "explicit_reference": expl["reference"],
        "explicit_plain_step_ms": expl["plain_step_ms"], "explicit_step_over_plain_step": expl["over_plain"],
        "explicit_same_u_as_plain_step": expl["same_u_as_plain"],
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
          f"{m['bare_kx_ms']:.4f} ms, {m['explicit_dofs']} DOFs; target <= 1.2; fastest rounds, medians "
          f"{m['explicit_step_ratio_median']:.3f})")
    print(f"  bare K@u = {m['explicit_reference']}")
    print(f"  through FemApp.solveStep: {m['explicit_app_step_ms']:.4f} ms per step, ratio {m['explicit_app_step_ratio']:.3f}")
    print(f"  by 3 x 3 blocks / by scipy's CSR product: {m['explicit_step_over_plain_step']:.3f} "
          f"({m['explicit_step_ms']:.4f} / {m['explicit_plain_step_ms']:.4f} ms; same u: "
          f"{m['explicit_same_u_as_plain_step']}; the CSR step is written plainly with scipy + numpy: "
          f"the same arithmetic, the product into a reused buffer)")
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
