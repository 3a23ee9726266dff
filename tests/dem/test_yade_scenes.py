"""The same scenes on the YADE backend and on the builtin engine, each against the analysis and side by side.

YADE runs in its own interpreter (Debian's python via the venv of apps.dem_app.yade_backend.env), so each
scene is run there as ``python -m apps.dem_app.yade_backend.checks <case>``; the builtin engine runs the
same function (apps/dem_app/yade_backend/checks.py) in this process. Skipped where YADE is not installed;
anything else that goes wrong (an import error of our modules, a NotImplementedError) fails.
"""
from __future__ import annotations

import functools

import pytest

from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.yade_backend import checks
from apps.dem_app.yade_backend.env import yade_missing_reason

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")


@functools.lru_cache(maxsize=None)
def yade(case: str, *args: str) -> dict:
    return checks.run_in_yade(case, *args)


def rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


# --- two-sphere collision -------------------------------------------------------------------------------
# dt = T/1500; the crossing times are interpolated, so the duration error is O((dt/T)^2); the Cundall damping
# switches factor on the mid-step velocity sign, an O(dt/T) = 7e-4 effect on duration and restitution.
@pytest.mark.parametrize("damping", [0.0, 0.2])
def test_yade_two_sphere_collision_matches_analysis(damping):
    r = yade("collision", "--damping", str(damping))
    assert rel(r["duration"], r["analytic_duration"]) < 1e-3
    assert rel(r["restitution"], r["analytic_restitution"]) < 1e-3
    assert abs(r["momentum"]) < 1e-12


@pytest.mark.parametrize("damping", [0.0, 0.2])
def test_yade_two_sphere_collision_same_as_builtin(damping):
    b = checks.run_collision(BuiltinBackend, damping)
    y = yade("collision", "--damping", str(damping))
    assert rel(b["duration"], b["analytic_duration"]) < 1e-3
    # same law, same integrator, two bodies (no chaos): the codes agree far below the discretisation error
    assert rel(b["duration"], y["duration"]) < 1e-5
    assert rel(b["restitution"], y["restitution"]) < 1e-5


# --- a sphere riding a moving facet ---------------------------------------------------------------------
# Starts at equilibrium and stays there: only round-off separates the result from the analysis.
def _check_facet(r: dict) -> None:
    for tag in ("vel", "pos"):
        assert rel(r[f"{tag}_overlap"], r["analytic_overlap"]) < 1e-4, tag
        assert rel(-r[f"{tag}_facet_force_z"], r["weight"]) < 1e-6, tag
        assert rel(r[f"{tag}_node_force_z"], r[f"{tag}_facet_force_z"]) < 1e-9, tag
        assert abs(r[f"{tag}_sphere_vz"] - r["facet_vz"]) < 1e-6, tag
        assert abs(r[f"{tag}_sphere_vx"] - r["facet_vx"]) < 1e-6, tag        # no spurious drag
        assert abs(r[f"{tag}_facet_force_x"]) < 1e-6 * r["weight"], tag


def test_yade_sphere_on_moving_facet_matches_analysis():
    _check_facet(yade("facet"))


def test_yade_sphere_on_moving_facet_same_as_builtin():
    b = checks.run_moving_facet(BuiltinBackend)
    _check_facet(b)
    y = yade("facet")
    assert rel(b["pos_sphere_z"], y["pos_sphere_z"]) < 1e-9


# A facet spinning in its plane drags a held sphere along the surface velocity at the contact point; with
# the facet's centre velocity alone (no spin) the direction would be off by 0.064 rad in this scene.
def _check_rotating(r: dict) -> None:
    assert rel(r["fn"], r["analytic_fn"]) < 1e-6
    assert rel(r["ft"], r["analytic_ft"]) < 1e-6
    assert r["direction_error"] < 1e-3          # the facet turns 2e-3 rad during the run


def test_yade_rotating_facet_friction_direction():
    _check_rotating(yade("rotating-facet"))


