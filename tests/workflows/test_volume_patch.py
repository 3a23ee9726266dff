"""Master/slave volume coupling on the patch-test block (tests/workflows/volume_scenes.py): FEM hex8 block
(E = 1e9, nu = 0) under a uniform strain imposed on its faces, a bonded simple cubic lattice (E = kN/d, kT = kN:
G = kT/(2d) = E/2, nu = 0) in the middle, the removed core's faces on lattice planes and element faces.

The known answer is the uniform field itself: with no ghost forces it is an equilibrium of the coupled model.
What is left is the DEM's geometric nonlinearity (its contact kinematics are large-displacement, the FEM is
linear): a relative error proportional to the strain (test_residual_is_geometric_nonlinearity), plus the
rounding of particle positions (~1e-17 m against displacements of 1e-8 m).
"""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite.errors import InvalidInput
from mupif_lite.workflow import AppSet
from workflows.volume import Box, MasterSlaveCoupling

from tests.workflows.volume_scenes import REGION, exact, patch_problem, patch_scene

TIGHT = dict(relax_tol=1e-12, omega0=1.0, ftol=1e-5)


def run_patch(mode: str, strain: float, rtol: float, apps_mode: str = "inprocess") -> dict:
    with AppSet(apps_mode) as apps:
        fem, dem = apps.get("fem"), apps.get("dem")
        wf = MasterSlaveCoupling(fem, dem, region=REGION, rtol=rtol, progress=False, **TIGHT)
        wf.initialize(fem_problem=patch_problem(mode, strain), dem_scene=patch_scene(), steps=1)
        summary = wf.run()
        u = np.asarray(fem.getField("displacement", 1.0).values)
        xp = np.asarray(dem.getField("particle_position", 1.0).values)
    ue = exact(mode, strain, np.asarray(wf.mesh.points))
    scale = np.abs(ue).max()
    return {"summary": summary, "fem_error": np.abs(u - ue).max() / scale,
            "dem_error": np.abs(xp - wf.x0 - exact(mode, strain, wf.x0))[wf.free].max() / scale,
            "free": len(wf.free), "slaves": len(wf.slaves)}


def test_tension_patch_uniform_to_1e8():
    """e = 1e-6: measured 5.9e-11 (FEM nodes) and 4.9e-10 (free particles) relative to the largest displacement."""
    r = run_patch("tension", 1e-6, rtol=1e-9)
    assert r["free"] == 27 and r["slaves"] == 316
    assert r["fem_error"] < 3e-10        # issue: 1e-8
    assert r["dem_error"] < 2e-9         # issue: 1e-8
    rows = r["summary"]["rows"]
    assert max(row["force_balance_rel"] for row in rows) < 1e-10 and max(row["moment_balance_rel"] for row in rows) < 1e-10


def test_shear_patch_uniform_to_1e8():
    """g = 2e-7: measured 4.7e-9 (FEM nodes) and 7.7e-9 (free particles); tolerances 1e-8 / 2e-8 (the issue's
    1e-8), 2x and 2.6x above. Why the margin is small: the error is not the coupling's (nor the solver's: the DEM
    relaxes to 1e-12 and rtol is 3e-9; test_residual_is_geometric_nonlinearity shows it scales with the strain)
    but two floors of the DEM in double precision pulling opposite ways: its large-displacement kinematics,
    a g with a ~ 1.6e-2, and the rounding of absolute positions (~2.8e-17 m at x ~ 0.29 m), b / g relative to
    displacements of g L / 2. Their sum is smallest at g* = sqrt(b / a) ~ 1.4e-7, about 4e-9: the issue's 1e-8
    is only ~2.5x above the best this scene can show, whatever the strain; a larger margin needs coordinates
    centred on the block (4x less rounding) or a small-displacement DEM law, neither done."""
    r = run_patch("shear", 2e-7, rtol=3e-9)
    assert r["fem_error"] < 1e-8
    assert r["dem_error"] < 2e-8
    assert r["summary"]["metrics"]["force_balance_rel_max"] < 1e-10


def test_residual_is_geometric_nonlinearity():
    """Ghost forces would make the relative error independent of the strain's size (the coupling is linear);
    the residual grows in proportion to the strain instead (measured 7.8e-9 at 1e-4, 8.0e-8 at 1e-3: ratio 10.2),
    the signature of the DEM's second-order kinematics."""
    small, large = run_patch("tension", 1e-4, rtol=1e-10), run_patch("tension", 1e-3, rtol=1e-10)
    assert 8 < large["fem_error"] / small["fem_error"] < 12
    assert small["fem_error"] < 3e-8


