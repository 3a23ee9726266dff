"""Reference elements and the constant-strain patch test on every element type."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.elements import ELEMENT_TYPES, HEX8, TET4
from apps.fem_app.meshes import box_hex8, box_hex20, box_hex27, hex_to_tet4, tet4_to_tet10
from mupif_lite import Field, TimeStep
from mupif_lite.voigt import isotropic_stiffness

ALL = sorted(ELEMENT_TYPES)


@pytest.mark.parametrize("name", ALL)
def test_shape_functions_interpolate_and_sum_to_one(name):
    et = ELEMENT_TYPES[name]
    # Kronecker property at the nodes and partition of unity: exact up to round-off
    assert np.allclose(et.shape(et.node_coords), np.eye(et.n_nodes), atol=1e-14)
    xi = np.random.default_rng(1).uniform(0, 0.25, (7, 3))  # inside every reference element
    assert np.allclose(et.shape(xi).sum(axis=1), 1.0, atol=1e-14)
    assert np.allclose(et.dshape(xi).sum(axis=1), 0.0, atol=1e-13)
    # derivatives against central differences (step 1e-6: truncation ~1e-12 for these polynomials)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (et.shape(xi + e) - et.shape(xi - e)) / (2 * h)
        assert np.allclose(et.dshape(xi)[:, :, k], fd, atol=1e-8)


def test_oofem_gauss_order_and_natural_coordinates():
    # LSpace: first natural coordinate slowest, third fastest; node 1 at (-1,-1,1) (OOFEM_FORMAT.md)
    g = HEX8.gauss_points
    assert np.all(g[:4, 0] < 0) and np.all(g[4:, 0] > 0)
    assert np.all(g[0::2, 2] < 0) and np.all(g[1::2, 2] > 0)
    assert np.allclose(HEX8.node_coords[0], [-1, -1, 1])
    # LTRSpace: N1 = xi1, N4 = 1 - xi1 - xi2 - xi3; one point with weight = reference volume 1/6
    assert np.allclose(TET4.shape(np.array([[0.1, 0.2, 0.3]])), [[0.1, 0.2, 0.3, 0.4]])
    assert TET4.n_gauss == 1 and np.isclose(TET4.gauss_weights.sum(), 1 / 6)


def distorted_box(element: str, seed: int = 0):
    """A 2x2x2 box whose interior vertex is moved off-centre (a non-affine patch for hex8 / hex27); hex20:
    every interior node (the shared corner and the mid-edge nodes) moved, so the edges curve."""
    if element == "hexahedron27":
        points, conn = box_hex27((1.0, 1.2, 0.8), (2, 2, 2))
        inner = np.flatnonzero(np.all(np.isclose(points, [0.5, 0.6, 0.4]), axis=1))
        points[inner] += [0.07, -0.05, 0.04]  # the shared corner node only: its edges curve (isoparametric)
        return points, conn
    if element == "hexahedron20":
        points, conn = box_hex20((1.0, 1.2, 0.8), (2, 2, 2))
        interior = np.all((points > 1e-9) & (points < np.array([1.0, 1.2, 0.8]) - 1e-9), axis=1)
        points[interior] += np.random.default_rng(seed).uniform(-0.06, 0.06, (interior.sum(), 3))
        return points, conn
    points, hexes = box_hex8((1.0, 1.2, 0.8), (2, 2, 2))
    interior = np.flatnonzero(np.all((points > 1e-9) & (points < np.array([1.0, 1.2, 0.8]) - 1e-9), axis=1))
    points[interior] += np.random.default_rng(seed).uniform(-0.12, 0.12, (len(interior), 3))
    if element == "hexahedron":
        return points, hexes
    tets = hex_to_tet4(points, hexes)
    if element == "tetra":
        return points, tets
    return tet4_to_tet10(points, tets)


@pytest.mark.parametrize("element", ALL + ["hexahedron-bbar"])
def test_constant_strain_patch_is_exact(element):
    bbar = element == "hexahedron-bbar"
    element = "hexahedron" if bbar else element
    points, conn = distorted_box(element)
    eps0 = np.array([1e-3, -2e-3, 5e-4, 3e-4, -1e-3, 2e-3])  # Voigt, engineering shear
    grad = np.array([[eps0[0], eps0[5] / 2, eps0[4] / 2], [eps0[5] / 2, eps0[1], eps0[3] / 2],
                     [eps0[4] / 2, eps0[3] / 2, eps0[2]]])
    exact = points @ grad.T
    app = FemApp()
    app.initialize(problem={"mesh": {"points": points, "cells": [(element, conn)]}, "bbar": bbar,
                            "materials": {"m": {"young": 210.0, "poisson": 0.3}}})
    lo, hi = points.min(axis=0), points.max(axis=0)
    boundary = np.flatnonzero(np.any((np.abs(points - lo) < 1e-9) | (np.abs(points - hi) < 1e-9), axis=1))
    app.setField(Field("prescribed_displacement", exact[boundary], indices=boundary))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    u = app.getField("displacement", 1.0).values
    strain = app.getField("strain", 1.0).values
    stress = app.getField("stress", 1.0).values
    # the patch test: a linear field is in every element's space, so the FE answer is exact to round-off
    interior = np.setdiff1d(np.arange(len(points)), boundary)
    assert len(interior) >= 1
    assert np.abs(u - exact).max() < 1e-10 * np.abs(exact).max() + 1e-15
    assert np.abs(strain - eps0).max() < 1e-10
    assert np.abs(stress - isotropic_stiffness(210.0, 0.3) @ eps0).max() < 1e-10 * 210.0