def test_yade_rotating_facet_same_as_builtin():
    b = checks.run_rotating_facet(BuiltinBackend)
    _check_rotating(b)
    y = yade("rotating-facet")
    assert abs(b["direction_error"] - y["direction_error"]) < 1e-4


# --- simple-cubic periodic RVE ----------------------------------------------------------------------------
# Affine deformation is exact for this lattice; what is left is the prestress (relative overlap 1e-4 gives
# geometric terms ~1e-4 of D11) and the strain path: 0.5 % is a wide margin that still catches a factor 2.
def _check_rve(r: dict) -> None:
    assert rel(r["D11"], r["analytic_D11"]) < 5e-3
    assert rel(r["D66"], r["analytic_D66"]) < 5e-3
    assert abs(r["D21"]) < 1e-3 * r["analytic_D11"] and abs(r["D16"]) < 1e-3 * r["analytic_D11"]
    assert rel(r["sigma0"], r["analytic_sigma0"]) < 1e-3          # compression negative (tension positive)


def test_yade_cubic_rve_stiffness_matches_analysis():
    _check_rve(yade("rve"))


def test_yade_cubic_rve_stiffness_same_as_builtin():
    b = checks.run_cubic_rve(BuiltinBackend)
    _check_rve(b)
    y = yade("rve")
    for k in ("D11", "D66", "sigma0"):
        assert rel(b[k], y[k]) < 1e-3, k


# --- loads: permanent external forces and slave displacements ----------------------------------------------
def _check_loads(r: dict) -> None:
    assert rel(r["v_after_force"], r["analytic_v"]) < 1e-9       # the force acts from the very first step
    assert rel(r["v_after_release"], r["v_after_force"]) < 1e-9  # and stops when set to zero
    assert rel(r["force_reported"], 0.2) < 1e-12
    assert r["slave_error"] < 1e-12 and r["slave_error_later"] < 1e-12


def test_yade_external_forces_and_slaves():
    _check_loads(yade("loads"))


def test_yade_external_forces_and_slaves_same_as_builtin():
    _check_loads(checks.run_loads(BuiltinBackend))


# --- YADE-only physics: cohesive bond, several scenes per process -------------------------------------------
def test_yade_cohesive_bond_strength():
    r = yade("bond")
    assert r["broken"]
    # the pull grows in 600 increments: the peak is within one increment of the strength
    assert r["analytic_strength"] - r["resolution"] <= r["peak_tension"] <= r["analytic_strength"] * (1 + 1e-9)


def test_yade_several_scenes_in_one_process():
    r = yade("farm")
    assert r["iterations"] == [3000, 3000, 3000]
    assert r["interleaved"] == pytest.approx(r["solo"], rel=1e-12)
    assert len(set(round(v, 6) for v in r["solo"])) == 3          # the three scenes really differ


def test_yade_cpm_bond_stiffness_and_crack_onset():
    """The seed's CpmMat through Ig2_Sphere_Sphere_ScGeom + Law2_ScGeom_CpmPhys_Cpm (the Dem3DofGeom classes
    of the paper are gone): elastic kN = E A / L0, linear up to eps_crack_onset, so the peak is E eps0 A."""
    r = yade("cpm")
    assert rel(r["kn"], r["analytic_kn"]) < 1e-6
    # the peak is sampled every `resolution` (in units of eps0) of stretch and lags one increment at most
    assert r["analytic_peak"] * (1 - r["resolution"]) <= r["peak"] <= r["analytic_peak"] * (1 + 1e-9)


def test_yade_refusals_name_the_problem():
    r = yade("refusals")
    assert r["dt_above_critical"].startswith("InstabilityError") and "critical step" in r["dt_above_critical"]
    assert r["set_dt_above_critical"].startswith("InstabilityError") and "use at most" in r["set_dt_above_critical"]
    assert r["no_facets"].startswith("InvalidInput") and "no facets" in r["no_facets"]
    assert r["no_cell"].startswith("NotImplementedError") and "periodic cell" in r["no_cell"]
    assert r["bad_ids"].startswith("InvalidInput") and "0..1" in r["bad_ids"]
