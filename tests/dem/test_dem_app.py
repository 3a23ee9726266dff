"""DemApp through the Application API: in-process (several scenes, fields in/out, RVE strain -> stress,
VTU output), as a process through the proxy (launch("dem")), and the bench function on a tiny scene."""
from __future__ import annotations

import math

import numpy as np
import pytest

from apps.dem_app.app import DemApp
from apps.dem_app.packing import simple_cubic
from apps.dem_app.scene import Engines, Facets, Material, Scene, Spheres, Wall
from mupif_lite.errors import InvalidInput, UnknownQuantity
from mupif_lite.field import Field, Location
from mupif_lite.timestep import TimeStep

R, E, RHO = 0.01, 1e7, 2600.0
MASS = RHO * 4 / 3 * math.pi * R ** 3


def _resting_scene() -> Scene:
    nodes = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.0, 0.05, 0]])
    return Scene(materials=[Material(young=E, density=RHO)], spheres=Spheres([[0, 0, R], [0.3, 0, R]], [R, R]),
                 facets=Facets(nodes, [[0, 1, 2]]), walls=[Wall(2, -1.0)],
                 engines=Engines(gravity=(0, 0, -9.81), damping=0.4, dt_safety=0.3))


def _lattice_scene() -> Scene:
    sp, cell = simple_cubic(3, R)
    return Scene(materials=[Material(young=1e8, poisson=0.0)], spheres=sp, cell=cell, engines=Engines(damping=0.4))


def test_app_in_process_scenes_fields_and_rve(tmp_path):
    app = DemApp()
    app.initialize(scene=_resting_scene().to_dict(), objectID=0, out_dir=str(tmp_path))
    app.initialize(scene=_lattice_scene().to_dict(), objectID="rve")
    assert set(app.getMetadata().objects) == {0, "rve"}
    # a slave sphere (id 1) and the facet loaded by the resting sphere (id 0)
    app.setField(Field("prescribed_displacement", np.array([[0.0, 0.0, 0.005]]), Location.PARTICLE,
                       indices=np.array([1])), objectID=0)
    app.setField(Field("macro_strain", np.array([[-1e-6, 0, 0, 0, 0, 0]]), Location.GLOBAL), objectID="rve")
    t = 0.0
    for k in range(1, 6):
        t += 0.2
        ts = TimeStep(k, t, 0.2)
        app.solveStep(ts)
        app.finishStep(ts)
    x = app.getField("particle_position", t, 0).values
    assert x[1] == pytest.approx([0.3, 0, R + 0.005], abs=1e-12)
    ff = app.getField("facet_force", t, 0).values
    assert ff[0, 2] == pytest.approx(-MASS * 9.81, rel=1e-3)
    assert app.getField("facet_node_force", t, 0).values.sum(0) == pytest.approx(ff[0], abs=1e-12)
    sigma = app.getField("rve_stress", t, "rve").values[0]
    assert sigma[0] / -1e-6 == pytest.approx(1e8 * R / (2 * R), rel=1e-6)
    d17 = app.getProperty("stiffness", t, "rve").value
    assert d17[0, 0] == pytest.approx(1e8 * R / (2 * R), rel=1e-5)
    assert app.getProperty("coordination_number", t, "rve").value >= 2.0   # x chains; y, z only touch
    assert app.getProperty("critical_time_step", t, 0).value > app.getProperty("time_step", t, 0).value
    assert app.getProperty("contact_energy", t, 0).value > 0
    with pytest.raises(UnknownQuantity, match="particle_position"):
        app.getField("displacement", t, 0)
    with pytest.raises(InvalidInput, match="objectID 7"):
        app.getField("particle_position", t, 7)
    with pytest.raises(InvalidInput, match="no periodic cell"):
        app.setField(Field("macro_strain", np.zeros((1, 6)), Location.GLOBAL), objectID=0)
    pvd = (tmp_path / "dem_0.pvd").read_text()
    assert pvd.count("<DataSet") == 5
    import meshio
    m = meshio.read(tmp_path / "dem_0_0004.vtu")
    assert m.point_data["radius"][:2] == pytest.approx([R, R])
    assert {c.type for c in m.cells} == {"vertex", "triangle"}
    app.terminate()


