"""The Arlequin penalty tie and bond energy weights of the builtin DEM app (apps/dem_app/ties.py), against
closed-form answers: two bonded spheres in series with a tie spring, the critical step with the tie's
stiffness, and the YADE backend's refusal."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app.app import DemApp
from apps.dem_app.yade_backend.env import yade_missing_reason
from mupif_lite.errors import InvalidInput
from mupif_lite.field import Field, Location
from mupif_lite.timestep import TimeStep
from workflows.volume import lattice_scene

R, E = 0.01, 1e8
KN = E * 2 * R          # lattice_scene: kN = young_modulus x d


def _pair_app(weight: float, kappa: float, delta: float) -> DemApp:
    """Sphere 0 held (slave at its place), sphere 1 bonded to it and tied toward x1 + delta (along x)."""
    app = DemApp()
    app.initialize(scene=lattice_scene((0, 0, 0), (4 * R, 2 * R, 2 * R), R, E), step_relax_tol=1e-12,
                   step_relax_chunk=200, step_relax_max=200_000)
    app.setField(Field("prescribed_displacement", np.zeros((1, 3)), Location.PARTICLE, indices=np.array([0])))
    if weight != 1.0:
        app.setField(Field("bond_weight", np.array([[1.0, 0.0, weight]]), Location.POINT))
    app.setField(Field("tie_stiffness", np.array([kappa]), Location.PARTICLE, indices=np.array([1])))
    x1 = np.asarray(app.getField("particle_position", 0.0).values)[1]
    app.setField(Field("tie_target_position", (x1 + [delta, 0, 0])[None], Location.PARTICLE, indices=np.array([1])))
    return app


@pytest.mark.parametrize("weight", [1.0, 0.25])
def test_tie_in_series_with_a_weighted_bond(weight):
    """Springs in series: u = kappa delta / (w kN + kappa); the tie force kappa (delta - u) equals the bond's
    w kN u. Measured (w = 1 / 0.25): u 2.9e-11 / 2.0e-11, tie force 1.1e-10 / 1.7e-10, energy 5.8e-11 / 3.4e-11
    relative (the Cundall relaxation's residual after its 200 000-step cap): tolerance 1e-9."""
    kappa, delta = 3.0 * KN, 1e-7
    app = _pair_app(weight, kappa, delta)
    dt = float(app.getProperty("time_step", 0.0).value)
    app.solveStep(TimeStep(1, 200 * dt, 200 * dt))
    x0 = lattice_scene((0, 0, 0), (4 * R, 2 * R, 2 * R), R, E)["spheres"]["center"][1, 0]
    u = np.asarray(app.getField("particle_position", 0.0).values)[1, 0] - x0
    expect = kappa * delta / (weight * KN + kappa)
    assert abs(u / expect - 1) < 1e-9
    tie = app.getField("tie_force", 0.0)
    assert list(tie.indices) == [1]
    assert abs(np.asarray(tie.values)[0, 0] / (weight * KN * expect) - 1) < 1e-9
    energy = float(app.getProperty("contact_energy", 0.0).value)
    assert abs(energy / (0.5 * weight * KN * expect ** 2) - 1) < 1e-9     # a w-weighted bond stores w k u^2 / 2


def test_tie_stiffness_enters_the_critical_step_and_rescales_dt():
    """Free sphere 1: axis stiffness kN (its bond, x) or kT = kN (y, z) plus kappa: critical step
    sqrt(m / (kN + kappa)) once below the P-wave step; the scene's dt_safety step follows the ratio."""
    app = DemApp()
    app.initialize(scene=lattice_scene((0, 0, 0), (4 * R, 2 * R, 2 * R), R, E))
    crit0 = float(app.getProperty("critical_time_step", 0.0).value)
    dt0 = float(app.getProperty("time_step", 0.0).value)
    mass = 2500.0 * 4 / 3 * np.pi * R ** 3
    kappa = 50 * KN
    app.setField(Field("tie_stiffness", np.array([kappa, kappa]), Location.PARTICLE, indices=np.array([0, 1])))
    crit = float(app.getProperty("critical_time_step", 0.0).value)
    assert abs(crit / np.sqrt(mass / (KN + kappa)) - 1) < 1e-12
    assert abs(float(app.getProperty("time_step", 0.0).value) / (dt0 * crit / crit0) - 1) < 1e-12


def test_bad_tie_input_is_refused():
    app = DemApp()
    app.initialize(scene=lattice_scene((0, 0, 0), (4 * R, 2 * R, 2 * R), R, E))
    with pytest.raises(InvalidInput, match="tie_stiffness: expected 1 finite values >= 0"):
        app.setField(Field("tie_stiffness", np.array([-1.0]), Location.PARTICLE, indices=np.array([0])))
    with pytest.raises(InvalidInput, match="tie_target_position: some ids have no tie"):
        app.setField(Field("tie_target_position", np.zeros((1, 3)), Location.PARTICLE, indices=np.array([0])))
    with pytest.raises(InvalidInput, match="bond_weight: 1 pairs are not bonded"):
        app.setField(Field("bond_weight", np.array([[0.0, 0.0, 0.5]]), Location.POINT))


@pytest.mark.skipif(yade_missing_reason() is not None, reason="YADE not installed")
def test_yade_backend_refuses_ties_clearly(tmp_path):
    from mupif_lite import launch as launch_mod
    from apps.dem_app.yade_backend.env import ensure_yade_python
    with launch_mod.launch("dem", name="dem-yade-ties", args=["--backend", "yade"], run_dir=tmp_path,
                           python=ensure_yade_python()) as dem:
        dem.initialize(scene=lattice_scene((0, 0, 0), (4 * R, 2 * R, 2 * R), R, E))
        with pytest.raises(Exception, match="yade DEM backend has no per-particle penalty ties.*use backend 'builtin'"):
            dem.setField(Field("tie_stiffness", np.array([1.0]), Location.PARTICLE, indices=np.array([0])))
