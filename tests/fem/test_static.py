"""Linear static analysis: the cantilever anchor, load histories with one factorisation, reactions."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.bench import REFERENCE_W, cantilever
from mupif_lite import Field, TimeStep


def tip_deflection(element: str, n: int) -> float:
    app = FemApp()
    app.initialize(problem=cantilever(element, n))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    f = app.model.load(1.0)
    return float(f @ app.u / f.sum())


def test_cantilever_converges_to_the_3d_reference():
    errors = [abs(tip_deflection("hexahedron", n) / REFERENCE_W - 1) for n in (2, 3, 4)]
    # hex8 converges from below (anchors/fem.md: -1.69 % at 9k DOFs); each refinement must reduce the error
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.05
    # tet10 on the coarsest mesh is already within 0.5 % (measured -0.44 %); anchors: -0.21 % at 9k DOFs
    assert abs(tip_deflection("tetra10", 2) / REFERENCE_W - 1) < 5e-3


def test_load_history_uses_one_factorisation():
    desc = cantilever("tetra10", 1)
    desc["functions"] = {"hist": {"type": "piecewise_linear", "t": [0, 2, 4], "f": [0, 1, -0.5]}}
    desc["loads"][0]["function"] = "hist"
    desc["analysis"] = {"type": "linear_static", "nsteps": 4}
    app = FemApp()
    app.initialize(problem=desc)
    results = []
    for n in range(1, 5):
        app.solveStep(TimeStep(n, float(n), 1.0))
        results.append(app.getField("displacement", float(n)).values.copy())
    unit = results[1]  # f(2) = 1
    # linearity: u(t) = f(t) u(2) exactly (same factor, back-substitution only)
    for u, scale in zip(results, (0.5, 1.0, 0.25, -0.5)):
        assert np.abs(u - scale * unit).max() < 1e-12 * np.abs(unit).max()
    assert app._static.factorisations == 1


def test_reactions_balance_the_loads_and_external_forces_replace_or_add():
    desc = cantilever("hexahedron", 2)
    app = FemApp()
    app.initialize(problem=desc)
    tip = app.problem.node_sets["tip"]
    extra = np.tile([0.0, 0.25, 0.0], (len(tip), 1))
    app.setField(Field("external_force", extra, indices=tip))
    app.setField(Field("external_force", extra, indices=tip, meta={"mode": "add"}))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    r = app.getField("reaction_force", 1.0).values
    # the clamp carries the 1.0 traction resultant in z and 2 * 0.25 * n_tip in y
    assert np.allclose(r.sum(axis=0), [0.0, -0.5 * len(tip), -1.0], atol=1e-10)
    assert np.all(r[np.setdiff1d(np.arange(len(r)), app.problem.node_sets["clamp"])] == 0.0)
    # replace drops what was there; the factor is kept because the fixed DOFs did not change
    app.setField(Field("external_force", np.zeros((1, 3)), indices=tip[:1]))
    app.solveStep(TimeStep(2, 2.0, 1.0))
    assert np.allclose(app.getField("reaction_force", 2.0).values.sum(axis=0), [0, 0, -1.0], atol=1e-10)
    assert app._static.factorisations == 1


def test_prescribed_displacement_of_a_node_set():
    desc = cantilever("hexahedron", 2)
    desc["loads"] = []
    app = FemApp()
    app.initialize(problem=desc)
    tip = app.problem.node_sets["tip"]
    vals = np.full((len(tip), 3), np.nan)
    vals[:, 0] = 1e-3  # only u_x prescribed: an axial stretch; NaN leaves y and z free
    app.setField(Field("prescribed_displacement", vals), objectID="tip")  # rows = the nodes of set "tip"
    app.solveStep(TimeStep(1, 1.0, 1.0))
    u = app.getField("displacement", 1.0, objectID="tip")
    assert np.array_equal(u.indices, tip) and np.allclose(u.values[:, 0], 1e-3)
    r = app.getField("reaction_force", 1.0).values
    # the stretch force from the clamp equals the one on the tip (equilibrium)
    assert np.isclose(r[tip, 0].sum(), -r[app.problem.node_sets["clamp"], 0].sum(), rtol=1e-10)
    # with nu the lateral contraction is free at the tip: E A eps is an upper bound of the force
    assert 0 < r[tip, 0].sum() <= 1e5 * 1.0 * 1e-4 * 1.01


def test_superlu_fallback_gives_the_same_answer():
    from apps.fem_app.solvers import HAVE_CHOLMOD
    if not HAVE_CHOLMOD:
        pytest.skip("CHOLMOD (scikit-sparse) not installed: nothing to compare SuperLU with")
    answers = {}
    for solver in ("superlu", "cholmod"):
        app = FemApp()
        app.initialize(problem=cantilever("tetra10", 1), solver=solver)
        app.solveStep(TimeStep(1, 1.0, 1.0))
        answers[solver] = app.u.copy()
        assert app.getMetadata().extra["solver"] == solver
    ref = answers["superlu"]
    diff = np.abs(answers["cholmod"] - ref).max() / np.abs(ref).max()
    assert diff < 1e-11  # direct solvers, round-off apart: measured 2.8e-12 (3.5x)
