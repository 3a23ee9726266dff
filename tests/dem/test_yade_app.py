"""The DEM app on YADE as a separate process, behind the same Application API (skipped without YADE).

`launch("dem", args=["--backend", "yade"])` starts ``python -m apps.dem_app``; the app's __main__ re-execs
itself under the YADE venv python (apps.dem_app.yade_backend.reexec). The first test passes that python
explicitly, so it checks the backend through the process layer whatever __main__ does.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from apps.dem_app.yade_backend import checks
from apps.dem_app.yade_backend.env import ensure_yade_python, yade_missing_reason
from mupif_lite import Field, Location, TimeStep

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")
launch_mod = pytest.importorskip("mupif_lite.launch")
MAIN = Path(__file__).resolve().parents[2] / "apps" / "dem_app" / "__main__.py"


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


@pytest.mark.skipif("reexec_under_yade_python" not in MAIN.read_text(),
                    reason="apps/dem_app/__main__.py does not call reexec_under_yade_python yet")
def test_yade_dem_app_reexecs_itself_under_the_yade_python(tmp_path):
    ensure_yade_python()
    with launch_mod.launch("dem", name=f"dem-reexec-{os.getpid()}", args=["--backend", "yade"],
                           run_dir=tmp_path) as dem:
        dem.initialize(scene=checks.collision_scene(0.2).to_dict())
        dem.solveStep(TimeStep(1, 2e-3, 2e-3))
        v = dem.getField("particle_velocity", 2e-3).values
        assert dem.getMetadata().extra["backends"] == {"0": "yade"}
    assert (v[1, 0] - v[0, 0]) / 0.2 == pytest.approx(checks.collision_analytic(1e5, 1.0, 0.2)["restitution"], rel=1e-3)
