"""An external force on a few nodes updates only their rows of the explicit integrator's force
(apps/fem_app/app.py, CentralDifference.set_force_rows), and the load vector is rebuilt only when a time
function's value changed (FemModel.load): the same states as the whole vector set every step."""
from __future__ import annotations

import numpy as np

from apps.fem_app.app import FemApp
from apps.fem_app.meshes import box_mesh
from apps.fem_app.solvers import CentralDifference
from mupif_lite import Field, TimeStep

DT = 2e-4


def clamped_bar(functions: dict | None = None, load_function: str | None = None) -> dict:
    points, cells = box_mesh("hexahedron", (2.0, 0.5, 0.5), (4, 1, 1))
    v0 = np.zeros_like(points)
    v0[:, 2] = -0.3
    load = {"type": "body", "acceleration": [0.0, 0.0, -10.0]}
    if load_function:
        load["function"] = load_function
    return {"mesh": {"points": points, "cells": [("hexahedron", cells)]},
            "materials": {"m": {"young": 1e5, "poisson": 0.25, "density": 10.0}},
            "sets": {"clamp": {"box": [[-1, -1, -1], [1e-9, 2, 2]]}}, "bcs": [{"set": "clamp"}],
            "loads": [load], "functions": functions or {},
            "analysis": {"type": "explicit", "dt": DT, "damping": 0.5}, "initial": {"velocity": v0}}


def test_contact_like_forces_on_changing_nodes_step_as_the_whole_force_vector_bit_for_bit(monkeypatch):
    row_updates = []
    original = CentralDifference.set_force_rows
    monkeypatch.setattr(CentralDifference, "set_force_rows",
                        lambda self, dofs, values: (row_updates.append(len(dofs)), original(self, dofs, values)))
    app = FemApp()
    app.initialize(problem=clamped_bar())
    m = app.model
    n_nodes = m.n_nodes
    # the reference: the integrator given the whole vector load + F every step (numpy builds F on its own)
    ref = CentralDifference(m.stiffness, m.lumped_mass, m.fixed_dofs, DT, 0.5, np.zeros(m.n_dofs),
                            app.problem.initial_velocity.ravel())
    rng = np.random.default_rng(3)
    applied = np.zeros((n_nodes, 3))
    plan = []
    for n in range(1, 41):           # replace on 0-4 random nodes (empty steps too), an "add" now and then
        rows = rng.choice(n_nodes, size=int(rng.integers(0, 5)), replace=False)
        if n % 2:                    # sorted rows (as a contact's): one addition per row, not np.add.at
            rows = np.sort(rows)
        if n % 5 == 0 and len(rows):  # a node given twice: both add up
            rows = np.r_[rows, rows[:1]]
        plan.append(("add" if n % 7 == 0 else "replace", rows, rng.standard_normal((len(rows), 3))))
    for n, (mode, rows, values) in enumerate(plan, start=1):
        if len(rows) or n % 3 == 0:
            app.setField(Field("external_force", values, indices=rows, meta={"mode": mode}))
            if mode == "replace":
                applied[:] = 0.0
            np.add.at(applied, rows, values)
        app.solveStep(TimeStep(n, n * DT, DT))
        ref.set_force(m.load((n - 1) * DT) + applied.ravel())
        ref.step()
        assert app.u.tobytes() == ref.u.tobytes(), f"step {n}"
        assert app._explicit._force.tobytes() == ref._force.tobytes()
        assert app._last_force.tobytes() == ref._force.tobytes()    # the state a checkpoint writes
    assert np.abs(applied).sum() > 0 and np.abs(app.u).max() > 0
    # the rows path ran, on the old and the new rows (a row may be listed twice)
    assert len(row_updates) >= 25 and max(row_updates) <= 3 * 10


def test_the_load_vector_is_rebuilt_only_when_its_time_function_changed():
    const = FemApp()
    const.initialize(problem=clamped_bar())
    a, b = const.model.load(0.0), const.model.load(5.0)
    assert a is b and not a.flags.writeable             # constant loads: one read-only vector
    ramp = FemApp()
    ramp.initialize(problem=clamped_bar({"ramp": {"type": "piecewise_linear", "t": [0, 1], "f": [0, 2]}}, "ramp"))
    whole = const.model.load(0.0)
    for t in (0.25, 0.25, 0.5, 1.0):
        assert np.array_equal(ramp.model.load(t), 2 * t * whole)
    assert ramp.model.load(0.5) is not ramp.model.load(1.0)
