"""Several explicit steps in one solveStep (apps/fem_app/step_window.py): the same state as one solveStep
per step, the stop rule of the gap, the records, refused specs."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.meshes import box_mesh
from mupif_lite import InvalidInput, Property, TimeStep

DT = 1e-3


def two_blocks(speed: float = 2.0) -> dict:
    """A clamped block and a free block beside it, moving at ``speed`` along x (no load: rigid motion)."""
    pa, ca = box_mesh("hexahedron", (1.0, 1.0, 1.0), (2, 2, 2))
    pb, cb = box_mesh("hexahedron", (1.0, 1.0, 1.0), (2, 2, 2))
    pb = pb + [3.0, 0.0, 0.0]
    points = np.vstack([pa, pb])
    v0 = np.zeros_like(points)
    v0[len(pa):, 0] = speed
    return {"mesh": {"points": points, "cells": [("hexahedron", np.vstack([ca, cb + len(pa)]))]},
            "materials": {"m": {"young": 1e5, "poisson": 0.3, "density": 1.0}},
            "sets": {"clamp": {"box": [[-1, -1, -1], [1e-9, 2, 2]]}, "b": {"nodes": np.arange(len(pa), len(points))},
                     "a": {"nodes": np.arange(len(pa))}},
            "bcs": [{"set": "clamp"}], "loads": [{"type": "body", "acceleration": [0.0, 0.0, -1.0]}],
            "analysis": {"type": "explicit", "dt": DT}, "initial": {"velocity": v0}}


def app_with_window(**spec) -> FemApp:
    app = FemApp()
    app.initialize(problem=two_blocks())
    nodes = np.arange(app.model.n_nodes)
    app.setProperty(Property("step_window", {"watch": nodes, "watch_body": (nodes >= 27).astype(int),
                                             "record_sets": ["b"], "energy_every": 1, **spec}))
    return app


def test_a_window_of_steps_is_the_state_of_one_solvestep_per_step_bit_for_bit():
    one = app_with_window(steps=1)
    per_step = []
    for n in range(1, 26):
        one.solveStep(TimeStep(n, n * DT, DT))
        per_step.append(one.getProperty("step_records", 0.0).value)
    many = app_with_window(steps=25)
    many.solveStep(TimeStep(1, DT, DT))
    rec = many.getProperty("step_records", 0.0).value
    assert rec["steps"] == 25 and rec["stopped"] == "steps"
    assert np.array_equal(many.u, one.u) and many.step == one.step == 25
    assert np.array_equal(rec["energy"], np.vstack([r["energy"] for r in per_step]))
    assert np.array_equal(rec["mean_displacement"]["b"], np.vstack([r["mean_displacement"]["b"] for r in per_step]))
    assert np.array_equal(rec["previous_position"], per_step[-2]["position"])
    # the recorded energies are the app's own of that state (the kinetic one with the step's own increment)
    fresh = app_with_window(steps=1)
    fresh.solveStep(TimeStep(1, DT, DT))
    assert rec["energy"][1, 1] == fresh.getProperty("strain_energy", 0.0).value
    assert rec["energy"][1, 2] == fresh.getProperty("load_potential_energy", 0.0).value


def test_a_window_stops_at_the_first_state_the_watched_bodies_moved_the_gap():
    """Block b moves rigidly at 2 m/s (z falls by t^2 / 2 too), block a is clamped: the sum of the two bodies'
    largest moves is b's, |(2 t, 0, -t^2/2)|; the window of 1000 steps stops at the first step past 0.05 m."""
    app = app_with_window(steps=1000, gap=0.05)
    app.solveStep(TimeStep(1, DT, DT))
    rec = app.getProperty("step_records", 0.0).value
    t = DT * np.arange(1, 1000)
    expected = int(np.argmax(np.hypot(2.0 * t, 0.5 * t ** 2) >= 0.05)) + 1
    assert rec["stopped"] == "gap" and rec["steps"] == expected == 25
    assert app.step == 25 and app.time == pytest.approx(25 * DT, rel=1e-12)


def test_distances_are_numpys_row_norms_bit_for_bit():
    from apps.fem_app.step_window import distances
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal((5000, 3)), rng.standard_normal((5000, 3)) * rng.random((5000, 1))
    assert distances(a, b).tobytes() == np.sqrt(((a - b) ** 2).sum(axis=1)).tobytes()
    assert distances(a).tobytes() == np.sqrt((a * a).sum(axis=1)).tobytes()


def test_rows_give_those_positions_and_the_motion_of_all_nodes_and_all_rows_when_a_rebuild_is_due():
    """Block b moves at 2 m/s: with rows, the records hold only those rows and the motion of all nodes (the
    numbers the DEM's check takes); once b moved more than rebuild_moved since built, all rows, and built
    becomes those positions (the moves count from there)."""
    every = app_with_window(steps=1)
    nodes = np.arange(every.model.n_nodes)
    built = every.problem.points.copy()
    rows = np.array([0, 5, 30, 40])
    fewer = app_with_window(steps=1, rows=rows, rows_version=7, built=built, rebuild_moved=0.01, previous=False)
    full_at = []
    for n in range(1, 13):
        before = every.getProperty("step_records", 0.0).value.get("position", built) if n > 1 else built
        for app in (every, fewer):
            app.solveStep(TimeStep(n, n * DT, DT))
        x = every.getProperty("step_records", 0.0).value["position"]
        rec = fewer.getProperty("step_records", 0.0).value
        m = rec["motion"]
        step = np.sqrt(((x - before) ** 2).sum(axis=1))
        moved = np.sqrt(((x - built) ** 2).sum(axis=1))
        assert (m["worst"], m["step"], m["moved"], m["rows_version"]) == (int(np.argmax(step)), step.max(), moved.max(), 7)
        assert m["moved_body"].tolist() == [moved[nodes < 27].max(), moved[nodes >= 27].max()] and m["finite"]
        assert "previous_position" not in rec
        if m["full"]:
            assert moved.max() > 0.01 and np.array_equal(rec["position"], x)
            built = x
            full_at.append(n)
        else:
            assert moved.max() <= 0.01 and np.array_equal(rec["position"], x[rows])
    assert full_at == [5, 10]     # |(2 t, 0, -t^2 / 2)| passes 0.01 m at step 5 (the fall adds to 2 m/s x 5 DT), again 5 later


@pytest.mark.parametrize("spec, words", [({"steps": 0}, "steps must be an int >= 1"),
                                         ({"gap": -1.0}, "gap must be a distance >= 0"),
                                         ({"record_sets": ["nope"]}, "record_sets ['nope']"),
                                         ({"watch": [0, 1], "watch_body": [0]}, "one label per watched node"),
                                         ({"stride": 2}, "keys among"),
                                         ({"rows": [3, 1]}, "rows must increase strictly"),
                                         ({"built": [[0.0, 0.0, 0.0]]}, "built must be .0, 3. positions"),
                                         ({"rebuild_moved": -1.0}, "rebuild_moved must be a distance")])
def test_a_bad_step_window_is_refused_naming_the_key(spec, words):
    app = FemApp()
    app.initialize(problem=two_blocks())
    with pytest.raises(InvalidInput, match=words.replace("[", r"\[").replace("]", r"\]")):
        app.setProperty(Property("step_window", spec))
    app.solveStep(TimeStep(1, DT, DT))            # still serving, one step as before
    assert app.step == 1
