"""Work ahead (apps/fem_app/step_window.py ``ahead``, CentralDifference.prepare_increment): the product
with K formed after a reply and used by the next step gives the same states, energies and records bit for
bit as the step forming it itself, whatever happened in between (forces on a few rows, the whole force,
a new dt, a restored state)."""
from __future__ import annotations

import numpy as np
import pytest
from .test_force_rows import DT, clamped_bar
from .test_step_window import app_with_window

from apps.fem_app.app import FemApp
from apps.fem_app.solvers import CentralDifference
from mupif_lite import Field, InvalidInput, Property, TimeStep


def integrators(damping: float) -> tuple[CentralDifference, CentralDifference]:
    app = FemApp()
    app.initialize(problem=clamped_bar())
    m = app.model
    v0 = app.problem.initial_velocity.ravel()
    return tuple(CentralDifference(m.stiffness, m.lumped_mass, m.fixed_dofs, DT, damping, np.zeros(m.n_dofs), v0)
                 for _ in range(2))


@pytest.mark.parametrize("damping", [0.0, 0.5])
def test_an_increment_formed_ahead_steps_as_the_one_formed_in_the_step_bit_for_bit(damping):
    ahead, ref = integrators(damping)
    rng = np.random.default_rng(7)
    load = rng.standard_normal(ahead.n)
    ahead.set_force(load)
    ref.set_force(load)
    used = 0
    for n in range(60):
        if n % 4:                                     # formed ahead, then some events before the step
            ahead.prepare_increment()
            used += 1
        rows = []                                     # forces on a few rows (a contact's), twice sometimes
        for _ in range(1 + n % 2 if n % 3 == 0 else 0):
            dofs = rng.choice(ahead.n, size=int(rng.integers(1, 7)), replace=False)
            rows.append((dofs, rng.standard_normal(len(dofs))))
        for cd in (ahead, ref):
            for dofs, values in rows:
                cd.set_force_rows(dofs, values)
            if n == 21:
                cd.set_force(load * 0.5)             # the whole force: the ahead product is dropped
            if n == 41:
                cd.set_dt(0.8 * DT)                  # a new step: dropped too
        ahead.step()
        ref.step()
        assert ahead.u.tobytes() == ref.u.tobytes(), f"step {n}"
        assert ahead.w.tobytes() == ref.w.tobytes()
    assert ahead.increments_ahead == used - 2 and ref.increments_ahead == 0   # steps 21 and 41 formed their own
    assert np.abs(ahead.u).max() > 1e-6


def windowed_run(ahead: bool, work_ahead: bool, restore_at: int | None = None):
    """Ten windowed solveSteps of the two blocks with the energy monitor on, a contact-like force on a few
    rows before each; ``work_ahead``: the server's call after every reply; ``restore_at``: a snapshot taken
    after that step is restored (a resume) after the work ahead."""
    app = app_with_window(steps=3, ahead=ahead)
    rng = np.random.default_rng(5)
    records, snap = [], None
    for n in range(10):
        rows = rng.choice(app.model.n_nodes, size=3, replace=False)
        app.setField(Field("external_force", rng.standard_normal((3, 3)), indices=rows, meta={"mode": "replace"}))
        app.solveStep(TimeStep(3 * n + 1, (3 * n + 1) * 1e-3, 1e-3))
        records.append(app.getProperty("step_records", 0.0).value)
        if n == restore_at:
            snap = app.getProperty("state", 0.0).value
        if work_ahead:
            app.work_ahead()
        if snap is not None and n == restore_at:
            app.setProperty(Property("state", snap))
    return app, records


@pytest.mark.parametrize("restore_at", [None, 4])
def test_windowed_steps_with_work_ahead_record_the_states_and_energies_of_steps_without_it(restore_at):
    ours_app, ours = windowed_run(True, True, restore_at)
    ref_app, ref = windowed_run(False, False, restore_at)
    assert ours_app.u.tobytes() == ref_app.u.tobytes()
    for a, b in zip(ours, ref, strict=True):
        assert a["position"].tobytes() == b["position"].tobytes()
        assert np.array_equal(a["energy"], b["energy"], equal_nan=True)
        assert a["mean_displacement"]["b"].tobytes() == b["mean_displacement"]["b"].tobytes()
    # used at every solveStep after a work ahead; a restored state has a new integrator (its count starts
    # again) and drops the product formed before it: 4 of the 5 steps after it
    assert ours[-1]["increments_ahead"] == (4 if restore_at is not None else 9) and ref[-1]["increments_ahead"] == 0
    assert ours_app.compute_time > 0


def test_work_ahead_is_done_only_when_asked_and_a_bad_ahead_is_refused():
    app, _ = windowed_run(ahead=False, work_ahead=True)
    assert app.getProperty("step_records", 0.0).value["increments_ahead"] == 0
    with pytest.raises(InvalidInput, match="ahead must be a bool"):
        app.setProperty(Property("step_window", {"ahead": "yes"}))
    app.setProperty(Property("step_window", {"ahead": True, "rest_step": 33}))     # the app still takes a good spec
    app.solveStep(TimeStep(31, 0.031, 1e-3))                      # a window of 3 ends at the rest step 33
    assert not app.window.armed and not app.work_ahead()
    app.solveStep(TimeStep(34, 0.034, 1e-3))
    assert app.window.armed
    with pytest.raises(InvalidInput, match="rest_step must be a step number"):
        app.setProperty(Property("step_window", {"rest_step": 3.5}))