def test_app_as_process_through_proxy():
    from mupif_lite.launch import launch
    with launch("dem", args=["--backend", "builtin"]) as dem:
        dem.initialize(scene=_resting_scene().to_dict(), objectID=0)
        dem.solveStep(TimeStep(1, 0.5, 0.5))
        f = dem.getField("facet_force", 0.5, 0)
        assert f.values[0, 2] == pytest.approx(-MASS * 9.81, rel=1e-2)
        assert dem.getProperty("kinetic_energy", 0.5, 0).value >= 0
        assert "particle_position" in dem.getMetadata().names("fields_out")


def test_bench_deposition_row_is_what_it_says():
    """The row's rate is N x steps / wall time, its ms/step the same timing, and its contact count the
    one of the same scene stepped the same way outside the bench (the engine is deterministic)."""
    from apps.dem_app.bench import contacts_per_particle, run_deposition
    from apps.dem_app.engine import BuiltinBackend
    from apps.dem_app.packing import deposition_scene
    warmup, steps, chunks = 300, 100, 2
    row = run_deposition(BuiltinBackend, 200, steps=steps, warmup=warmup, chunks=chunks)
    assert row["N"] == 200 and row["steps"] == steps and row["engine"] == "builtin"
    assert row["wall_s"] > 0
    assert row["particle_steps_per_s"] == pytest.approx(200 * steps / row["wall_s"], rel=1e-12)
    assert row["ms_per_step"] * row["particle_steps_per_s"] == pytest.approx(1e3 * 200, rel=1e-12)
    assert row["ms_min"] <= row["ms_median"]
    b = BuiltinBackend(deposition_scene(200, seed=1)[0])
    b.step(warmup + 50)
    before = contacts_per_particle(b, 200)
    b.step(steps)
    assert row["contacts_per_particle_avg"] == pytest.approx(0.5 * (before + contacts_per_particle(b, 200)), rel=1e-12)
    assert row["dt"] == pytest.approx(0.5 * 0.008 * math.sqrt(2600 / 1e7), rel=1e-2)


def _squeezed_pile() -> Scene:
    """27 spheres on a cubic lattice of pitch 1.9 R (overlapping), the bottom layer blocked, gravity on."""
    g = np.arange(3) * 1.9 * R
    centers = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    centers += np.random.default_rng(3).uniform(-0.05 * R, 0.05 * R, centers.shape)
    blocked = ["xyzXYZ" if z < 0.5 * R else "" for z in centers[:, 2]]
    return Scene(materials=[Material(young=1e7, density=RHO)], spheres=Spheres(centers, np.full(27, R), blocked=blocked),
                 engines=Engines(gravity=(0, 0, -9.81), damping=0.8))


