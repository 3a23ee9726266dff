"""The Arlequin fields of the builtin DEM (ties: stiffness and targets, bond weights, mass weights;
apps/dem_app/ties.py) are part of the app's ``state``: a state taken from a run with them, set into a FRESH app
initialised with the bare scene (nothing of them sent), continues bit for bit as the run it came from; the
in-memory state_action restore takes them back as well; a state written before they were part of it loads only
where there was nothing to restore, else it is refused naming the missing arrays. Known answer: the
uninterrupted run itself, compared exactly."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app.app import DemApp
from mupif_lite import Field, Location, Property, TimeStep
from mupif_lite.codec import decode, encode
from mupif_lite.errors import InvalidInput
from workflows.volume import lattice_scene

R, E = 0.01, 1e8
TIED = np.array([0, 5, 10, 15])          # of the 4 x 2 x 2 lattice's 16 spheres


def scene() -> dict:
    return lattice_scene((0, 0, 0), (8 * R, 4 * R, 4 * R), R, E, damping=0.05)


def arlequin_app() -> DemApp:
    """The lattice with every Arlequin field set: bond weights 0.5 on sphere 0's bonds, mass weights 0.3-1.2,
    ties of 20 kN on four spheres (each rescales the dt_safety step)."""
    app = DemApp()
    app.initialize(scene=scene())
    x0 = np.asarray(app.getField("particle_position", 0.0).values)
    near = np.flatnonzero(np.isclose(np.linalg.norm(x0 - x0[0], axis=1), 2 * R))
    app.setField(Field("bond_weight", np.column_stack([np.zeros(len(near)), near, np.full(len(near), 0.5)]),
                       Location.POINT))
    app.setField(Field("mass_weight", np.linspace(0.3, 1.2, len(x0)), Location.PARTICLE, indices=np.arange(len(x0))))
    app.setField(Field("tie_stiffness", np.full(len(TIED), 20 * E * 2 * R), Location.PARTICLE, indices=TIED))
    return app


def drive(app: DemApp, k: int, move_targets: bool = True) -> None:
    """Coupling step k: the tie targets (when moved) swing by a few nm, 20 DEM steps."""
    dt = 20 * float(app.getProperty("time_step", 0.0).value)
    if move_targets:
        x0 = scene()["spheres"]["center"][TIED]
        swing = 5e-9 * np.sin(0.3 * k + np.arange(len(TIED)))[:, None] * [1.0, 0.5, -0.7]
        app.setField(Field("tie_target_position", x0 + swing, Location.PARTICLE, indices=TIED))
    app.solveStep(TimeStep(k, k * dt, dt))


def outputs(app: DemApp) -> list:
    fields = [np.asarray(app.getField(q, 0.0).values) for q in ("particle_position", "particle_velocity",
                                                                  "particle_force", "contact_force", "tie_force")]
    props = [app.getProperty(q, 0.0).value for q in ("time_step", "critical_time_step", "kinetic_energy",
                                                      "contact_energy")]
    return fields + props


def assert_bitwise(a: list, b: list) -> None:
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_state_with_ties_and_weights_continues_bit_for_bit_in_a_fresh_bare_app():
    """The first 10 steps after the restore keep the state's tie targets (moved only from step 41 on). Before
    the ties and masses were in the state the fresh app ran untied with the scene's masses (and the state's
    tie-shortened step): its positions differed from the first step on."""
    a = arlequin_app()
    for k in range(1, 31):
        drive(a, k)
    tree = decode(encode(a.getProperty("state", 0.0))).value      # what a checkpoint carries: the codec's types
    b = DemApp()
    b.initialize(scene=scene())                                    # no tie, bond or mass weight sent
    b.setProperty(Property("state", tree))
    for k in range(31, 61):
        drive(a, k, move_targets=k > 40)
        drive(b, k, move_targets=k > 40)
    out = outputs(a)
    assert np.abs(out[4]).max() > 0 and out[3].shape[0] > 0        # the ties and the bonds carry force
    assert_bitwise(out, outputs(b))


def test_in_memory_restore_takes_back_ties_and_mass_weights_set_after_the_snapshot():
    """state_action 'snapshot' / 'restore' (the DEM rollback, the FE² trials) use the same state: ties and mass
    weights changed after the snapshot are undone by the restore (and the step they rescaled with them)."""
    a, ref = arlequin_app(), arlequin_app()
    for k in range(1, 11):
        drive(a, k)
        drive(ref, k)
    a.setProperty(Property("state_action", "snapshot"))
    a.setField(Field("tie_stiffness", np.full(2, 50 * E * 2 * R), Location.PARTICLE, indices=np.array([1, 2])))
    a.setField(Field("mass_weight", np.full(16, 2.0), Location.PARTICLE, indices=np.arange(16)))
    drive(a, 11, move_targets=False)
    a.setProperty(Property("state_action", "restore"))
    for k in range(11, 21):
        drive(a, k)
        drive(ref, k)
    assert_bitwise(outputs(a), outputs(ref))


def test_a_scene_without_ties_or_mass_weights_stores_none_and_its_restore_removes_later_ones():
    plain = DemApp()
    plain.initialize(scene=scene())
    drive(plain, 1, move_targets=False)
    assert plain.getProperty("state", 0.0).value["engine"]["arlequin"] is None      # nothing to carry
    ref = DemApp()
    ref.initialize(scene=scene())
    drive(ref, 1, move_targets=False)
    plain.setProperty(Property("state_action", "snapshot"))
    plain.setField(Field("tie_stiffness", np.full(2, 50 * E * 2 * R), Location.PARTICLE, indices=np.array([1, 2])))
    plain.setField(Field("mass_weight", np.full(16, 2.0), Location.PARTICLE, indices=np.arange(16)))
    plain.setProperty(Property("state_action", "restore"))
    for k in range(2, 8):
        drive(plain, k, move_targets=False)
        drive(ref, k, move_targets=False)
    assert_bitwise(outputs(plain), outputs(ref))


def _before_the_arlequin_arrays(state: dict) -> dict:
    return dict(state, engine={k: v for k, v in state["engine"].items() if k != "arlequin"})


def test_a_state_from_before_the_arlequin_arrays_loads_only_where_there_is_nothing_to_restore():
    plain = DemApp()
    plain.initialize(scene=scene())
    for k in range(1, 6):
        drive(plain, k, move_targets=False)
    old = _before_the_arlequin_arrays(plain.getProperty("state", 0.0).value)
    fresh = DemApp()
    fresh.initialize(scene=scene())
    fresh.setProperty(Property("state", old))                      # no ties then, none now, scene masses: loads
    for k in range(6, 11):
        drive(plain, k, move_targets=False)
        drive(fresh, k, move_targets=False)
    assert_bitwise(outputs(plain), outputs(fresh))
    tied = arlequin_app()
    drive(tied, 1)
    bare = DemApp()
    bare.initialize(scene=scene())
    with pytest.raises(InvalidInput, match=r"the state lacks 'arlequin' \(the ties and mass weights: tie_k, tie_target, "
                                           r"mass, inv_mass, inv_inertia; written before .*\) and it had ties"):
        bare.setProperty(Property("state", _before_the_arlequin_arrays(tied.getProperty("state", 0.0).value)))
    weighted = arlequin_app()                                      # the app has ties and masses, the state none
    with pytest.raises(InvalidInput, match=r"lacks 'arlequin' .* and this scene has ties or mass weights"):
        weighted.setProperty(Property("state", old))
    partial = dict(old, engine=dict(old["engine"], arlequin={"tie_k": np.zeros(16)}))
    with pytest.raises(InvalidInput, match=r"the state's 'arlequin' lacks \['tie_target', 'mass', 'inv_mass', 'inv_inertia'\]$"):
        fresh.setProperty(Property("state", partial))
