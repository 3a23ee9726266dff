"""Mesh, Field, Property, TimeStep and the quantity registry: validation and identities."""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite import Field, InvalidInput, Location, Mesh, Property, TimeStep, UnknownQuantity, quantity, register_quantity


def _square() -> Mesh:
    return Mesh(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float), [("tri3", [[0, 1, 2], [0, 2, 3]])])


def test_mesh_normalises_points_and_cell_names():
    mesh = _square()
    assert mesh.points.shape == (4, 3) and (mesh.points[:, 2] == 0).all()
    assert mesh.cells[0][0] == "triangle" and mesh.cells[0][1].dtype == np.int64
    assert mesh.n_points == 4 and mesh.n_cells == 2


def test_content_hash_depends_on_content_only():
    a, b = _square(), _square()
    assert a is not b and a.content_hash == b.content_hash
    moved = Mesh(a.points + [0, 0, 1e-12], a.cells)
    assert moved.content_hash != a.content_hash
    renumbered = Mesh(a.points, [("triangle", a.cells[0][1][:, [1, 2, 0]])])
    assert renumbered.content_hash != a.content_hash


@pytest.mark.parametrize("points, cells, message", [
    (np.zeros((4, 4)), [], r"Mesh.points: expected shape \(n, 3\)"),
    (np.zeros((4, 3)), [("wedge", [[0, 1, 2, 3, 0, 1]])], "'wedge' not supported"),
    (np.zeros((4, 3)), [("tetra", [[0, 1, 2]])], r"tetra connectivity must have shape \(m, 4\)"),
    (np.zeros((4, 3)), [("tetra", [[0, 1, 2, 4]])], r"nodes outside 0..3"),
])
def test_bad_meshes_are_rejected_naming_the_problem(points, cells, message):
    with pytest.raises(InvalidInput, match=message):
        Mesh(points, cells)


def test_mesh_meshio_round_trip():
    meshio = pytest.importorskip("meshio")
    mesh = _square()
    back = Mesh.from_meshio(mesh.to_meshio())
    assert back.content_hash == mesh.content_hash
    with_lines = meshio.Mesh(mesh.points, [("line", np.array([[0, 1]])), ("triangle", mesh.cells[0][1])])
    assert Mesh.from_meshio(with_lines).content_hash == mesh.content_hash  # unsupported blocks are dropped


def test_field_checks_component_shapes_and_indices():
    Field("stress", np.zeros((5, 6)), Location.GAUSS)
    with pytest.raises(InvalidInput, match=r"'displacement': a vector quantity needs values of shape \(rows, 3\)"):
        Field("displacement", np.zeros((5, 2)))
    with pytest.raises(InvalidInput, match=r"indices must have shape \(2,\)"):
        Field("porosity", np.zeros(2), indices=[1, 2, 3])
    with pytest.raises(UnknownQuantity, match="unknown quantity id 'pressure'"):
        Field("pressure", np.zeros(2))
    f = Field("velocity", np.zeros((1, 3)), "particle")
    assert f.location is Location.PARTICLE and f.unit == "m/s"


def test_field_evaluate_needs_a_full_nodal_field_with_a_mesh():
    mesh = _square()
    with pytest.raises(InvalidInput, match="nodal field with a mesh"):
        Field("porosity", np.zeros(4)).evaluate(np.zeros((1, 3)))
    with pytest.raises(InvalidInput, match="not a subset"):
        Field("porosity", np.zeros(2), mesh=mesh, indices=[0, 1]).evaluate(np.zeros((1, 3)))
    assert Field("porosity", np.arange(4.0), mesh=mesh).evaluate(np.array([[0.5, 0.0, 0.0]]))[0] == pytest.approx(0.5)


def test_property_checks_shapes_and_converts_to_float():
    assert float(Property("kinetic_energy", 2.5)) == 2.5 and Property("kinetic_energy", 1.0).unit == "J"
    Property("rve_tangent", np.eye(6))
    Property("rve_tangent", np.zeros((3, 6, 6)))
    with pytest.raises(InvalidInput, match="rve_tangent"):
        Property("rve_tangent", np.zeros(6))


def test_timestep_arithmetic():
    ts = TimeStep(3, 1.5, 0.5, 10.0)
    assert ts.start_time == 1.0
    nxt = ts.next()
    assert (nxt.number, nxt.time, nxt.dt, nxt.targetTime) == (4, 2.0, 0.5, 10.0)
    assert ts.next(0.25).time == 1.75


def test_quantity_registry():
    assert quantity("stress").component_shape == (6,) and quantity("tangent").component_shape == (6, 6)
    q = register_quantity("test_core_pressure", "scalar", "Pa")
    assert register_quantity("test_core_pressure", "scalar", "Pa") is q  # idempotent
    with pytest.raises(InvalidInput, match="already registered as scalar"):
        register_quantity("test_core_pressure", "vector", "Pa")
    with pytest.raises(InvalidInput, match="kind 'matrix'"):
        register_quantity("test_core_other", "matrix", "1")


def test_quantities_is_a_read_only_snapshot_copied_per_registration_not_per_call():
    from mupif_lite import quantities
    before = quantities()
    assert before is quantities()                 # no copy per call (the old code copied the registry each time)
    with pytest.raises(TypeError):
        before["test_core_sneaky"] = before["stress"]   # read-only: a caller cannot change the registry
    assert "test_core_sneaky" not in quantities()
    q = register_quantity("test_core_snapshot", "scalar", "1")
    after = quantities()
    assert after["test_core_snapshot"] is q and "test_core_snapshot" not in before   # the old snapshot holds
    assert register_quantity("test_core_snapshot", "scalar", "1") is q and quantities() is after  # no new copy
    assert {k: v for k, v in after.items() if k != "test_core_snapshot"} == dict(before)
