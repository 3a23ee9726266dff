"""Surface coupling on the demo's block scene (spheres resting on an elastic block's top face).

Known answers: once at rest the interface carries the spheres' weight (the side walls hold ~1 % by
friction, as in the demo); the interface loads carry the DEM facet forces and moments exactly (sums equal
to round-off); the staggered scheme is unstable for the soft block (E = 2e6: FEM deflection ~10x the
contact overlap, the demo's finding) and converges for E = 2e7.
"""
import json

import numpy as np
import pytest

from mupif_lite import Field, InstabilityError, InvalidInput, Property, TimeStep
from mupif_lite.workflow import AppSet
from tests.workflows.block_scene import TOP, block_problem, settled_scene
from workflows.base import CouplingDiverged, CouplingFailed, subcycling
from workflows.surface import SurfaceCoupling, nodal_loads

STIFF, SOFT = 2e7, 2e6


@pytest.fixture(scope="module")
def resting():
    return settled_scene(100)


def coupled(apps, scene, young, scheme, steps, out_dir=None, **kw):
    wf = SurfaceCoupling(apps.get("fem"), apps.get("dem"), interface=TOP, scheme=scheme, substeps=10,
                         progress=False, out_dir=out_dir, **kw)
    wf.initialize(fem_problem=block_problem(young), dem_scene=scene, steps=steps)
    return wf


def test_nodal_loads_carry_force_and_moment_exactly():
    rng = np.random.default_rng(3)
    nodes = rng.uniform(-1, 1, (30, 3))
    tris = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    f, m = rng.normal(size=(40, 3)), rng.normal(size=(40, 3))
    loads = nodal_loads(nodes, tris, f, m)
    c = nodes[tris].mean(axis=1)
    assert np.allclose(loads.sum(0), f.sum(0), rtol=0, atol=1e-13)
    # about an arbitrary point: 3e-15 measured
    p = np.array([5.0, -2.0, 1.0])
    assert np.allclose(np.cross(nodes - p, loads).sum(0), (np.cross(c - p, f) + m).sum(0), rtol=0, atol=1e-12)


def test_stiff_block_balances_every_step_and_carries_the_weight(resting):
    scene, weight = resting
    with AppSet("inprocess") as apps:
        s = coupled(apps, scene, STIFF, "staggered", 60).run()
    rows = s["rows"]
    # every step: measured 7e-16 (force) and 3e-16 (moment), relative to the sum of facet force magnitudes
    assert max(r["force_balance_rel"] for r in rows) < 1e-10
    assert max(r["moment_balance_rel"] for r in rows) < 1e-10
    assert abs(-rows[-1]["force_z"] / weight - 1) < 1e-4     # measured 9e-6 (the side walls hold almost nothing)
    m = s["metrics"]
    assert {"wall_s", "fem_s", "dem_s", "overhead_fraction"} <= set(m)
    assert 0 < m["fem_s"] + m["dem_s"] < m["wall_s"]


def test_soft_block_staggered_stops_naming_implicit_and_implicit_converges(resting, tmp_path):
    scene, weight = resting
    with AppSet("inprocess") as apps:
        with pytest.raises(CouplingDiverged, match="implicit") as err:
            coupled(apps, scene, SOFT, "staggered", 60, out_dir=tmp_path / "staggered").run()
    assert "oscillates at coupling step" in str(err.value)
    saved = json.loads((tmp_path / "staggered" / "summary.json").read_text())
    assert "implicit" in saved["metrics"]["failure"]
    with AppSet("inprocess") as apps:
        s = coupled(apps, scene, SOFT, "implicit", 60).run()
    m = s["metrics"]
    assert m["iterations_max"] > 1 and m["iterations_mean"] >= 1    # measured 1.6 mean, 5 max (Aitken)
    assert abs(-s["rows"][-1]["force_z"] / weight - 1) < 1e-4       # measured 7e-6
    assert m["interface_energy_rel"] < 0.01                          # measured 3.4e-3


def test_implicit_agrees_with_staggered_on_the_stiff_block(resting):
    scene, _ = resting
    out = {}
    for scheme in ("staggered", "implicit"):
        with AppSet("inprocess") as apps:
            out[scheme] = coupled(apps, scene, STIFF, scheme, 60, rtol=1e-3).run()["rows"][-1]
    a, b = out["staggered"], out["implicit"]
    assert abs(a["force_z"] / b["force_z"] - 1) < 3e-5                                            # measured 3.9e-6
    assert abs(a["max_interface_displacement"] / b["max_interface_displacement"] - 1) < 2e-4      # measured 2.8e-5


