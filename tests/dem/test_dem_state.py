"""The DEM app's ``state`` property (builtin engine): getProperty('state') in one app, setProperty into a
FRESH app initialised the same way, and both continue bit for bit (the same tree the in-memory
state_action snapshot keeps). Known answer: the uninterrupted run itself, compared exactly."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app.app import DemApp
from mupif_lite import Field, Property, TimeStep
from mupif_lite.codec import decode, encode
from mupif_lite.errors import InvalidInput
from workflows.demo import sphere_cloud


def settling_scene(n: int = 300) -> dict:
    """Spheres falling in two layers onto a facet floor between walls: sphere-sphere, wall and facet
    contacts with friction history, a moving facet (the node target), an external force."""
    centres, radii = sphere_cloud(n, 0.004, 0.006)
    nodes = np.array([[0, 0, 0.04], [0.2, 0, 0.04], [0.2, 0.2, 0.04], [0, 0.2, 0.04]], float)
    return {"materials": [{"type": "FrictMat", "young": 1e6, "poisson": 0.3, "friction_angle": 0.5, "density": 2600.0}],
            "spheres": {"center": centres, "radius": radii},
            "facets": {"nodes": nodes, "triangles": np.array([[0, 1, 2], [0, 2, 3]])},
            "walls": [{"axis": a, "position": p} for a in (0, 1) for p in (0.0, 0.2)],
            "engines": {"gravity": (0.0, 0.0, -9.81), "damping": 0.4}}


def drive(app: DemApp, k: int) -> None:
    """Coupling step k: the facet floor moves a little, one sphere is pushed, 20 DEM steps."""
    dt = 20 * float(app.getProperty("time_step", 0.0).value)
    nodes = np.asarray(app.getField("facet_node_position", 0.0).values) + [0, 0, -1e-6]
    app.setField(Field("facet_node_position", nodes))
    app.setField(Field("external_force", np.array([[0.0, 0.0, -1e-3]]), indices=np.array([3])))
    app.solveStep(TimeStep(k, k * dt, dt))


def outputs(app: DemApp) -> list[np.ndarray]:
    return [np.asarray(app.getField(q, 0.0).values) for q in
            ("particle_position", "particle_velocity", "particle_force", "facet_node_force", "contact_force")]


def test_builtin_state_goes_through_the_wire_into_a_fresh_app_and_continues_bit_for_bit():
    scene = settling_scene()
    a = DemApp()
    a.initialize(scene=scene)
    for k in range(1, 101):
        drive(a, k)
    tree = decode(encode(a.getProperty("state", 0.0)))       # what a checkpoint carries: the codec's types only
    assert isinstance(tree.value, dict)
    b = DemApp()
    b.initialize(scene=scene)
    b.setProperty(Property("state", tree.value))
    for k in range(101, 131):
        drive(a, k)
        drive(b, k)
    assert len(outputs(a)[-1]) > 100                           # real sphere-sphere contacts
    for x, y in zip(outputs(a), outputs(b)):
        assert np.array_equal(x, y)                            # bitwise, not approximately
    assert a.getProperty("kinetic_energy", 0.0).value == b.getProperty("kinetic_energy", 0.0).value


def test_state_is_declared_and_a_state_of_another_scene_is_refused():
    a = DemApp()
    a.initialize(scene=settling_scene())
    md = a.getMetadata()
    assert "state" in md.names("properties_out") and "state" in md.names("properties_in")
    other = settling_scene()
    other["spheres"] = {"center": other["spheres"]["center"][:10], "radius": other["spheres"]["radius"][:10]}
    b = DemApp()
    b.initialize(scene=other)
    with pytest.raises(InvalidInput, match=r"not of this scene: pos \(300, 3\) \(this scene: \(10, 3\)\)"):
        b.setProperty(Property("state", a.getProperty("state", 0.0).value))
    with pytest.raises(InvalidInput, match="expected the tree"):
        b.setProperty(Property("state", "snapshot"))
