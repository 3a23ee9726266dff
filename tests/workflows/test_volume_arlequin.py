"""Arlequin volume coupling on the patch-test block (tests/workflows/volume_scenes.py: ARLEQUIN_REGION, a zone
of 0.1 giving alpha_DEM = 0.625 / 0.39 / 0.24 to the outer element layer of the region, 1 to the core).

Known answer: the uniform strain itself. The element-wise weights make the two energies complementary shares
of the same partition, so no ghost forces; the residual is the DEM's geometric nonlinearity and rounding as
for master/slave, larger here (more slaved contacts, 1331 spheres against 343, a weighted zone).
"""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite.errors import InvalidInput
from mupif_lite.workflow import AppSet
from tests.workflows.volume_scenes import ARLEQUIN_REGION, ARLEQUIN_ZONE, arlequin_scene, exact, patch_problem
from workflows.arlequin import ArlequinCoupling


def run_patch(mode: str, strain: float, rtol: float) -> dict:
    with AppSet("inprocess") as apps:
        fem, dem = apps.get("fem"), apps.get("dem")
        wf = ArlequinCoupling(fem, dem, region=ARLEQUIN_REGION, zone=ARLEQUIN_ZONE, rtol=rtol, ftol=1e-5,
                              relax_tol=1e-12, progress=False)
        wf.initialize(fem_problem=patch_problem(mode, strain), dem_scene=arlequin_scene(), steps=1)
        summary = wf.run()
        u = np.asarray(fem.getField("displacement", 1.0).values)
        xp = np.asarray(dem.getField("particle_position", 1.0).values)
    ue = exact(mode, strain, np.asarray(wf.mesh.points))
    scale = np.abs(ue).max()
    return {"summary": summary, "alpha": np.unique(np.round(wf.alpha, 3)), "zone": len(wf.zone_cells),
            "fem_error": np.abs(u - ue).max() / scale,
            "dem_error": np.abs(xp - wf.x0 - exact(mode, strain, wf.x0))[wf.free].max() / scale}


def test_arlequin_tension_patch():
    """e = 1e-6: measured 1.6e-9 (FEM nodes), 6.4e-9 (free particles)."""
    r = run_patch("tension", 1e-6, rtol=1e-9)
    assert r["zone"] == 56 and list(r["alpha"]) == [0.0, 0.244, 0.391, 0.625, 1.0]
    assert r["fem_error"] < 5e-9 and r["dem_error"] < 2e-8
    assert r["summary"]["metrics"]["force_balance_rel_max"] < 1e-10


def test_arlequin_shear_patch():
    """g = 2e-7: measured 8.6e-9 (FEM nodes), 8.0e-8 (free particles): the stated Arlequin tolerance is 3e-8 / 3e-7."""
    r = run_patch("shear", 2e-7, rtol=3e-9)
    assert r["fem_error"] < 3e-8 and r["dem_error"] < 3e-7
    assert r["summary"]["metrics"]["moment_balance_rel_max"] < 1e-10


def test_zone_of_width_zero_is_refused():
    with pytest.raises(InvalidInput, match="width 0 is the master/slave method: use MasterSlaveCoupling"):
        ArlequinCoupling(None, None, region=ARLEQUIN_REGION, zone=0.0)


def test_zone_without_a_bridging_element_is_refused():
    """A zone of 0.03 (> one particle, < half an element): every centroid ramp is 0 or 1."""
    with AppSet("inprocess") as apps:
        wf = ArlequinCoupling(apps.get("fem"), apps.get("dem"), region=ARLEQUIN_REGION, zone=0.03, progress=False)
        with pytest.raises(InvalidInput, match="no FEM element lies in the bridging zone.*widen the zone"):
            wf.initialize(fem_problem=patch_problem("tension", 1e-6), dem_scene=arlequin_scene(), steps=1)
