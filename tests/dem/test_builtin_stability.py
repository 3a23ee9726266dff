"""The builtin engine refuses an unstable time step and stops with the cause on NaN / blow-up."""
from __future__ import annotations

import math

import numpy as np
import pytest

from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.scene import Engines, Material, Scene, Spheres
from mupif_lite.errors import InstabilityError

R, E, RHO = 0.01, 1e7, 2600.0


def _two(dt=None, centers=((0, 0, 0), (0.03, 0, 0)), vel=None):
    return BuiltinBackend(Scene(materials=[Material(young=E, density=RHO)], spheres=Spheres(centers, [R, R], velocity=vel),
                                engines=Engines(dt=dt)))


def test_time_step_above_critical_is_refused_with_stable_value():
    pwave = R * math.sqrt(RHO / E)
    b = _two()
    assert b.critical_time_step() == pytest.approx(pwave)
    assert b.dt == pytest.approx(0.5 * pwave)
    with pytest.raises(InstabilityError, match=f"{pwave:.6g}"):
        b.set_dt(1.5 * pwave)
    with pytest.raises(InstabilityError, match="critical"):
        _two(dt=2 * pwave)


def test_coincident_centres_nan_is_caught_with_cause():
    b = _two(centers=((0, 0, 0), (0, 0, 0)))
    with pytest.raises(InstabilityError, match=r"step 0: spheres \d and \d have coincident centres"):
        b.step(10)


def test_velocity_blow_up_is_caught_with_body():
    b = _two(vel=[[0, 0, 0], [1e3, 0, 0]])
    with pytest.raises(InstabilityError, match="sphere 1 moves"):
        b.step(10)


def test_non_finite_external_force_is_caught():
    b = _two()
    b.set_external_forces(np.array([0]), np.array([[np.nan, 0, 0]]))
    with pytest.raises(InstabilityError, match="non-finite force .* on sphere 0"):
        b.step(3)
