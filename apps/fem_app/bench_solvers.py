"""Solver rows of `mupif-lite bench fem`: the hex8 cantilever at 9k, 37k and 95k DOFs with every solver.

Per row: the first solve (factorisation or AMG setup, plus the solve), a re-solve with a new right-hand
side (kept factor / kept hierarchy), CG iterations, the tip deflection w, its error against the converged
3D answer (discretisation) and its difference from the direct solve of the same system (the effect of the
iterative solver's stopping rule). SuperLU at 95k DOFs takes minutes: it is timed once per run.
"""
from __future__ import annotations

import time

import numpy as np

from .model import FemModel
from .problem import problem_from_dict
from .solvers import HAVE_CHOLMOD, ConstrainedSystem

FULL_SIZES = [6, 10, 14]       # 8 967, 36 663, 95 175 DOFs
QUICK_SIZES = [2, 3]


def solver_names(requested: list[str] | None) -> list[str]:
    names = requested or ["superlu", "cholmod", "amg-cg"]
    return [s for s in names if s != "auto" and (s != "cholmod" or HAVE_CHOLMOD)]


def solver_rows(quick: bool, solvers: list[str] | None, reference_w: float, skip_superlu_above: int | None = None,
                progress: bool = False) -> list[dict]:
    from .bench import cantilever
    rows = []
    for n in (QUICK_SIZES if quick else FULL_SIZES):
        model = FemModel(problem_from_dict(cantilever("hexahedron", n)))
        k, f, fixed = model.stiffness, model.load(1.0), model.fixed_dofs
        zero = np.zeros(len(fixed))
        size_rows = []
        for name in solver_names(solvers):
            if name == "superlu" and skip_superlu_above is not None and model.n_dofs > skip_superlu_above:
                continue
            t0 = time.perf_counter()
            system = ConstrainedSystem(k, fixed, name, model.problem.points)
            u = system.solve(f, zero)
            first = time.perf_counter() - t0
            iterations = getattr(system.factor, "iterations", None)
            t0 = time.perf_counter()
            system.solve(f * np.linspace(0.5, 1.5, len(f)), zero)   # a new load pattern, same matrix
            resolve = time.perf_counter() - t0
            w = float(f @ u / f.sum())
            row = {"solver": name, "element": "hexahedron", "divisions": [10 * n, n, n], "dofs": model.n_dofs,
                   "first_solve_s": first, "resolve_s": resolve, "iterations": iterations,
                   "resolve_iterations": getattr(system.factor, "iterations", None),
                   "setup_s": getattr(system.factor, "setup_s", None), "rtol": getattr(system.factor, "rtol", None),
                   "w": w, "error_pct": 100.0 * (w - reference_w) / reference_w, "_u": u}
            size_rows.append(row)
        direct = next((r for r in size_rows if r["solver"] in ("cholmod", "superlu")), None)
        for r in size_rows:
            if direct is not None:
                r["w_rel_diff_direct"] = abs(r["w"] - direct["w"]) / abs(direct["w"])
                r["u_rel_diff_direct"] = float(np.abs(r["_u"] - direct["_u"]).max() / np.abs(direct["_u"]).max())
        for r in size_rows:
            del r["_u"]
            if progress:
                print(format_solver_row(r), flush=True)
        rows.extend(size_rows)
    return rows


SOLVER_HEADER = (f"{'solver':<8} {'DOFs':>7} {'first s':>9} {'re-solve s':>10} {'CG its':>7} {'w':>10} "
                 f"{'error %':>8} {'|dw|/w vs direct':>17}")


def format_solver_row(r: dict) -> str:
    its = "-" if r["iterations"] is None else f"{r['iterations']}/{r['resolve_iterations']}"
    diff = r.get("w_rel_diff_direct")
    d = "-" if diff is None else f"{diff:.1e}"
    return (f"{r['solver']:<8} {r['dofs']:>7} {r['first_solve_s']:>9.3f} {r['resolve_s']:>10.4f} {its:>7} "
            f"{r['w']:>10.6f} {r['error_pct']:>8.3f} {d:>17}")


def solver_metrics(rows: list[dict]) -> dict:
    """Ratios at the largest size; keys end in ``_95k`` only when that size is the full bench's 95k DOFs."""
    out: dict = {}
    largest = max((r["dofs"] for r in rows), default=0)
    tag = "_95k" if largest >= 90_000 else ""
    at = {r["solver"]: r for r in rows if r["dofs"] == largest}
    if "amg-cg" in at and "superlu" in at:
        out["amg_over_superlu" + tag] = at["amg-cg"]["first_solve_s"] / at["superlu"]["first_solve_s"]
    if "amg-cg" in at and "cholmod" in at:
        out["amg_over_cholmod" + tag] = at["amg-cg"]["first_solve_s"] / at["cholmod"]["first_solve_s"]
    if "amg-cg" in at:
        out["amg_w_rel_diff_direct" + tag] = at["amg-cg"].get("w_rel_diff_direct")
        out["amg_rtol"] = at["amg-cg"]["rtol"]
    out["solver_rows_dofs"] = largest
    return out