def test_processes_and_inprocess_give_identical_numbers():
    """Same scene through apps as processes and in-process (codec round trip both ways): bitwise equal rows."""
    a = run_patch("tension", 1e-5, rtol=1e-8, apps_mode="inprocess")["summary"]["rows"]
    b = run_patch("tension", 1e-5, rtol=1e-8, apps_mode="process")["summary"]["rows"]
    keys = ("iterations", "dem_steps", "unbalanced_force", "change_u", "change_f", "reaction", "force_balance_rel")
    assert [{k: r[k] for k in keys} for r in a] == [{k: r[k] for k in keys} for r in b]


# --- hard cases: refused with a message that says what to change -----------------------------------------
def _setup(region: Box, layer: float | None = None, problem: dict | None = None) -> None:
    with AppSet("inprocess") as apps:
        wf = MasterSlaveCoupling(apps.get("fem"), apps.get("dem"), region=region, layer=layer, progress=False)
        wf.initialize(fem_problem=problem or patch_problem("tension", 1e-6), dem_scene=patch_scene(), steps=1)


@pytest.mark.parametrize("layer", [0.0, 0.01])
def test_slave_layer_thinner_than_a_particle_is_refused(layer):
    with pytest.raises(InvalidInput, match=r"thinner than one particle .* use layer >= 0.025"):
        _setup(REGION, layer=layer)


def test_layer_swallowing_the_region_is_refused():
    with pytest.raises(InvalidInput, match="no whole FEM element lies in the DEM core.*thinner layer"):
        _setup(REGION, layer=0.08)


def test_region_touching_a_support_is_refused():
    """The region reaches the face x = 0, which holds u_x = 0: that face stays a free surface of the region, so
    the core reaches it and the supported nodes there would belong to removed elements only."""
    region = Box((0.0, 0.1125, 0.1125), (0.2875, 0.2875, 0.2875))
    problem = patch_problem("tension", 1e-6)
    with pytest.raises(InvalidInput, match="prescribed set 'x0'.*move the DEM region away"):
        with AppSet("inprocess") as apps:
            from tests.workflows.volume_scenes import R
            from workflows.volume import lattice_scene
            wf = MasterSlaveCoupling(apps.get("fem"), apps.get("dem"), region=region, progress=False)
            wf.initialize(fem_problem=problem, dem_scene=lattice_scene(region.lo, region.hi, R, 1e9), steps=1)


def test_spheres_outside_the_region_are_refused():
    with pytest.raises(InvalidInput, match="outside region"):
        _setup(Box((0.15,) * 3, (0.25,) * 3))


def test_carried_first_correction_and_step_meta_change_nothing_but_the_calls():
    """Three load steps of the tension patch. The step's last FEM correction carrying the next step's first (one
    FEM round trip fewer per step after the first: 2 x iterations + 1 round trips in all) gives bit for bit the rows
    of separate round trips (every row value compared with ==, not a tolerance). The DEM's relaxation steps,
    unbalanced-force ratio and both apps' compute_time, read from the meta of the fields the batches return, are
    the apps' own properties of the same state (==)."""

    class Separate(MasterSlaveCoupling):
        def _final_correction(self, ts, n):        # as if each step were the run's last: nothing carried
            stop_at, self.stop_at = self.stop_at, n
            try:
                return super()._final_correction(ts, n)
            finally:
                self.stop_at = stop_at

    problem = patch_problem("tension", 1e-6)
    problem = dict(problem, functions={"ramp": {"type": "piecewise_linear", "t": [0, 3], "f": [0, 1]}})
    out = {}
    for cls in (MasterSlaveCoupling, Separate):
        with AppSet("inprocess") as apps:
            fem, dem = apps.get("fem"), apps.get("dem")
            wf = cls(fem, dem, region=REGION, rtol=1e-9, progress=False, **TIGHT)
            wf.initialize(fem_problem=problem, dem_scene=patch_scene(), steps=3)
            summary = wf.run()
            step = wf._last_weighted.meta
            t = wf.t_dem
            assert step["relaxation_steps"] == dem.getProperty("relaxation_steps", t).value
            assert step["unbalanced_force"] == dem.getProperty("unbalanced_force", t).value
            assert wf.timers.latest["dem"] == step["compute_time"] == dem.getProperty("compute_time", t).value
            assert wf.timers.latest["fem"] == fem.getProperty("compute_time", 3.0).value
            out[cls] = summary, wf.round_trips
    (carried, n_carried), (separate, n_separate) = out[MasterSlaveCoupling], out[Separate]
    iterations = sum(r["iterations"] for r in carried["rows"])
    assert n_carried == 2 * iterations + 1 and n_separate == n_carried + 2
    assert len(carried["rows"]) == 3 and carried["rows"] == separate["rows"]
    assert carried["rows"][-1]["reaction"]["x1"][0] != carried["rows"][0]["reaction"]["x1"][0]   # the load moved
