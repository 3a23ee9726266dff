"""FemApp fields and properties: surface, Gauss layout, energies, metadata, errors."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.bench import cantilever
from mupif_lite import Field, InvalidInput, TimeStep, UnknownQuantity
from mupif_lite.codec import decode, encode


@pytest.fixture(scope="module")
def solved():
    app = FemApp()
    app.initialize(problem=cantilever("hexahedron", 2))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    return app


@pytest.mark.parametrize("element", ["hexahedron", "tetra", "tetra10", "hexahedron27"])
def test_surface_triangles_are_closed_outward_and_mapped_to_fem_nodes(element):
    app = FemApp()
    app.initialize(problem=cantilever(element, 1))
    s = app.getField("position", 0.0, objectID="surface")
    tris = s.mesh.cells[0][1]
    x = s.mesh.points
    assert np.allclose(x, app.problem.points[s.indices])  # undeformed: positions of those FEM nodes
    # divergence theorem: sum over outward triangles of (x . n) A / 3 = volume (10 x 1 x 1)
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b - a, c - a)).sum() / 6.0
    assert np.isclose(vol, 10.0, rtol=1e-12)
    # closed: every edge is shared by exactly two triangles
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)


def test_surface_follows_the_displacement(solved):
    s = solved.getField("position", 1.0, objectID="surface")
    assert np.allclose(s.values, solved.problem.points[s.indices] + solved.u.reshape(-1, 3)[s.indices])
    back = decode(encode(s))  # crosses the wire with its mesh and indices
    assert np.array_equal(back.indices, s.indices) and np.array_equal(back.mesh.cells[0][1], s.mesh.cells[0][1])


def test_gauss_fields_are_cell_major_and_energy_is_half_the_work(solved):
    m = solved.model
    pos = solved.getField("gauss_position", 1.0).values
    g = m.geoms[0]
    assert pos.shape == (g.conn.shape[0] * 8, 3)
    # row = cell * 8 + q: the 8 points of cell 0 are inside its bounding box
    box = solved.problem.points[g.conn[0]]
    assert np.all((pos[:8] > box.min(axis=0)) & (pos[:8] < box.max(axis=0)))
    stress, strain = solved.getField("stress", 1.0), solved.getField("strain", 1.0)
    assert stress.location.value == "gauss" and strain.values.shape == (len(pos), 6)
    f = m.load(1.0)
    energy = solved.getProperty("strain_energy", 1.0).value
    # Clapeyron: U = W/2 for a linear elastic body under fixed supports
    assert np.isclose(energy, 0.5 * f @ solved.u, rtol=1e-12)
    assert np.isclose(energy, 0.5 * np.einsum("gi,gi,g->", stress.values, strain.values, m.gauss_weights), rtol=1e-12)
    assert solved.getProperty("kinetic_energy", 1.0).value == 0.0
    ns = solved.getField("nodal_stress", 1.0).values
    # a +z tip load bends the beam upwards (w'' > 0): sigma_xx = -E z w'' is compressive at the top of
    # the clamp; beam theory gives -M c / I = -10 * 0.5 * 12 = -60 at the fibre, the averaged nodal value is lower
    top_clamp = np.flatnonzero((solved.problem.points[:, 0] == 0) & (solved.problem.points[:, 2] == 1))
    assert np.all(ns[top_clamp, 0] < 0) and np.all(ns[top_clamp, 0] > -60)


def test_metadata_and_clear_errors(solved):
    meta = solved.getMetadata()
    assert {"displacement", "strain", "stress", "position", "reaction_force"} <= set(meta.names("fields_out"))
    assert {"external_force", "prescribed_displacement", "stress", "tangent"} <= set(meta.names("fields_in"))
    assert {"kinetic_energy", "strain_energy", "critical_time_step"} <= set(meta.names("properties_out"))
    assert meta.extra["cell_types"] == ["hexahedron"] and meta.extra["gauss_per_cell"] == [8]
    with pytest.raises(UnknownQuantity, match="external_force"):
        solved.setField(Field("velocity", np.zeros((1, 3)), indices=[0]))
    with pytest.raises(InvalidInput, match="meta mode"):
        solved.setField(Field("external_force", np.zeros((1, 3)), indices=[0], meta={"mode": "sum"}))
    with pytest.raises(InvalidInput, match="needs"):
        solved.setField(Field("external_force", np.zeros((3, 3))))
    with pytest.raises(InvalidInput, match="objectID"):
        solved.getField("displacement", 1.0, objectID="nowhere")
    with pytest.raises(InvalidInput, match="exactly one"):
        FemApp().initialize()
    # static analysis with zero density: no critical step
    assert solved.getCriticalTimeStep() == float("inf")


def test_reinitialize_replaces_the_whole_state():
    app = FemApp()
    app.initialize(problem=cantilever("hexahedron", 1))
    first = app.getField("position", 0.0, objectID="surface")
    app.initialize(problem=cantilever("tetra10", 1))
    second = app.getField("position", 0.0, objectID="surface")
    assert second.indices.max() >= app.model.n_nodes - 100 > first.indices.max()
    assert app.getField("displacement", 0.0).mesh.cells[0][0] == "tetra10"
