"""hex27 (triquadratic brick, VTK order) in Mesh: interpolation is exact for triquadratic fields on
straight-edged bricks and for linear fields on curved ones (isoparametric); spread conserves force and
moment (sum N_i x_i = x holds for any isoparametric cell); points on a bulging face are found (the search
boxes use the Bernstein control net, not the nodes)."""
import numpy as np
import pytest

from mupif_lite import InvalidInput, Mesh
from mupif_lite.shapes import HEX27_NODES, shape_functions


def brick(curve: float = 0.0) -> Mesh:
    pts = (HEX27_NODES + 1.0) * [0.5, 0.75, 1.0]          # a 1 x 1.5 x 2 box
    pts = pts.copy()
    pts[25, 2] += curve                                     # bulge the top face centre (z = +1 face)
    return Mesh(pts, [("hex27", np.arange(27)[None, :])])


def test_shape_functions_are_a_partition_of_unity_and_interpolate_nodes():
    n = shape_functions("hexahedron27", HEX27_NODES)
    np.testing.assert_allclose(n, np.eye(27), atol=1e-14)
    xi = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    np.testing.assert_allclose(shape_functions("hexahedron27", xi).sum(axis=1), 1.0, atol=1e-13)


def test_triquadratic_field_is_exact_on_a_straight_brick():
    mesh = brick()
    f = lambda x: 1 + x[:, 0] ** 2 - 2 * x[:, 1] * x[:, 2] + 3 * x[:, 0] ** 2 * x[:, 1] ** 2 * x[:, 2] ** 2
    pts = np.random.default_rng(1).uniform([0, 0, 0], [1, 1.5, 2], (200, 3))
    np.testing.assert_allclose(mesh.evaluate(f(mesh.points), pts), f(pts), rtol=1e-12, atol=1e-12)


def test_linear_field_exact_and_point_in_the_bulge_found_on_a_curved_brick():
    mesh = brick(curve=0.3)
    lin = lambda x: 2 - x[:, 0] + 4 * x[:, 1] + 0.5 * x[:, 2]
    inside = np.array([[0.5, 0.75, 2.25], [0.3, 0.4, 1.0]])   # the first lies above the nodes' z = 2 plane
    np.testing.assert_allclose(mesh.evaluate(lin(mesh.points), inside), lin(inside), atol=1e-12)
    with pytest.raises(InvalidInput):
        mesh.evaluate(lin(mesh.points), np.array([[0.5, 0.75, 2.4]]))


def test_spread_conserves_force_and_moment():
    mesh = brick(curve=0.2)
    rng = np.random.default_rng(2)
    pts = rng.uniform([0.1, 0.1, 0.1], [0.9, 1.4, 1.9], (30, 3))
    forces = rng.normal(size=(30, 3))
    nodal = mesh.spread(pts, forces)
    np.testing.assert_allclose(nodal.sum(axis=0), forces.sum(axis=0), atol=1e-12)
    np.testing.assert_allclose(np.cross(mesh.points, nodal).sum(axis=0), np.cross(pts, forces).sum(axis=0), atol=1e-12)
