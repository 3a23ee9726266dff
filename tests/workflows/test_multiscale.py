"""FE² (workflows.multiscale) in-process: the simple cubic lattice against its analytic answer, random
RVEs against the same RVE driven directly and against eq. 17, commit/rollback on a frictional RVE,
exact deduplication (16 Gauss points -> 2 RVE runs) and the split of a shared RVE (replay)."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app.app import DemApp
from mupif_lite import Field, Location, Property, TimeStep
from mupif_lite.workflow import AppSet
from workflows.multiscale import FE2
from workflows.rve_farm import RveFarm, RvePoint
from workflows.scenes.uniaxial_strain import (lattice_points, material_of_gauss_points, material_rves,
                                              oedometer_problem, oedometric_modulus, rve_points)

RELAX_TOL = 1e-9


@pytest.fixture(scope="module")
def rves(tmp_path_factory):
    """The two materials on one small packing (77 spheres of r = 1 mm, 0.008 cell, 100 kPa), cached."""
    return material_rves(cell=0.008, cache_dir=tmp_path_factory.mktemp("rve_cache"))


def _fe2(points, problem, steps, tangent="analytic", dedup=True, workers=1, **kw):
    with AppSet("inprocess") as apps:
        farm = RveFarm([apps.get("dem") for _ in range(workers)],
                       tangent="numerical" if tangent == "numerical" else "analytical", dedup=dedup,
                       relax_tol=RELAX_TOL)
        fe2 = FE2({"fem": apps.get("fem")}, farm, progress=False)
        fe2.initialize(steps=steps, problem=problem, points=points, materials=material_of_gauss_points(),
                       tangent=tangent, **kw)
        summary = fe2.run()
        farm.strain_history = fe2.strain_history
        return summary, farm


def test_lattice_fe2_is_the_analytic_answer_in_one_newton_iteration():
    """Frictionless simple cubic lattice (27 spheres, r = 1 mm, young 1e8): E = kN/d = young r / 2r = 5e7 Pa,
    nu = 0. Layered oedometer (the interface is free), analytic tangent, -2e-3 in 4 steps: every Gauss
    point's sigma_zz = E eps_zz to 1e-8 (measured 1.0e-9) and lateral stress below 1e-8 sigma_zz (measured
    1.0e-9): both the 1e-9 overlap that makes the contacts real at zero strain (see lattice_points), one
    Newton iteration per step."""
    summary, farm = _fe2(lattice_points(), oedometer_problem(-2e-3, 4, 1e-10, "layered"), 4, rtol=1e-10)
    rows = summary["rows"]
    assert [r["newton"] for r in rows] == [1, 1, 1, 1]
    e_lattice = 1e8 * 0.001 / 0.002
    for r in rows:
        for m in ("soft", "stiff"):                     # both elements are the lattice here
            assert abs(r[m]["sigma_zz"] / (e_lattice * r[m]["eps_zz"]) - 1) < 1e-8
            assert abs(r[m]["sigma_lateral"]) < 1e-8 * abs(r[m]["sigma_zz"])
    assert rows[-1]["soft"]["eps_zz"] == pytest.approx(-2e-3, rel=1e-12)
    assert farm.rve_runs == 1


def _direct_path(scene: dict, strains: list[np.ndarray]) -> list[float]:
    """The same RVE driven directly (no FEM, no rollback): the strains one after the other."""
    app = DemApp()
    app.initialize(scene=scene, relax_tol=RELAX_TOL)
    out = []
    for k, e in enumerate([np.zeros(6), *strains]):
        app.setField(Field("macro_strain", np.reshape(e, (1, 6)), Location.GLOBAL))
        app.solveStep(TimeStep(k, float(k), 1.0))
        out.append(app.getField("rve_stress", 0.0).values[0][2])
    return [s - out[0] for s in out[1:]]


def test_random_rves_fe2_modulus_equals_direct_below_eq17_ratio_two(rves):
    """Seed layout (every DOF prescribed: uniaxial strain at every Gauss point), -5e-3 in 5 steps. Per
    material: the FE² sigma_zz equals the same RVE driven directly (no FEM) through the same strains (as
    the farm rounds them, :meth:`RveFarm.rounded`) to the Newton tolerance 1e-6 (measured 3e-11 Pa, 1e-16
    relative), and through the nominal strains (0, 0, eps, 0, 0, 0) the same modulus to 1e-12 (measured
    0). The oedometric modulus is below eq. 17's C33 (the Voigt bound; measured M / C33 = 0.707) and the
    stiff / soft ratio is 2 within 2 % (measured 1.99998)."""
    summary, farm = _fe2(rve_points(rves), oedometer_problem(-5e-3, 5, 1e-6, "seed"), 5)
    rows = summary["rows"]
    assert (farm.gauss_points, farm.rve_runs) == (16, 2)
    moduli = {}
    for m, gp in (("soft", 0), ("stiff", 8)):
        fe2 = np.array([r[m]["sigma_zz"] for r in rows])
        same = _direct_path(rves[m].scene, [farm.rounded(e[gp]) for e in farm.strain_history])
        assert np.abs(fe2 - same).max() <= 1e-6 * np.abs(fe2).max()
        eps = np.array([r[m]["eps_zz"] for r in rows])
        nominal = np.array(_direct_path(rves[m].scene, [np.array([0, 0, e, 0, 0, 0]) for e in eps]))
        moduli[m] = oedometric_modulus(rows, m)
        assert (eps @ nominal) / (eps @ eps) == pytest.approx(moduli[m], rel=1e-12)
        assert 0 < moduli[m] <= rves[m].eq17[2, 2]
    assert moduli["stiff"] / moduli["soft"] == pytest.approx(2.0, rel=0.02)
    # the two materials' eq. 17 moduli are the targets (the contact stiffness is chosen for them)
    assert rves["soft"].eq17_young == pytest.approx(40e6, rel=1e-12)
    assert rves["stiff"].eq17_young == pytest.approx(80e6, rel=1e-12)


def test_dedup_16_gauss_points_2_runs_same_answer_as_16(rves):
    """Exact dedup: 16 Gauss points -> 2 RVE runs, the macro answer (every Gauss-point stress of every
    step) the same as with 16 runs to 1e-12 (measured 0)."""
    problem = oedometer_problem(-3e-3, 3, 1e-6, "seed")
    shared, farm_a = _fe2(rve_points(rves), problem, 3, dedup=True)
    alone, farm_b = _fe2(rve_points(rves), problem, 3, dedup=False)
    assert (farm_a.gauss_points, farm_a.rve_runs, farm_b.rve_runs) == (16, 2, 16)
    assert shared["metrics"]["rve_runs"] == 2 and alone["metrics"]["rve_runs"] == 16
    for ra, rb in zip(shared["rows"], alone["rows"]):
        for m in ("soft", "stiff"):
            for q in ("sigma_zz", "sigma_lateral", "eps_zz"):
                assert abs(ra[m][q] - rb[m][q]) <= 1e-12 * abs(rb[m]["sigma_zz"])


def _scene_app(scene: dict, ids: list[str]) -> DemApp:
    app = DemApp()
    app.initialize(scenes={i: scene for i in ids}, relax_tol=RELAX_TOL)
    for i in ids:                                  # relaxed at zero strain, committed
        app.setField(Field("macro_strain", np.zeros((1, 6)), Location.GLOBAL), objectID=i)
    app.solveStep(TimeStep(0, 0.0, 1.0))
    for i in ids:
        app.setProperty(Property("state_action", "snapshot"), objectID=i)
    return app


def _strain(app: DemApp, oid: str, eps: np.ndarray, rollback: bool) -> np.ndarray:
    if rollback:
        app.setProperty(Property("state_action", "restore"), objectID=oid)
    app.setField(Field("macro_strain", eps.reshape(1, 6), Location.GLOBAL), objectID=oid)
    app.solveStep(TimeStep(1, 1.0, 1.0))
    return app.getField("rve_stress", 1.0, oid).values[0]


def test_rollback_makes_a_frictional_rve_independent_of_the_newton_path(rves):
    """Frictional RVE (30 deg), a Newton sequence that overshoots in shear (gamma_zx 2e-2, far into
    sliding) and comes back to 4e-3 gives the same stress as the straight path to 4e-3 to 1e-10 when it
    is rolled back before each trial (measured 0: the same arithmetic); without rollback the overshoot
    stays in the answer (measured: a difference 1.8 times the shear stress)."""
    app = _scene_app(rves["soft"].scene, ["straight", "rolled", "plain"])
    target, overshoot = np.array([0, 0, 0, 0, 4e-3, 0]), np.array([0, 0, 0, 0, 2e-2, 0])
    straight = _strain(app, "straight", target, rollback=True)
    _strain(app, "rolled", overshoot, rollback=True)
    rolled = _strain(app, "rolled", target, rollback=True)
    _strain(app, "plain", overshoot, rollback=False)
    plain = _strain(app, "plain", target, rollback=False)
    scale = abs(straight[4])
    assert np.abs(rolled - straight).max() <= 1e-10 * scale
    assert np.abs(plain - straight).max() > 0.1 * scale           # the path shows without rollback


def test_split_rve_group_is_replayed_to_the_same_state(rves):
    """Two Gauss points share an RVE for one step, then get different strains: the commit gives the
    second its own RVE replayed through the shared history; its answers equal two RVEs that never
    shared anything (dedup off) to 1e-12 (measured 0)."""
    points = [RvePoint(rves["soft"].key, rves["soft"].scene)] * 2
    path = [np.array([[0, 0, -1e-3, 0, 0, 0]] * 2), np.array([[0, 0, -2e-3, 0, 0, 0], [0, 0, -1.5e-3, 0, 0, 1e-3]]),
            np.array([[0, 0, -3e-3, 0, 0, 0], [0, 0, -2e-3, 0, 0, 2e-3]])]
    out = {}
    for dedup in (True, False):
        with AppSet("inprocess") as apps:
            farm = RveFarm([apps.get("dem")], tangent="none", dedup=dedup, relax_tol=RELAX_TOL)
            farm.add_points(points)
            runs, stresses = [], []
            for eps in path:
                s, _ = farm.evaluate(eps)
                farm.commit()
                runs.append(farm.rve_runs)
                stresses.append(s)
            out[dedup] = (runs, np.array(stresses))
    assert out[True][0] == [1, 2, 2] and out[False][0] == [2, 2, 2]
    scale = np.abs(out[False][1]).max()
    assert np.abs(out[True][1] - out[False][1]).max() <= 1e-12 * scale


@pytest.mark.slow
def test_layered_nonlinear_newton_numerical_fewer_iterations_than_analytic(tmp_path_factory):
    """Layered oedometer (the interface is free), 32-sphere RVEs, one step of -0.02 (the soft layer goes
    to -2.7 %, the stiff one to -1.3 %, well past the small-strain modulus of these RVEs: secant 29.2 MPa
    against 32.6 at -2.5e-3): Newton meets rtol 1e-4 with both tangents, the layers then carry the same
    sigma_zz to 1e-3 (measured 3.7e-5 and 3.6e-5), and the analytic (Voigt-bound) tangent needs more
    iterations than the numerical one (measured 9 against 6; the README has the 10-step table with the
    secant)."""
    rves = material_rves(cell=0.006, cache_dir=tmp_path_factory.mktemp("rve_cache_small"))
    iterations = {}
    for tangent in ("numerical", "analytic"):
        summary, _ = _fe2(rve_points(rves), oedometer_problem(-0.02, 1, 1e-4, "layered"), 1, tangent=tangent)
        rows = summary["rows"]
        iterations[tangent] = [r["newton"] for r in rows]
        for r in rows:
            assert r["residual"] <= 1e-4
            assert r["soft"]["sigma_zz"] == pytest.approx(r["stiff"]["sigma_zz"], rel=1e-3)
    assert sum(iterations["analytic"]) > sum(iterations["numerical"])


def test_numerical_tangent_central_and_forward_on_the_lattice_and_a_random_rve(rves):
    """Frictionless lattice compressed to eps_zz = -1e-3 (the tangent is taken there: a tensile
    perturbation at zero strain would open its 1e-9 overlaps): both differences give D33 = kN (1 + eps) / d
    = 5e7 (1 - 1e-3) Pa, the derivative per strain of the CURRENT cell as the DEM app defines it (the FEM's
    strain is relative to the initial one: a factor 1 + eps in the iteration matrix only) (measured
    MEASURED); random RVE at zero strain: the central and forward tangents agree to 1 % on the diagonal (measured
    0.1-0.4 %: the response is smooth at 1e-5 strain) and both stay below eq. 17."""
    out = {}
    for name, point in (("lattice", lattice_points()[0]), ("random", RvePoint(rves["soft"].key, rves["soft"].scene))):
        for scheme in ("forward", "central"):
            with AppSet("inprocess") as apps:
                farm = RveFarm([apps.get("dem")], tangent="numerical", tangent_scheme=scheme, relax_tol=RELAX_TOL)
                farm.add_points([point])
                eps = np.array([[0, 0, -1e-3 if name == "lattice" else 0.0, 0, 0, 0]])
                _, d = farm.evaluate(eps)
                out[name, scheme] = d[0]
    for scheme in ("forward", "central"):
        assert out["lattice", scheme][2, 2] == pytest.approx(5e7 * (1 - 1e-3), rel=1e-8)
        assert (np.diag(out["random", scheme]) <= np.diag(rves["soft"].eq17) * (1 + 1e-9)).all()
    fwd, cen = np.diag(out["random", "forward"]), np.diag(out["random", "central"])
    assert np.abs(cen / fwd - 1).max() < 5e-5
