"""Reference shape functions: Kronecker property, partition of unity, reproduction, gradients."""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite import InvalidInput
from mupif_lite.shapes import (REFERENCE_CELLS, is_inside, reference_nodes, reference_violation, shape_functions,
                               shape_gradients)

from .meshgen import random_reference_points

CELL_TYPES = list(REFERENCE_CELLS)


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_kronecker_and_partition_of_unity(cell_type):
    nodes = reference_nodes(cell_type)
    np.testing.assert_allclose(shape_functions(cell_type, nodes), np.eye(len(nodes)), atol=1e-15)
    xi = random_reference_points(cell_type, 50, np.random.default_rng(0), margin=0.0)
    np.testing.assert_allclose(shape_functions(cell_type, xi).sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(shape_gradients(cell_type, xi).sum(axis=1), 0.0, atol=1e-14)


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_reference_coordinates_are_reproduced(cell_type):
    """sum_k N_k(xi) xi_k = xi: the isoparametric map of the reference cell is the identity."""
    nodes = reference_nodes(cell_type)
    xi = random_reference_points(cell_type, 50, np.random.default_rng(1), margin=0.0)
    np.testing.assert_allclose(shape_functions(cell_type, xi) @ nodes, xi, atol=1e-15)
    grad = np.einsum("pka,kb->pab", shape_gradients(cell_type, xi), nodes)
    np.testing.assert_allclose(grad, np.broadcast_to(np.eye(nodes.shape[1]), grad.shape), atol=1e-14)


def test_tet10_reproduces_quadratics_in_reference_coordinates():
    nodes = reference_nodes("tetra10")
    xi = random_reference_points("tetra10", 50, np.random.default_rng(2), margin=0.0)
    f = lambda p: p[:, 0] * p[:, 1] - 2 * p[:, 2] ** 2 + p[:, 0] + 1  # noqa: E731
    np.testing.assert_allclose(shape_functions("tetra10", xi) @ f(nodes), f(xi), atol=1e-14)


def test_tet10_node_order_is_vtk_quadratic_tetra():
    nodes = reference_nodes("tetra10")
    v = nodes[:4]
    for k, (a, b) in enumerate([(0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3)]):
        np.testing.assert_array_equal(nodes[4 + k], (v[a] + v[b]) / 2)


def test_hexahedron_node_order_is_vtk():
    np.testing.assert_array_equal(reference_nodes("hexahedron")[[0, 1, 2, 3, 4, 6]],
                                  [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, 1, 1]])


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_gradients_match_central_differences(cell_type):
    """Central differences with h = 1e-6 are accurate to ~h^2 * N''' + eps / h ~ 1e-10; tolerance 1e-8."""
    xi = random_reference_points(cell_type, 20, np.random.default_rng(3))
    h = 1e-6
    d = xi.shape[1]
    numeric = np.stack([(shape_functions(cell_type, xi + h * e) - shape_functions(cell_type, xi - h * e)) / (2 * h)
                        for e in np.eye(d)], axis=-1)
    np.testing.assert_allclose(shape_gradients(cell_type, xi), numeric, atol=1e-8)


def test_inside_test_and_violation():
    xi = np.array([[0.2, 0.2, 0.2], [0.5, 0.5, 0.0], [0.5, 0.5, 1e-10], [-1e-3, 0.1, 0.1]])
    np.testing.assert_allclose(reference_violation("tetra", xi), [0, 0, 1e-10, 1e-3], atol=1e-16)
    np.testing.assert_array_equal(is_inside("tetra", xi, tol=1e-9), [True, True, True, False])
    cube = np.array([[1.0, -1.0, 0.0], [1.0 + 2e-9, 0, 0], [0.0, 0.0, -1.5]])
    np.testing.assert_array_equal(is_inside("hex8", cube, tol=1e-9), [True, False, False])


def test_bad_cell_type_and_shape_are_rejected():
    with pytest.raises(InvalidInput, match="wedge"):
        shape_functions("wedge", np.zeros((1, 3)))
    with pytest.raises(InvalidInput, match=r"shape \(p, 2\)"):
        shape_functions("quad", np.zeros((4, 3)))
