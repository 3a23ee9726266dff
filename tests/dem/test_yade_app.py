"""The DEM app on YADE as a separate process, behind the same Application API (skipped without YADE).

`launch("dem", args=["--backend", "yade"])` starts ``python -m apps.dem_app``; the app's __main__ re-execs
itself under the YADE venv python (apps.dem_app.yade_backend.reexec). The first test passes that python
explicitly, so it checks the backend through the process layer whatever __main__ does.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from apps.dem_app.yade_backend import checks
from apps.dem_app.yade_backend.env import ensure_yade_python, yade_missing_reason
from mupif_lite import Field, Location, TimeStep
from mupif_lite import launch as launch_mod

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")


def test_yade_dem_app_process_rve_farm_and_facets(tmp_path):
    rve = checks.cubic_rve_scene()
    r, mat = float(rve.spheres.radius[0]), rve.materials[0]
    expect = checks.cubic_rve_analytic(r, 1e-4, mat.young, mat.poisson)
    facet = checks.facet_scene()
    with launch_mod.launch("dem", name=f"dem-yade-{os.getpid()}", args=["--backend", "yade"], run_dir=tmp_path,
                           python=ensure_yade_python()) as dem:
        dem.initialize(scenes={"0": rve.to_dict(), "1": rve.to_dict()}, strain_steps=50)
        dem.initialize(scene=facet.to_dict(), objectID="tire")
        assert set(dem.getMetadata().extra["backends"].values()) == {"yade"}
        dem.solveStep(TimeStep(1, 1e-4, 1e-4))           # contacts exist once a step has run
        stiff = np.asarray(dem.getProperty("stiffness", 0.0, objectID=0).value)
        s0 = dem.getField("rve_stress", 0.0, objectID=0).values[0].copy()
        # two RVEs of the farm get different macro strains in the same step
        dem.setField(Field("macro_strain", np.array([[1e-5, 0, 0, 0, 0, 0]]), Location.GLOBAL), objectID=0)
        dem.setField(Field("macro_strain", np.array([[0, 0, 0, 0, 0, 1e-5]]), Location.GLOBAL), objectID=1)
        dem.solveStep(TimeStep(2, 1e-3, 9e-4))
        s_a = dem.getField("rve_stress", 1e-3, objectID=0).values[0]
        s_b = dem.getField("rve_stress", 1e-3, objectID=1).values[0]
        f_facets = dem.getField("facet_force", 1e-3, objectID="tire").values
    # eq. 17 from YADE's contacts: diag(kN/a, kT/(2a)) for the simple cubic lattice (exact up to round-off)
    assert stiff[0, 0] == pytest.approx(expect["D11"], rel=1e-9)
    assert stiff[5, 5] == pytest.approx(expect["D66"], rel=1e-9)
    assert abs(stiff[0, 1]) < 1e-9 * expect["D11"]
    assert s0[0] == pytest.approx(expect["sigma0"], rel=1e-6)
    # the strained stresses: normal strain loads xx, shear strain loads xy (0.5 %: as in test_yade_scenes)
    assert (s_a - s0)[0] / 1e-5 == pytest.approx(expect["D11"], rel=5e-3)
    assert (s_b - s0)[5] / 1e-5 == pytest.approx(expect["D66"], rel=5e-3)
    # the facet pair carries the resting sphere's weight
    weight = checks.sphere_mass(float(facet.spheres.radius[0]), 2600.0) * 9.81
    assert -f_facets[:, 2].sum() == pytest.approx(weight, rel=1e-6)


def test_yade_dem_app_reexecs_itself_under_the_yade_python(tmp_path):
    ensure_yade_python()
    with launch_mod.launch("dem", name=f"dem-reexec-{os.getpid()}", args=["--backend", "yade"],
                           run_dir=tmp_path) as dem:
        dem.initialize(scene=checks.collision_scene(0.2).to_dict())
        dem.solveStep(TimeStep(1, 2e-3, 2e-3))
        v = dem.getField("particle_velocity", 2e-3).values
        assert dem.getMetadata().extra["backends"] == {"0": "yade"}
    assert (v[1, 0] - v[0, 0]) / 0.2 == pytest.approx(checks.collision_analytic(1e5, 1.0, 0.2)["restitution"], rel=1e-3)


# --- facet nodes through the app, on both backends -----------------------------------------------------------
# The facet scene's nodes move at the constant velocity v of checks.facet_scene, so where they are is known
# exactly; the API promises that a position sent is reached at the end of the next solveStep and that a
# velocity sent is kept until changed. The builtin cases check the test itself.
BACKENDS = ["builtin", "yade"]
# node coordinates ~0.1 m: the builtin engine's worst difference here is 4.7e-16 (0 for a position sent)
ROUND_OFF = 3e-15


on_both_backends = pytest.mark.parametrize("facet_app", BACKENDS, indirect=True)


@pytest.fixture(scope="module")
def facet_app(request, tmp_path_factory):
    """One DEM app process per backend (each test initialises its own objectID in it)."""
    backend = request.param
    extra = {"python": ensure_yade_python()} if backend == "yade" else {}
    with launch_mod.launch("dem", name=f"dem-facets-{backend}-{os.getpid()}", args=["--backend", backend],
                           run_dir=tmp_path_factory.mktemp(f"facets-{backend}"), **extra) as dem:
        yield dem


def _facet_case(dem, oid: str, **init):
    scene = checks.facet_scene()
    dem.initialize(scene=scene.to_dict(), objectID=oid, **init)
    return scene, dem.getProperty("time_step", 0.0, objectID=oid).value


def _solve(dem, oid, steps: int, dt: float, t0: float = 0.0) -> float:
    t = t0 + steps * dt
    dem.solveStep(TimeStep(1, t, steps * dt))
    return t


@on_both_backends
def test_facet_node_positions_follow_the_node_velocity(facet_app):
    dem = facet_app
    scene, dt = _facet_case(dem, "get")
    t = _solve(dem, "get", 200, dt)
    x = dem.getField("facet_node_position", t, objectID="get").values
    # 200 steps of dt at v: exact up to round-off of the summed increments
    np.testing.assert_allclose(x, scene.facets.nodes + scene.facets.node_velocity * t, rtol=0, atol=ROUND_OFF)


@on_both_backends
def test_facet_node_positions_sent_are_reached_after_the_next_step(facet_app):
    dem = facet_app
    scene, dt = _facet_case(dem, "set-pos")
    t = _solve(dem, "set-pos", 10, dt)
    target = dem.getField("facet_node_position", t, objectID="set-pos").values + [0.0, 0.0, 1e-4]
    dem.setField(Field("facet_node_position", target, Location.NODE), objectID="set-pos")
    t = _solve(dem, "set-pos", 20, dt, t)
    got = dem.getField("facet_node_position", t, objectID="set-pos").values
    np.testing.assert_allclose(got, target, rtol=0, atol=ROUND_OFF)


@on_both_backends
def test_facet_node_velocity_sent_is_kept(facet_app):
    dem = facet_app
    scene, dt = _facet_case(dem, "set-vel")
    t = _solve(dem, "set-vel", 10, dt)
    x0 = dem.getField("facet_node_position", t, objectID="set-vel").values
    v = np.tile([0.0, 0.02, -0.01], (len(x0), 1))
    dem.setField(Field("facet_node_velocity", v, Location.NODE), objectID="set-vel")
    for k in range(3):                                      # kept over several solveSteps
        t = _solve(dem, "set-vel", 50, dt, t)
    x = dem.getField("facet_node_position", t, objectID="set-vel").values
    np.testing.assert_allclose(x, x0 + v * 150 * dt, rtol=0, atol=ROUND_OFF)


@on_both_backends
def test_facet_scene_vtu_holds_the_facets(facet_app, tmp_path):
    import meshio
    dem = facet_app
    scene, dt = _facet_case(dem, "vtu", out_dir=str(tmp_path))
    t = _solve(dem, "vtu", 100, dt)
    dem.finishStep(TimeStep(1, t, 100 * dt))
    m = meshio.read(tmp_path / "dem_vtu_0000.vtu")
    tri = dict((c.type, c.data) for c in m.cells)["triangle"]
    np.testing.assert_array_equal(tri - len(scene.spheres), scene.facets.triangles)
    np.testing.assert_allclose(m.points[len(scene.spheres):], scene.facets.nodes + scene.facets.node_velocity * t,
                               rtol=0, atol=ROUND_OFF)
    assert -m.cell_data["facet_force"][1][:, 2].sum() == pytest.approx(
        checks.sphere_mass(float(scene.spheres.radius[0]), 2600.0) * 9.81, rel=1e-6)


# --- a random RVE's tangent on both backends -------------------------------------------------------------------
def test_random_rve_affine_tangent_same_as_builtin(tmp_path):
    """The same random frictional packing (200 spheres, ks/kn 0.3, 30 deg, 100 kPa) with every DOF blocked
    (affine motion, nothing relaxes) in the builtin engine and in YADE: their numerical tangents differ by
    4.1e-4 of max |D| — exactly YADE's avoidGranularRatcheting factor alpha = (r1 + r2) / d on the relative
    translational velocity in the shear increment (ScGeom::getIncidentVel), which the builtin law omits:
    the eq. 17 shear part with kT (alpha - 1) per contact. With that term added they agree to 4.9e-9
    (delta 1e-7; O(delta))."""
    from apps.dem_app import periodic as P
    from apps.dem_app.engine import BuiltinBackend
    from apps.dem_app.packing import periodic_packing
    from apps.dem_app.scene import Engines, Material, Scene, Spheres
    mat = Material(young=1e8, poisson=0.3, friction_angle=np.radians(30))
    pk = periodic_packing(200, 0.01, 0.2, mat, pressure=1e5, tol=1e-3, seed=2)
    n = len(pk.radii())
    scene = Scene(materials=[mat], spheres=Spheres(pk.positions(), pk.radii(), blocked=["xyzXYZ"] * n),
                  cell=pk.cell(), engines=Engines(damping=0.4, dt=pk.dt))
    delta = 1e-7
    b = BuiltinBackend(scene)
    b.step(1)
    c = b.contacts()
    d_builtin = P.numerical_tangent(b, delta=delta, nsteps=10, relax_each=False)
    with launch_mod.launch("dem", name=f"dem-yade-tangent-{os.getpid()}", args=["--backend", "yade"],
                           run_dir=tmp_path, python=ensure_yade_python()) as dem:
        dem.initialize(scene=scene.to_dict(), tangent_delta=delta, strain_steps=10)
        dem.solveStep(TimeStep(1, 0.0, 0.0))                # one step: contacts, as on the builtin side
        stress_yade = dem.getField("rve_stress", 0.0).values[0]
        d_yade = dem.getField("rve_tangent", 0.0).values[0]  # all DOFs blocked: the relaxation has nothing to do
    scale = np.abs(d_builtin).max()
    assert np.abs(stress_yade - b.stress()).max() < 1e-13 * np.abs(b.stress()).max()   # measured 1.1e-14
    length = np.linalg.norm(c["branch"], axis=1)
    alpha = 1 + np.einsum("ci,ci->c", c["force"], c["normal"]) / c["kn"] / length   # (r1 + r2) / d
    ratcheting = P.analytical_stiffness(dict(c, kn=np.zeros(len(alpha)), ks=c["ks"] * (alpha - 1)),
                                        abs(np.linalg.det(b.cell())))
    assert 2e-4 < np.abs(d_yade - d_builtin).max() / scale < 8e-4    # measured 4.1e-4: the alpha term
    assert np.abs(d_yade - d_builtin - ratcheting).max() < 3e-8 * scale   # measured 4.9e-9 (6x)
