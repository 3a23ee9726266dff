"""hex20 (20-node serendipity brick, VTK_QUADRATIC_HEXAHEDRON order) in Mesh: interpolation exact for every
field in the serendipity space (all quadratics, plus x^2 y etc.) on straight bricks and for linear fields on
curved ones; a point in a bulging face is found (search boxes from the triquadratic Bernstein net of the
equivalent hex27); spread conserves force and moment."""
import numpy as np
import pytest

from mupif_lite import InvalidInput, Mesh
from mupif_lite.shapes import HEX27_EDGES, HEX27_NODES, shape_functions, shape_gradients

NODES = HEX27_NODES[:20]


def brick(curve: float = 0.0) -> Mesh:
    pts = (NODES + 1.0) * [0.5, 0.75, 1.0]                   # a 1 x 1.5 x 2 box
    pts = pts.copy()
    top_edges = [8 + i for i, (a, b) in enumerate(HEX27_EDGES) if a >= 4 and b >= 4]
    pts[top_edges, 2] += curve                               # bulge the four edges of the top face upwards
    return Mesh(pts, [("hex20", np.arange(20)[None, :])])


def test_node_order_is_vtk_quadratic_hexahedron():
    for k, (a, b) in enumerate(HEX27_EDGES):
        np.testing.assert_array_equal(NODES[8 + k], (NODES[a] + NODES[b]) / 2)


def test_serendipity_space_is_reproduced():
    xi = np.random.default_rng(0).uniform(-1, 1, (40, 3))
    n = shape_functions("hexahedron20", xi)
    x, y, z = NODES.T
    for f in (lambda x, y, z: 1 + x - 2 * y + z, lambda x, y, z: x * x - y * z + 3 * z * z,
              lambda x, y, z: x * x * y - x * y * z + y * z * z):      # cubic serendipity terms included
        np.testing.assert_allclose(n @ f(x, y, z), f(*xi.T), atol=1e-14)
    with pytest.raises(AssertionError):                                  # x^2 y^2 is not in it
        np.testing.assert_allclose(n @ (x * x * y * y), xi[:, 0] ** 2 * xi[:, 1] ** 2, atol=1e-6)


def test_gradients_of_a_quadratic_are_exact():
    xi = np.random.default_rng(1).uniform(-1, 1, (30, 3))
    x, y, z = NODES.T
    g = np.einsum("pk,k->p", shape_gradients("hexahedron20", xi)[:, :, 0], x * x * y + z * z)
    np.testing.assert_allclose(g, 2 * xi[:, 0] * xi[:, 1], atol=1e-13)


def test_quadratic_field_is_exact_on_a_straight_brick():
    mesh = brick()
    f = lambda p: 1 + p[:, 0] ** 2 - 2 * p[:, 1] * p[:, 2] + 0.5 * p[:, 2] ** 2  # noqa: E731
    pts = np.random.default_rng(2).uniform([0, 0, 0], [1, 1.5, 2], (200, 3))
    np.testing.assert_allclose(mesh.evaluate(f(mesh.points), pts), f(pts), rtol=1e-12, atol=1e-12)


def test_linear_field_exact_and_point_in_the_bulge_found_on_a_curved_brick():
    mesh = brick(curve=0.3)
    lin = lambda x: 2 - x[:, 0] + 4 * x[:, 1] + 0.5 * x[:, 2]  # noqa: E731
    # at the top face's centre each of the four raised mid-edge nodes weighs 1/2: z = 2 + 4 * 0.5 * 0.3 = 2.6,
    # above every node (the highest is 2.3): only the Bernstein-net search box contains (0.5, 0.75, 2.5)
    inside = np.array([[0.5, 0.75, 2.5], [0.3, 0.4, 1.0]])
    np.testing.assert_allclose(mesh.evaluate(lin(mesh.points), inside), lin(inside), atol=1e-12)
    with pytest.raises(InvalidInput):
        mesh.evaluate(lin(mesh.points), np.array([[0.5, 0.75, 2.7]]))


def test_spread_conserves_force_and_moment():
    mesh = brick(curve=0.2)
    rng = np.random.default_rng(3)
    pts = rng.uniform([0.1, 0.1, 0.1], [0.9, 1.4, 1.9], (30, 3))
    forces = rng.normal(size=(30, 3))
    nodal = mesh.spread(pts, forces)
    np.testing.assert_allclose(nodal.sum(axis=0), forces.sum(axis=0), atol=1e-12)
    np.testing.assert_allclose(np.cross(mesh.points, nodal).sum(axis=0), np.cross(pts, forces).sum(axis=0), atol=1e-12)


def test_fem_displacement_field_of_a_hex20_mesh_interpolates():
    from apps.fem_app.app import FemApp
    from apps.fem_app.bench import cantilever
    from mupif_lite import TimeStep
    app = FemApp()
    app.initialize(problem=cantilever("hexahedron20", 1))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    field = app.getField("displacement", 1.0)
    assert field.mesh is not None and field.mesh.cells[0][0] == "hexahedron20"
    tip = field.mesh.evaluate(field.values, np.array([[10.0, 0.5, 0.5]]))
    assert 0.039 < tip[0, 2] < 0.0401                           # against 0.040040 (1 element through depth)
