"""The DEM app's ``state`` property on the YADE backend (apps as YADE processes; skipped without YADE):
the state crosses the wire as arrays (bodies, every real interaction's geometry and physics with its shear
force, the periodic cell), a FRESH app of the same scene takes it and both continue together. Known answer:
the uninterrupted app. YADE re-inserts the interactions in a different container order, so forces are
summed in another order: the runs agree to round-off growing over the steps, not bit for bit (measured
below); the periodic lattice RVE (no new contacts) stays bit for bit."""
from __future__ import annotations

import os

import numpy as np
import pytest

from apps.dem_app.yade_backend import checks
from apps.dem_app.yade_backend.env import ensure_yade_python, yade_missing_reason
from mupif_lite import Field, Location, Property, TimeStep
from mupif_lite.launch import Launcher
from tests.dem.test_dem_state import drive, settling_scene

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")


def contacts(app) -> tuple[np.ndarray, np.ndarray]:
    ids = np.sort(np.asarray(app.getField("contact_ids", 0.0).values), axis=1)
    force = np.asarray(app.getField("contact_force", 0.0).values)
    order = np.lexsort(ids.T[::-1])
    return ids[order], force[order]


@pytest.mark.slow
def test_yade_state_moves_into_a_fresh_app_and_both_continue_together(tmp_path):
    scene = settling_scene()
    with Launcher(tmp_path) as launcher:
        a, b = (launcher.start("dem", name=f"yade-state-{x}-{os.getpid()}", args=["--backend", "yade"],
                               python=ensure_yade_python()) for x in "ab")
        for app in (a, b):
            app.initialize(scene=scene)
        for k in range(1, 101):
            drive(a, k)
        tree = a.getProperty("state", 0.0).value
        assert set(tree["engine"]["yade"]["interactions"]) == {"ScGeom+FrictPhys"}
        b.setProperty(Property("state", tree))
        for k in range(101, 131):            # 600 DEM steps more
            drive(a, k)
            drive(b, k)
        x = [np.asarray(app.getField("particle_position", 0.0).values) for app in (a, b)]
        v = [np.asarray(app.getField("particle_velocity", 0.0).values) for app in (a, b)]
        ff = [np.asarray(app.getField("facet_node_force", 0.0).values) for app in (a, b)]
        (ids_a, f_a), (ids_b, f_b) = contacts(a), contacts(b)
        # the lattice RVE: strained, state moved, strained again in both
        rve = checks.cubic_rve_scene().to_dict()
        for app in (a, b):
            app.initialize(scene=rve, objectID="rve", strain_steps=50)
        a.setField(Field("macro_strain", np.array([[1e-5, 0, 0, 0, 0, 2e-5]]), Location.GLOBAL), "rve")
        a.solveStep(TimeStep(131, 1.0, 1e-4))
        b.setProperty(Property("state", a.getProperty("state", 0.0, "rve").value), "rve")
        for app in (a, b):
            app.setField(Field("macro_strain", np.array([[2e-5, 0, 0, 0, 0, 4e-5]]), Location.GLOBAL), "rve")
        s = [np.asarray(app.batch([("solveStep", TimeStep(132, 1.0, 1e-4)), ("getField", "rve_stress", 0.0, "rve")])[1]
                        .values) for app in (a, b)]
    assert len(ids_a) > 100 and np.array_equal(ids_a, ids_b)       # the same contacts
    # measured after 600 steps: positions 2.6e-13 m (spheres of 4-6 mm), velocities 1.8e-10 m/s of 0.26,
    # facet node forces 1.3e-10 N of 1.7, contact forces ~2e-10 N of 0.12
    assert np.abs(x[0] - x[1]).max() < 3e-12
    assert np.abs(v[0] - v[1]).max() < 2e-9
    assert np.abs(ff[0] - ff[1]).max() < 2e-9
    assert np.abs(f_a - f_b).max() < 2e-9
    assert np.array_equal(s[0], s[1])                                # measured: bit for bit
