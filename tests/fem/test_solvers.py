"""Linear solvers: AMG-CG (pyamg, rigid-body modes) against the direct answer; the auto rule; kept hierarchy."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app import solvers
from apps.fem_app.amg import AmgCg, rigid_body_modes
from apps.fem_app.app import FemApp
from apps.fem_app.bench import cantilever
from apps.fem_app.model import FemModel
from apps.fem_app.problem import problem_from_dict
from apps.fem_app.solvers import ConstrainedSystem, choose_solver
from mupif_lite import InstabilityError, InvalidInput, TimeStep


@pytest.fixture(scope="module")
def cantilever_model():
    return FemModel(problem_from_dict(cantilever("hexahedron", 4)))   # 40x4x4, 3075 DOFs: a 2-level hierarchy


def test_rigid_body_modes_are_the_null_space_of_the_free_stiffness(cantilever_model):
    k = cantilever_model.stiffness
    b = rigid_body_modes(cantilever_model.problem.points)
    assert np.linalg.matrix_rank(b) == 6
    assert np.abs(k @ b).max() < 3e-15 * np.abs(k).max() * np.abs(b).max()   # measured 3e-16 relative


def test_amg_cg_matches_the_direct_solution(cantilever_model):
    m = cantilever_model
    k, f, fixed = m.stiffness, m.load(1.0), m.fixed_dofs
    direct = ConstrainedSystem(k, fixed, "superlu").solve(f, np.zeros(len(fixed)))
    system = ConstrainedSystem(k, fixed, "amg-cg", m.problem.points)
    u = system.solve(f, np.zeros(len(fixed)))
    amg = system.factor
    assert len(amg.hierarchy.levels) >= 2 and amg.iterations > 1      # a real multigrid run, not a coarse LU
    r = f - k @ u
    r[fixed] = 0.0
    assert np.linalg.norm(r) <= 1e-8 * np.linalg.norm(f)               # the stated stopping rule
    w, wd = f @ u / f.sum(), f @ direct / f.sum()
    assert abs(w - wd) / wd < 3e-11                                    # measured 3e-12 (bench target 1e-6)
    # the hierarchy is kept: a second right-hand side costs iterations only, no new setup
    again = system.solve(2.0 * f, np.zeros(len(fixed)))
    assert system.factorisations == 1 and amg.iterations <= 1         # Galerkin start: 2 u is exact
    np.testing.assert_allclose(again, 2.0 * u, rtol=1e-10, atol=1e-14)
    other = system.solve(f * np.linspace(0.5, 1.5, len(f)), np.zeros(len(fixed)))
    assert system.factorisations == 1 and np.all(np.isfinite(other))


def test_prescribed_displacements_with_amg_cg(cantilever_model):
    m = cantilever_model
    k, fixed = m.stiffness, m.fixed_dofs
    up = np.random.default_rng(0).uniform(-1e-3, 1e-3, len(fixed))
    f = m.load(1.0)
    direct = ConstrainedSystem(k, fixed, "superlu").solve(f, up)
    u = ConstrainedSystem(k, fixed, "amg-cg", m.problem.points).solve(f, up)
    assert np.array_equal(u[fixed], up)
    assert np.abs(u - direct).max() < 5e-9 * np.abs(direct).max()   # measured 6e-10 (CG to residual 1e-8)


def test_unsupported_body_is_reported_not_returned():
    desc = cantilever("hexahedron", 3)
    desc["bcs"] = [{"set": "clamp", "dofs": ["x"], "values": [0.0]}]   # free to move in y, z and rotate
    m = FemModel(problem_from_dict(desc))
    with pytest.raises(InstabilityError, match="rigid motions"):
        ConstrainedSystem(m.stiffness, m.fixed_dofs, "amg-cg", m.problem.points).solve(m.load(1.0), np.zeros(len(m.fixed_dofs)))


def test_auto_rule(monkeypatch):
    monkeypatch.setattr(solvers, "HAVE_CHOLMOD", False)
    assert choose_solver("auto", 1000) == "superlu"                                   # small: direct
    assert choose_solver("auto", 95_000) == "amg-cg"                                  # large 3D: iterative
    assert choose_solver("auto", 95_000, expected_solves=1000) == "superlu"           # a kept factor wins
    assert choose_solver("amg-cg", 10) == "amg-cg"
    monkeypatch.setattr(solvers, "HAVE_CHOLMOD", True)
    assert choose_solver("auto", 95_000) == "cholmod"
    with pytest.raises(InvalidInput, match="'lu' is not one of auto, cholmod, superlu, amg-cg"):
        choose_solver("lu", 10)


def test_app_takes_the_solver_from_the_problem_dict_and_reports_iterations():
    app = FemApp()
    app.initialize(problem=dict(cantilever("hexahedron", 4), solver="amg-cg"))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    extra = app.getMetadata().extra
    assert extra["solver"] == "amg-cg" and extra["linear_solve"]["iterations"] > 1
    assert extra["linear_solve"]["relative_residual"] <= 1e-8
    with pytest.raises(InvalidInput, match="solver"):
        FemApp().initialize(problem=dict(cantilever("hexahedron", 1), solver="gmres"))


@pytest.mark.parametrize("nsteps,expected", [(1, "amg-cg"), (150, "superlu")])
def test_app_auto_weighs_the_announced_number_of_solves(monkeypatch, nsteps, expected):
    monkeypatch.setattr(solvers, "HAVE_CHOLMOD", False)
    monkeypatch.setattr(solvers, "AUTO_AMG_MIN_DOFS", 100)     # the 567-DOF cantilever counts as large here
    app = FemApp()
    app.initialize(problem=dict(cantilever("hexahedron", 2), analysis={"nsteps": nsteps}))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    assert app.getMetadata().extra["solver"] == expected


def test_solver_precedence_initialize_then_problem_then_server_default():
    app = FemApp()
    app.default_solver = "superlu"                            # `mupif-lite serve fem --solver superlu`
    app.initialize(problem=cantilever("hexahedron", 1))
    assert app.solver == "superlu"
    app.initialize(problem=dict(cantilever("hexahedron", 1), solver="amg-cg"))
    assert app.solver == "amg-cg"
    app.initialize(problem=dict(cantilever("hexahedron", 1), solver="amg-cg"), solver="auto")
    assert app.solver == "auto"
