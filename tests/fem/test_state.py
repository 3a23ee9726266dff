"""The FEM app's ``state`` property: the explicit integrator's state (displacement and velocity increment)
and the given loads move into a fresh app initialised the same way, which continues bit for bit."""
from __future__ import annotations

import numpy as np

from apps.fem_app.app import FemApp
from mupif_lite import Field, Property, TimeStep
from mupif_lite.codec import decode, encode
from workflows.contact import two_bars


def step(app: FemApp, k: int, dt: float) -> None:
    f = np.array([[0.0, 0.0, -1.0 * np.sin(k)]])
    app.setField(Field("external_force", f, indices=np.array([5]), meta={"mode": "replace"}))
    app.solveStep(TimeStep(k, k * dt, dt))


PROBLEM = two_bars(length=0.5, cells=10, speed=1.0)


def app_after(steps: int) -> tuple[FemApp, float]:
    """A FEM app on the two-bar problem advanced ``steps`` loaded steps at half the critical step."""
    app = FemApp()
    app.initialize(problem=PROBLEM)
    dt = 0.5 * app.getCriticalTimeStep()
    for k in range(1, steps + 1):
        step(app, k, dt)
    return app, dt


def test_explicit_fem_state_round_trip_is_bitwise():
    a, dt = app_after(20)
    tree = decode(encode(a.getProperty("state", 0.0))).value
    b = FemApp()
    b.initialize(problem=PROBLEM)
    b.setProperty(Property("state", tree))
    # the velocity between steps needs the force the integrator holds (found missing by the resume test)
    assert a.getProperty("kinetic_energy", 0.0).value == b.getProperty("kinetic_energy", 0.0).value
    for k in range(21, 41):
        step(a, k, dt)
        step(b, k, dt)
    for q in ("displacement", "velocity", "stress"):
        assert np.array_equal(a.getField(q, 0.0).values, b.getField(q, 0.0).values), q
    assert a.getProperty("kinetic_energy", 0.0).value == b.getProperty("kinetic_energy", 0.0).value


def test_in_memory_snapshot_is_the_same_tree_and_rolls_back():
    a, dt = app_after(5)
    a.setProperty(Property("state_action", "snapshot"))
    u5 = np.array(a.getField("displacement", 0.0).values)
    step(a, 6, dt)
    u6 = np.array(a.getField("displacement", 0.0).values)
    a.setProperty(Property("state_action", "restore"))
    assert np.array_equal(a.getField("displacement", 0.0).values, u5)
    step(a, 6, dt)
    assert np.array_equal(a.getField("displacement", 0.0).values, u6)
