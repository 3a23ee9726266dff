"""The FEM app as a separate process behind the Zenoh proxy (mupif_lite.launch)."""
from __future__ import annotations

import os

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.meshes import box_mesh
from mupif_lite import Field, InstabilityError, TimeStep, UnknownQuantity

from mupif_lite import launch as launch_mod

E, LENGTH, N = 2.0e5, 4.0, 3


def axial_bar() -> tuple[dict, np.ndarray, np.ndarray]:
    """A 4 x 1 x 1 bar, nu = 0, clamped at x = 0, and the consistent nodal forces of a tip traction 1."""
    points, conn = box_mesh("hexahedron", (LENGTH, 1.0, 1.0), (4, N, N))
    desc = {"mesh": {"points": points, "cells": [("hexahedron", conn)]},
            "materials": {"m": {"young": E, "poisson": 0.0, "density": 1.0}},
            "sets": {"clamp": {"box": [[-1, -1, -1], [0, 2, 2]]}},
            "bcs": [{"set": "clamp"}]}
    tip = np.flatnonzero(np.isclose(points[:, 0], LENGTH))
    # bilinear face: corner / edge / interior node weights 1/4, 1/2, 1 of a cell area (1/N)^2
    on_edge = np.isclose(points[tip, 1] % 1.0, 0) | np.isclose(points[tip, 1], 1.0)
    on_edge2 = np.isclose(points[tip, 2] % 1.0, 0) | np.isclose(points[tip, 2], 1.0)
    weight = (0.5 ** on_edge) * (0.5 ** on_edge2) / N ** 2
    forces = np.zeros((len(tip), 3))
    forces[:, 0] = weight
    return desc, tip, forces


def test_fem_process_solves_like_the_in_process_app(tmp_path):
    desc, tip, forces = axial_bar()
    assert np.isclose(forces[:, 0].sum(), 1.0)
    local = FemApp()
    local.initialize(problem=desc)
    local.setField(Field("external_force", forces, indices=tip))
    local.solveStep(TimeStep(1, 1.0, 1.0))
    expected = local.getField("displacement", 1.0).values

    # a per-call timeout: a wedged transport fails the test instead of waiting for the 1 h solveStep default
    with launch_mod.launch("fem", name=f"fem-test-{os.getpid()}", run_dir=tmp_path, timeout=120.0) as fem:
        fem.initialize(problem=desc)
        fem.setField(Field("external_force", forces, indices=tip, meta={"mode": "replace"}))
        fem.solveStep(TimeStep(1, 1.0, 1.0))
        u = fem.getField("displacement", 1.0)
        surface = fem.getField("position", 1.0, objectID="surface")
        energy = fem.getProperty("strain_energy", 1.0).value
        meta = fem.getMetadata()
        # a second load case: 'add' doubles the force; the kept factor re-solves
        fem.setField(Field("external_force", forces, indices=tip, meta={"mode": "add"}))
        fem.solveStep(TimeStep(2, 2.0, 1.0))
        u2 = fem.getField("displacement", 2.0).values
        with pytest.raises(UnknownQuantity, match="accepts: external_force"):
            fem.setField(Field("velocity", np.zeros((1, 3)), indices=[0]))
        # an explicit problem in the same process, refused above the stable step
        fem.initialize(problem=dict(desc, analysis={"type": "explicit", "dt": 1.0}))
        dt_crit = fem.getCriticalTimeStep()
        with pytest.raises(InstabilityError, match="exceeds the stable time step"):
            fem.solveStep(TimeStep(1, 1.1 * dt_crit, 1.1 * dt_crit))

    # same code on both sides, same solver: equal to round-off
    assert np.abs(u.values - expected).max() < 1e-12 * np.abs(expected).max()
    # nu = 0 and consistent forces: uniaxial stress is exact, u_x = F x / (E A) at every node
    x = desc["mesh"]["points"][:, 0]
    assert np.allclose(u.values[:, 0], x / E, rtol=1e-10, atol=1e-16)
    assert np.allclose(u2[:, 0], 2 * x / E, rtol=1e-10, atol=1e-16)
    assert np.isclose(energy, 0.5 * LENGTH / E, rtol=1e-10)  # U = F^2 L / (2 E A)
    assert surface.mesh.cells[0][0] == "triangle" and surface.indices.max() < len(x)
    assert meta.extra["analysis"] == "linear_static" and np.isfinite(dt_crit)
