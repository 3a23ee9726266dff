"""Three-point bending (seed §4.2) with master/slave volume coupling, the --quick variant (5 load steps to the
full 1e-2 m deflection; same mesh and packing as the default run). Known answers: the same beam without DEM
(same mesh, same run) and Timoshenko beam theory; the lattice's E and nu measured through the DEM app against
their design values (E = kN / d, nu = 0)."""
from __future__ import annotations

import pytest

from apps.dem_app.yade_backend.env import yade_missing_reason
from workflows.scenes import three_point_bending as tpb


@pytest.fixture(scope="module")
def quick():
    return tpb.run(quick=True, mode="inprocess", progress=False)


def test_midspan_force_against_fem_alone_and_theory(quick):
    m = quick["metrics"]
    # measured 3.2e-5: the lattice's E equals the beam's and its G too (kT = kN / (1 + nu)); only nu differs
    # (0 against 0.2) over 0.4 m of a 6 m span
    assert m["force_error_vs_fem"] < 3e-4          # issue: 5 %
    # measured 3.83 % (FEM alone) / 3.83 % (coupled): hex8 with 6 elements over the depth is stiffer than the
    # beam (parasitic shear); the coupling adds nothing to that
    assert m["fem_alone_error_vs_theory"] < 0.05 and m["force_error_vs_theory"] < 0.05
    assert m["midspan_force"] == pytest.approx(m["midspan_force_fem_alone"], rel=3e-4)


def test_packing_measured_modulus(quick):
    m = quick["metrics"]
    assert m["packing_E"] == pytest.approx(tpb.YOUNG, rel=1e-6)       # measured exact to 1e-9
    assert abs(m["packing_nu"]) < 1e-6                                 # measured 2.3e-11


def test_force_and_moment_balance_every_step(quick):
    rows = quick["rows"]
    assert len(rows) == tpb.QUICK_STEPS
    assert max(r["force_balance_rel"] for r in rows) < 1e-10          # measured 2.7e-16
    assert max(r["moment_balance_rel"] for r in rows) < 1e-10
    forces = [r["midspan_force"] for r in rows]                       # linear: proportional to the deflection
    assert forces[-1] / forces[0] == pytest.approx(tpb.QUICK_STEPS, rel=1e-3)


@pytest.mark.slow
def test_arlequin_midspan_force_against_fem_alone():
    """--method arlequin --quick: measured 0.41 % above the FEM alone (the zone is the top element layer of the box,
    alpha_DEM 0.47: there the lattice's nu = 0 and the weighted hex8 share the load); issue: 5 %."""
    m = tpb.run(quick=True, mode="inprocess", method="arlequin", progress=False)["metrics"]
    assert m["force_error_vs_fem"] < 0.02
    assert m["force_balance_rel"] < 1e-10
    assert m["bridging_elements"] == 12


@pytest.mark.slow
def test_arlequin_penalty_midspan_force_against_fem_alone():
    """--method arlequin --tie penalty --quick (kappa = 100 kN): measured 1.45 % below the FEM alone (1.43 % at
    1000 kN; the strong tie: 0.41 % above, which the penalty tie reproduces, +0.411 %, when the 112 bonds from free
    particles that cross the core's faces weigh 1 instead of their alpha share: README); issue: 5 % (3.4x above)."""
    m = tpb.run(quick=True, mode="inprocess", method="arlequin", tie="penalty", progress=False)["metrics"]
    assert m["force_error_vs_fem"] < 0.05
    assert m["force_balance_rel"] < 1e-10 and m["moment_balance_rel_max"] < 1e-10


@pytest.mark.slow
def test_arlequin_penalty_processes_and_inprocess_give_identical_numbers():
    """The penalty tie through apps as processes and in-process (codec round trip both ways), one load step of the
    beam: bitwise equal rows. As processes it first failed at setup: the workflow sends bond_weight,
    tie_stiffness and tie_target_position, quantities only the DEM app's process had registered."""
    keys = ("iterations", "dem_steps", "unbalanced_force", "change_u", "change_f", "reaction", "force_balance_rel",
            "moment_balance_rel", "tie_gap_max", "midspan_force")
    rows = [tpb.run(steps=1, mode=mode, method="arlequin", tie="penalty", progress=False)["rows"]
            for mode in ("inprocess", "process")]
    assert [{k: r[k] for k in keys} for r in rows[0]] == [{k: r[k] for k in keys} for r in rows[1]]


@pytest.mark.slow
@pytest.mark.skipif(yade_missing_reason() is not None, reason=f"YADE not installed: {yade_missing_reason()}")
def test_yade_backend_midspan_force_matches_builtin(quick):
    """Master/slave --quick with the DEM app under YADE (apps as processes, a fresh process as the bench does):
    measured 1.1e-9 and 4.7e-7 from the builtin engine in two runs (145811.80 vs 145811.73 N), packing E 4e10 and
    nu 3e-10 there too; issue: 2 %. What varies is where the coupling iterations stop (rtol 1e-5), not the engines."""
    from workflows.scenes.three_point_bending_bench import run_row
    yade = run_row({"method": "master-slave", "radius": tpb.RADIUS, "dem_backend": "yade"}, tpb.QUICK_STEPS, False)
    assert yade["midspan_force"] == pytest.approx(quick["metrics"]["midspan_force"], rel=3e-6)
    assert yade["packing_E"] == pytest.approx(tpb.YOUNG, rel=1e-6)
    assert yade["force_balance_rel"] < 1e-10