def test_processes_and_inprocess_give_identical_numbers(resting, tmp_path):
    scene, _ = resting
    rows = {}
    for mode in ("process", "inprocess"):
        with AppSet(mode, run_dir=tmp_path / mode) as apps:
            rows[mode] = coupled(apps, scene, STIFF, "implicit", 8).run()["rows"]
    keys = ("force_x", "force_y", "force_z", "iterations", "interface_residual", "max_interface_displacement")
    assert [[r[k] for k in keys] for r in rows["process"]] == [[r[k] for k in keys] for r in rows["inprocess"]]


def test_dem_rollback_through_the_api_is_exact_and_declared(resting):
    scene, _ = resting
    with AppSet("inprocess") as apps:
        dem = apps.get("dem")
        dem.initialize(scene=scene)
        assert "state_action" in dem.getMetadata().names("properties_in")
        with pytest.raises(InvalidInput, match="no snapshot"):
            dem.setProperty(Property("state_action", "restore"))
        with pytest.raises(InvalidInput, match="not one of"):
            dem.setProperty(Property("state_action", "rewind"))
        dt = float(dem.getProperty("time_step", 0.0).value)
        dem.setProperty(Property("state_action", "snapshot"))
        first = dem.batch([("solveStep", TimeStep(1, 50 * dt, 50 * dt)), ("getField", "particle_position", 0.0)])[1]
        second = dem.batch([("setProperty", Property("state_action", "restore")),
                            ("solveStep", TimeStep(1, 50 * dt, 50 * dt)), ("getField", "particle_position", 0.0)])[2]
        assert np.array_equal(first.values, second.values)
        t0 = float(dem.getProperty("compute_time", 0.0).value)
        assert t0 > 0


def test_dem_step_above_critical_is_refused_with_the_value(resting):
    with pytest.raises(InstabilityError, match=r"above its critical step 1e-05 s"):
        subcycling(2e-5, 1e-5, k=10)
    scene, _ = resting
    with AppSet("inprocess") as apps:
        dem = apps.get("dem")
        crit_scene = dict(scene, engines=dict(scene["engines"], dt=1.0))
        with pytest.raises(InstabilityError, match="critical"):
            dem.initialize(scene=crit_scene)


def test_nan_in_an_app_stops_the_run_naming_app_step_and_cause(resting, tmp_path):
    scene, _ = resting
    with AppSet("inprocess") as apps:
        wf = coupled(apps, scene, STIFF, "staggered", 20, out_dir=tmp_path, output_every=2)
        for _ in range(4):
            wf.step()
        apps.local[1].setField(Field("external_force", np.array([[np.nan, 0.0, 0.0]]), indices=np.array([0])))
        with pytest.raises(CouplingFailed) as err:
            wf.run()
    msg = str(err.value)
    assert msg.startswith("dem failed at coupling step 5") and "non-finite" in msg
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert len(saved["rows"]) == 4 and saved["metrics"]["failure"] == msg
    assert len(list(tmp_path.glob("dem_0_*.vtu"))) == 2 and len(list(tmp_path.glob("fem*.vtu"))) == 2


@pytest.mark.parametrize("interface, facets", [(None, 240), ("top", 72), (TOP, 72)])
def test_interface_is_all_the_boundary_a_node_set_or_a_box(resting, interface, facets):
    """The (6, 6, 2) hex8 block: 2 x (2 x 36 + 4 x 12) boundary triangles, 72 of them on the top face; only
    the interface nodes cross the wire (49 on the top face; 7 x 7 x 3 - 5 x 5 x 1 = 122 on the whole boundary)."""
    scene, _ = resting
    problem = block_problem(STIFF)
    problem["sets"]["top"] = {"box": [[-1, -1, 0.04 - 1e-9], [1, 1, 1]]}   # interior nodes too: filtered
    with AppSet("inprocess") as apps:
        wf = SurfaceCoupling(apps.get("fem"), apps.get("dem"), interface=interface, substeps=10, progress=False)
        wf.initialize(fem_problem=problem, dem_scene=scene, steps=1)
        assert len(wf.tris) == facets
        assert len(wf.fem_ids) == (122 if interface is None else 49)
        with pytest.raises(InvalidInput, match="not in the FEM problem's sets"):
            SurfaceCoupling(apps.get("fem"), apps.get("dem"), interface="nope").initialize(
                fem_problem=problem, dem_scene=scene, steps=1)
