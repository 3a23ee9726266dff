"""Batched assembly against scikit-fem and against exact integrals."""
from __future__ import annotations

import meshio
import numpy as np
import pytest
import skfem
import skfem.io
from skfem.models.elasticity import lame_parameters, linear_elasticity

from apps.fem_app import assembly
from apps.fem_app.elements import ELEMENT_TYPES, element_type
from apps.fem_app.meshes import box_mesh
from apps.fem_app.model import FemModel
from apps.fem_app.problem import problem_from_dict
from mupif_lite.voigt import isotropic_stiffness

E, NU = 1e5, 0.3


@pytest.mark.parametrize("element", ["hexahedron", "tetra"])
def test_stiffness_equals_skfem_generic_assembly(element):
    points, conn = box_mesh(element, (2.0, 1.0, 1.0), (4, 2, 2))
    g = assembly.block_geometry(points, conn, element_type(element))
    # the B-matrix path (used for Gauss-point tangents) with scipy's COO summation ...
    k_b = assembly.scatter_matrix([g.dofs], [assembly.element_stiffness(g, isotropic_stiffness(E, NU))], 3 * len(points))
    # ... and the isotropic fast path with the node-block pattern (the model's elastic K)
    k = FemModel(problem_from_dict({"mesh": {"points": points, "cells": [(element, conn)]},
                                    "materials": {"m": {"young": E, "poisson": NU}}})).stiffness
    assert abs(k - k_b).max() < 1e-12 * abs(k).max()
    mesh = skfem.io.from_meshio(meshio.Mesh(points, [(element, conn)]))
    elem = skfem.ElementHex1() if element == "hexahedron" else skfem.ElementTetP1()
    basis = skfem.Basis(mesh, skfem.ElementVector(elem), intorder=3 if element == "hexahedron" else 2)
    ks = skfem.asm(linear_elasticity(*lame_parameters(E, NU)), basis)
    # skfem numbers vector DOFs node-major like we do (checked: nodal_dofs[:, i] = 3i, 3i+1, 3i+2)
    assert np.array_equal(basis.nodal_dofs[:, 1], [3, 4, 5])
    # same integrals, different summation order: equal to round-off (anchors measured 5e-16)
    assert abs(k - ks).max() < 1e-12 * abs(ks).max()


def test_tangent_assembly_with_per_gauss_point_tangents():
    points, conn = box_mesh("tetra10", (1.0, 1.0, 1.0), (1, 1, 1))
    model = FemModel(problem_from_dict({"mesh": {"points": points, "cells": [("tetra10", conn)]},
                                        "materials": {"m": {"young": E, "poisson": NU}}}))
    rng = np.random.default_rng(3)
    a = rng.standard_normal((model.n_gauss_total, 6, 6))
    tangent = np.einsum("gij,gkj->gik", a, a)  # symmetric positive, different at every Gauss point
    k = model.assemble(tangent)
    u = rng.standard_normal(model.n_dofs)
    eps = model.gauss_strain(u)
    # u.K.u = sum_gp w eps.D_gp.eps: the tangent of each point is used at that point only
    energy = np.einsum("g,gi,gij,gj->", model.gauss_weights, eps, tangent, eps)
    assert np.isclose(u @ (k @ u), energy, rtol=1e-12)


@pytest.mark.parametrize("element", sorted(ELEMENT_TYPES))
def test_internal_force_and_energy_of_a_quadratic_field(element):
    points, conn = box_mesh(element, (2.0, 1.0, 1.5), (2, 2, 2))
    model = FemModel(problem_from_dict({"mesh": {"points": points, "cells": [(element, conn)]},
                                        "materials": {"m": {"young": E, "poisson": NU, "density": 3.0}}}))
    x, y, z = points.T
    u = np.stack([1e-3 * x * y, -2e-3 * z * z + 1e-3 * x, 5e-4 * x * z], axis=1).ravel()
    k = model.stiffness
    fint = model.internal_force(model.elastic_stress(model.gauss_strain(u)))
    # internal force from Gauss-point stresses is B^T D B u: equal to K u to round-off
    assert np.abs(fint - k @ u).max() < 1e-12 * np.abs(k @ u).max()
    assert abs((k - k.T)).max() < 1e-12 * abs(k).max()
    # total lumped mass = rho V, every entry positive (HRZ)
    mass = model.lumped_mass
    assert np.all(mass > 0) and np.isclose(mass.sum() / 3, 3.0 * 3.0, rtol=1e-13)


@pytest.mark.parametrize("element", sorted(ELEMENT_TYPES))
def test_body_and_surface_loads_integrate_to_their_resultants(element):
    points, conn = box_mesh(element, (2.0, 1.0, 1.5), (2, 1, 3))
    problem = problem_from_dict({
        "mesh": {"points": points, "cells": [(element, conn)]},
        "materials": {"m": {"young": E, "poisson": NU, "density": 2.0}},
        "sets": {"top": {"box": [[-1, -1, 1.5], [3, 3, 2]]}},
        "functions": {"half": {"type": "constant", "value": 0.5}},
        "loads": [{"type": "body", "acceleration": [0, 0, -10.0]},
                  {"type": "surface", "set": "top", "traction": [1.0, 0, 3.0], "function": "half"}]})
    f = FemModel(problem).load(0.0).reshape(-1, 3).sum(axis=0)
    # body: rho g V = 2 * -10 * 3 ; surface: 0.5 * t * A with A = 2 (exact for straight faces)
    assert np.allclose(f, [0.5 * 1.0 * 2.0, 0.0, -60.0 + 0.5 * 3.0 * 2.0], rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("element,skfem_element,intorder", [("tetra10", skfem.ElementTetP2(), 2),
                                                            ("hexahedron27", skfem.ElementHex2(), 4)])
def test_quadratic_elements_match_skfem_on_a_quadratic_field(element, skfem_element, intorder):
    points, conn = box_mesh(element, (2.0, 1.0, 1.5), (2, 2, 1))
    model = FemModel(problem_from_dict({"mesh": {"points": points, "cells": [(element, conn)]},
                                        "materials": {"m": {"young": E, "poisson": NU}}}))

    def field(x):
        return np.stack([1e-3 * x[0] * x[1] + 2e-3 * x[2] ** 2, -1e-3 * x[0] ** 2 + 1e-3 * x[1] * x[2],
                         5e-4 * x[0] * x[2] + 1e-4 * x[1] ** 2])

    u = field(points.T).T.ravel()
    # skfem reads the meshio cells with its own node permutation: a wrong node order of ours would give a
    # different (twisted) geometry there, so equal energies check the VTK order as well as K
    mesh = skfem.io.from_meshio(meshio.Mesh(points, [(element, conn)]))
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem_element), intorder=intorder)
    ks = skfem.asm(linear_elasticity(*lame_parameters(E, NU)), basis)
    us = field(basis.doflocs)[np.arange(basis.N) % 3, np.arange(basis.N)]  # vector DOFs interleaved x, y, z
    assert np.isclose(u @ (model.stiffness @ u), us @ (ks @ us), rtol=1e-12)
