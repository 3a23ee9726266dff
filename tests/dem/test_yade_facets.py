"""Facets moved through the DEM app's API (setField/getField facet_node_*, VTU) on YADE and on the builtin
engine: the same force history, each against the analysis (apps/dem_app/yade_backend/facet_checks.py).

A facet pair pushed into a free sphere at vz while sliding under it at vx: normal force
kN vz/w sin(w (t - t0)), shear mu * Fn (slip throughout), exit velocity (2 mu vz, 0, 2 vz). YADE runs in
its own python (skipped where YADE is not installed); the builtin engine runs in this process.
"""
from __future__ import annotations

import functools
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest

from apps.dem_app.app import DemApp
from apps.dem_app.yade_backend import checks, facet_checks
from apps.dem_app.yade_backend.env import yade_missing_reason

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")
MODULE = "apps.dem_app.yade_backend.facet_checks"


@functools.lru_cache(maxsize=None)
def yade(drive: str) -> dict:
    return checks.run_in_yade("pushed", "--drive", drive, module=MODULE)


@functools.lru_cache(maxsize=None)
def builtin(drive: str) -> dict:
    return facet_checks.run_pushed_facet(DemApp(default_backend="builtin"), drive)


def _analytic(r: dict) -> dict:
    return facet_checks.pushed_facet_analytic(np.array(r["t"]), facet_checks.pushed_facet_scene(), tuple(r["v"]))


@pytest.mark.parametrize("drive", facet_checks.DRIVES)
@pytest.mark.parametrize("engine", ["yade", "builtin"])
def test_pushed_facet_matches_analysis(engine, drive):
    r = yade(drive) if engine == "yade" else builtin(drive)
    assert r["backend"] == engine
    ex = _analytic(r)
    force, shear = np.array(r["force"]), np.array(r["shear"])
    # leapfrog on a linear spring: O((w dt)^2) = 1.2e-4; measured 1.65e-5 of the peak on both engines
    assert np.abs(force - ex["force"]).max() < 1e-4 * ex["peak"]
    # slip throughout: shear = mu Fn to round-off (measured 5e-15 of the peak)
    assert np.abs(shear - ex["mu"] * force).max() < 5e-14 * ex["peak"]
    # exit velocities (measured 2.0e-6 relative in z and x)
    assert r["exit_velocity"] == pytest.approx(ex["exit_velocity"], rel=1e-5)
    assert r["exit_velocity_x"] == pytest.approx(ex["exit_velocity_x"], rel=1e-5)
    # getField("facet_node_position") follows x0 + v t (measured 1.6e-15 m over a 1.6 mm slide)
    assert r["node_error"] < 1e-14
    if engine == "yade":
        # YADE's rigid facet bodies hold the same vertices (measured 2.3e-15 m)
        assert r["yade_vertex_error"] < 1e-14


@pytest.mark.parametrize("drive", facet_checks.DRIVES)
def test_pushed_facet_same_force_history_on_both_engines(drive):
    y, b = yade(drive), builtin(drive)
    peak = _analytic(b)["peak"]
    assert y["t"] == b["t"]
    # same law and integrator, one sphere: measured 2.2e-15 (velocities) and 3.9e-14 (positions) of the
    # peak in the normal force, 3.5e-15 / 2.1e-14 in the shear force
    assert np.abs(np.array(y["force"]) - np.array(b["force"])).max() < 2e-13 * peak
    assert np.abs(np.array(y["shear"]) - np.array(b["shear"])).max() < 2e-13 * peak


def test_yade_facet_scene_writes_vtu_that_meshio_reads(tmp_path):
    r = checks.run_in_yade("pushed", "--drive", "position", "--out", str(tmp_path), module=MODULE)
    scene = facet_checks.pushed_facet_scene()
    entries = ET.parse(tmp_path / "dem_0.pvd").getroot().findall("./Collection/DataSet")
    steps = len(r["t"])
    assert len(entries) == steps // 50                          # output_every=50 of the TimeStep counter
    x0 = np.asarray(scene.facets.nodes)
    for k, e in enumerate(entries, start=1):
        t = float(e.get("timestep"))
        assert t == pytest.approx(50 * k * r["dt"], rel=1e-12)
        m = meshio.read(tmp_path / e.get("file"))
        tri = m.get_cells_type("triangle")
        assert len(tri) == len(scene.facets.triangles) and len(m.get_cells_type("vertex")) == 1
        # the facet nodes in the file are where the facet is at that time
        np.testing.assert_allclose(m.points[np.unique(tri)], x0 + np.array(r["v"]) * t, rtol=0, atol=1e-14)