def test_unbalanced_force_is_yades_ratio_and_step_relaxation_reaches_it():
    """The compiled ratio against YADE's definition computed from the public fields (mean |resultant|
    over the free spheres / mean |contact force|), then solveStep with step_relax_tol."""
    app = DemApp()
    app.initialize(scene=_squeezed_pile().to_dict())
    dt = app.getProperty("time_step", 0.0).value
    app.solveStep(TimeStep(1, 3 * dt, 3 * dt))
    b = app.slot(0).backend
    free = np.array([s == "" for s in b.scene.spheres.blocked])
    weight = MASS * np.array([0.0, 0.0, -9.81])
    numerator = np.linalg.norm(b.forces()[free] + weight, axis=1).mean()
    expected = numerator / np.linalg.norm(b.contacts()["force"], axis=1).mean()
    assert expected > 0.1     # squeezed: far from equilibrium
    # |Fn n + Fs| here vs sqrt(Fn^2 + |Fs|^2) in the kernel (Fs normal to n up to rounding): measured 5e-12
    assert app.getProperty("unbalanced_force", 0.0).value == pytest.approx(expected, rel=1e-10)

    tol, chunk = 0.01, 10
    app.initialize(scene=_squeezed_pile().to_dict(), objectID="relaxed", step_relax_tol=tol, step_relax_chunk=chunk,
                   step_relax_max=5000)
    app.initialize(scene=_squeezed_pile().to_dict(), objectID="capped", step_relax_tol=1e-12, step_relax_max=25)
    relaxed, capped = app.slot("relaxed").backend, app.slot("capped").backend
    for n in (1, 2):
        before = relaxed.iteration, capped.iteration
        app.solveStep(TimeStep(n, 3 * n * dt, 3 * dt))
        extra = app.getProperty("relaxation_steps", 0.0, "relaxed").value
        # the relaxation steps come on top of the step's own 3 and do not eat into the next step's
        assert relaxed.iteration - before[0] == 3 + extra
        assert app.getProperty("unbalanced_force", 0.0, "relaxed").value <= tol
        assert extra % chunk == 0 and (n == 2 or extra > 0)
        assert capped.iteration - before[1] == 3 + 25 == 3 + app.getProperty("relaxation_steps", 0.0, "capped").value
    with pytest.raises(InvalidInput, match="step_relax_tol"):
        app.initialize(scene=_squeezed_pile().to_dict(), objectID="bad", step_relax_tol=-1.0)
    app.terminate()


def test_weighted_contact_force_of_the_slaves():
    """A compressed bonded 3 x 3 x 3 lattice (workflows' lattice_scene), the x-end planes slaved: with no weights the
    slaves' weighted_contact_force is their particle_force (the engine's own sum, no external force); with
    weights it is sum w f over the contact list (pairs given in either order); only slave rows come back."""
    from workflows.volume import lattice_scene
    scene = lattice_scene((0, 0, 0), (0.06, 0.06, 0.06), 0.01, 1e8)
    x0 = np.asarray(scene["spheres"]["center"])
    slaves = np.flatnonzero((x0[:, 0] < 0.015) | (x0[:, 0] > 0.045))
    app = DemApp()
    app.initialize(scene=scene, step_relax_tol=1e-6, step_relax_chunk=100, step_relax_max=20000)
    dt = float(app.getProperty("time_step", 0.0).value)
    u = np.zeros((len(slaves), 3))
    u[:, 0] = -1e-4 * (x0[slaves, 0] - 0.03)
    app.setField(Field("prescribed_displacement", u, Location.PARTICLE, indices=slaves))
    app.solveStep(TimeStep(1, 100 * dt, 100 * dt))
    wf = app.getField("weighted_contact_force", 0.0)
    assert np.array_equal(wf.indices, slaves)
    pf = np.asarray(app.getField("particle_force", 0.0).values)[slaves]
    scale = np.abs(pf).max()
    assert scale > 0 and np.abs(np.asarray(wf.values) - pf).max() <= 1e-12 * scale     # measured 0 (same sums)
    ids = np.asarray(app.getField("contact_ids", 0.0).values).reshape(-1, 2)
    f = np.asarray(app.getField("contact_force", 0.0).values)
    w = np.linspace(0.1, 0.9, len(ids))
    app.setField(Field("contact_weight", np.column_stack([ids[:, ::-1], w]).astype(float), Location.POINT))
    expected = np.zeros((len(x0), 3))
    np.add.at(expected, ids[:, 1], w[:, None] * f)
    np.add.at(expected, ids[:, 0], -w[:, None] * f)
    got = np.asarray(app.getField("weighted_contact_force", 0.0).values)
    assert np.abs(got - expected[slaves]).max() <= 1e-12 * scale
    with pytest.raises(InvalidInput, match="contact_weight"):
        app.setField(Field("contact_weight", np.array([[0.0, 99.0, 1.0]]), Location.POINT))
