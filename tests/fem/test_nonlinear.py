"""Newton with Gauss-point stress and tangent given from outside (the multiscale coupling)."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.bench import cantilever
from mupif_lite import Field, InvalidInput, TimeStep
from mupif_lite.voigt import isotropic_stiffness


def problem(kind: str, young: float = 1e5):
    desc = cantilever("hexahedron", 2)
    desc["materials"]["m"]["young"] = young
    desc["analysis"] = {"type": kind, "rtol": 1e-10}
    return desc


def solve_linear(young: float) -> np.ndarray:
    app = FemApp()
    app.initialize(problem=problem("linear_static", young))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    return app.u.copy()


def drive(app: FemApp, law, tstep: TimeStep, max_iter: int = 30) -> int:
    """What a multiscale workflow does: strains out, stress + tangent in, one Newton correction per call."""
    for it in range(1, max_iter + 1):
        eps = app.getField("strain", tstep.time).values
        stress, tangent = law(eps)
        app.setField(Field("stress", stress, "gauss"))
        app.setField(Field("tangent", tangent, "gauss"))
        if it > 1 and app.getProperty("residual_norm", tstep.time).value < 1e-11:
            return it - 1
        app.solveStep(tstep)
    raise AssertionError("no convergence")


def test_external_elastic_law_reproduces_the_linear_solution_in_one_correction():
    d = isotropic_stiffness(2e5, 0.3)  # the RVE is stiffer than the deck's own material
    app = FemApp()
    app.initialize(problem=problem("nonlinear_static"))
    n_gp = app.model.n_gauss_total
    law = lambda eps: (eps @ d.T, np.broadcast_to(d, (n_gp, 6, 6)).copy())  # noqa: E731
    corrections = drive(app, law, TimeStep(1, 1.0, 1.0))
    assert corrections == 1  # a linear law with its exact tangent: Newton is exact after one correction
    # the answer of a linear analysis with E = 2e5, to solver round-off
    ref = solve_linear(2e5)
    assert np.abs(app.u - ref).max() < 1e-9 * np.abs(ref).max()
    assert app._static.factorisations == 1  # the tangent did not change: no refactorisation


def test_hardening_law_converges_quadratically_and_balances_the_load():
    d0 = isotropic_stiffness(1e5, 0.3)
    beta = 10.0  # psi = q/2 + beta q^2/4 with q = eps.D.eps: sigma = D eps (1 + beta q); q ~ 0.04 at the clamp

    def law(eps):
        de = eps @ d0.T
        q = np.einsum("gi,gi->g", eps, de)
        stress = de * (1 + beta * q)[:, None]
        tangent = d0[None] * (1 + beta * q)[:, None, None] + 2 * beta * np.einsum("gi,gj->gij", de, de)
        return stress, tangent

    app = FemApp()
    app.initialize(problem=problem("nonlinear_static"))
    corrections = drive(app, law, TimeStep(1, 1.0, 1.0))
    assert 2 <= corrections <= 6  # quadratic convergence from the linear start
    w_lin = solve_linear(1e5)
    f = app.model.load(1.0)
    # out of balance below 1e-11 of the load; stiffening makes the tip deflection smaller
    assert app.getProperty("residual_norm", 1.0).value < 1e-11
    assert f @ app.u < 0.99 * (f @ w_lin)


def test_builtin_law_newton_with_a_ramped_displacement_matches_linear_static():
    desc = cantilever("hexahedron", 2)
    desc["loads"] = []
    desc["sets"]["tip_z"] = desc["sets"]["tip"]
    desc["functions"] = {"ramp": {"type": "piecewise_linear", "t": [0, 4], "f": [0, 1]}}
    desc["bcs"].append({"set": "tip_z", "dofs": ["z"], "values": [0.1], "function": "ramp"})
    apps = {}
    for kind in ("nonlinear_static", "linear_static"):
        apps[kind] = FemApp()
        apps[kind].initialize(problem=dict(desc, analysis={"type": kind, "nsteps": 4, "rtol": 1e-12}))
        for n in range(1, 5):
            apps[kind].solveStep(TimeStep(n, float(n), 1.0))
    a, b = apps["nonlinear_static"], apps["linear_static"]
    assert np.abs(a.u - b.u).max() < 1e-10 * np.abs(b.u).max()
    assert np.isclose(a.u[a.model.fixed_dofs].max(), 0.1)
    # reactions: the sum of the tip reactions balances the clamp reactions
    r = a.getField("reaction_force", 4.0).values
    assert abs(r[:, 2].sum()) < 1e-9 * np.abs(r[:, 2]).max()


def test_gauss_fields_are_refused_outside_nonlinear_static():
    app = FemApp()
    app.initialize(problem=problem("linear_static"))
    with pytest.raises(InvalidInput, match="nonlinear_static"):
        app.setField(Field("stress", np.zeros((app.model.n_gauss_total, 6)), "gauss"))
