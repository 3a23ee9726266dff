"""Per-particle mass weights of the builtin DEM app (``mass_weight``, apps/dem_app/ties.py: the Arlequin kinetic
energy for explicit dynamics), against closed-form answers: a tied sphere's oscillation and critical step with a
weighted mass, the refusals, and the YADE backend's refusal."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app.app import DemApp
from apps.dem_app.yade_backend.env import yade_missing_reason
from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.field import Field, Location
from mupif_lite.timestep import TimeStep
from workflows.volume import lattice_scene

R, E = 0.01, 1e8
MASS = 2500.0 * 4 / 3 * np.pi * R ** 3
ONE = np.array([0])
KAPPA = 1e8         # N/m: sqrt(m / kappa) = 1.0e-5 s, below the sphere's P-wave step 3.5e-5 s


def _tied_sphere(weight: float, kappa: float, dt: float | None = None) -> DemApp:
    scene = lattice_scene((0, 0, 0), (2 * R, 2 * R, 2 * R), R, E, damping=0.0)    # one sphere, no bond
    if dt is not None:
        scene["engines"] = dict(scene["engines"], dt=dt, dt_safety=None)
    app = DemApp()
    app.initialize(scene=scene)
    app.setField(Field("tie_stiffness", np.array([kappa]), Location.PARTICLE, indices=ONE))
    app.setField(Field("mass_weight", np.array([weight]), Location.PARTICLE, indices=ONE))
    return app


@pytest.mark.parametrize("weight", [1.0, 0.25])
def test_weighted_mass_sets_the_tied_sphere_frequency(weight):
    """A sphere of mass w m on a spring kappa, released from rest a distance delta from its target: x(t) = delta
    (1 - cos(omega t)), omega = sqrt(kappa / (w m)). At t = pi / omega it is at 2 delta (the unweighted mass would
    put it back at 0 for w = 0.25); with dt = T / 400 the measured error is 1.3e-7 of 2 delta for both weights (the
    same omega dt): tolerance 1e-6. The critical step is sqrt(w m / kappa) to 1e-12 (no bond: the tie is the sphere's stiffness, and
    stiffer than the P-wave step's)."""
    kappa, delta = KAPPA, 1e-6
    omega = np.sqrt(kappa / (weight * MASS))
    steps = 200
    dt = np.pi / omega / steps
    app = _tied_sphere(weight, kappa, dt)
    assert abs(float(app.getProperty("critical_time_step", 0.0).value) / np.sqrt(weight * MASS / kappa) - 1) < 1e-12
    x0 = np.asarray(app.getField("particle_position", 0.0).values)[0]
    app.setField(Field("tie_target_position", (x0 + [delta, 0, 0])[None], Location.PARTICLE, indices=ONE))
    app.solveStep(TimeStep(1, steps * dt, steps * dt))
    x = np.asarray(app.getField("particle_position", 0.0).values)[0, 0] - x0[0]
    assert abs(x / (2 * delta) - 1) < 1e-6


def test_mass_weights_rescale_an_automatic_step_and_refuse_an_explicit_one_above_critical():
    app = _tied_sphere(1.0, KAPPA)
    dt1 = float(app.getProperty("time_step", 0.0).value)
    app.setField(Field("mass_weight", np.array([0.25]), Location.PARTICLE, indices=ONE))
    assert abs(float(app.getProperty("time_step", 0.0).value) / (0.5 * dt1) - 1) < 1e-12   # sqrt(0.25)
    app.setField(Field("mass_weight", np.array([1.0]), Location.PARTICLE, indices=ONE))   # replaces, not compounds
    assert abs(float(app.getProperty("time_step", 0.0).value) / dt1 - 1) < 1e-12
    crit = np.sqrt(MASS / KAPPA)
    with pytest.raises(InstabilityError, match="mass_weight: the critical step drops to .* use Engines.dt <="):
        _tied_sphere(0.25, KAPPA, dt=0.9 * crit)


def test_bad_mass_weight_is_refused():
    app = _tied_sphere(1.0, KAPPA)
    with pytest.raises(InvalidInput, match="mass_weight: expected 1 finite weights > 0.*make it a slave"):
        app.setField(Field("mass_weight", np.array([0.0]), Location.PARTICLE, indices=ONE))
    with pytest.raises(InvalidInput, match="mass_weight: sphere ids must be in 0..0"):
        app.setField(Field("mass_weight", np.array([1.0]), Location.PARTICLE, indices=np.array([3])))


@pytest.mark.skipif(yade_missing_reason() is not None, reason="YADE not installed")
def test_yade_backend_refuses_mass_weights_clearly(tmp_path):
    from mupif_lite import launch as launch_mod
    from apps.dem_app.yade_backend.env import ensure_yade_python
    with launch_mod.launch("dem", name="dem-yade-mass", args=["--backend", "yade"], run_dir=tmp_path,
                           python=ensure_yade_python()) as dem:
        dem.initialize(scene=lattice_scene((0, 0, 0), (4 * R, 2 * R, 2 * R), R, E))
        with pytest.raises(Exception, match="mass_weight: the yade DEM backend has no .*mass weights.*use backend 'builtin'"):
            dem.setField(Field("mass_weight", np.array([0.5]), Location.PARTICLE, indices=np.array([0])))
