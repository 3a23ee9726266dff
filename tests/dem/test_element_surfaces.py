"""Element-shaped bodies (FEM boundary surfaces) in the DEM app: the point-to-surface narrow phase in the
configurations node-to-face gets wrong (a node on an edge line, vertex on vertex), and its forces as the
exact gradient of its energy (what makes the explicit runs conserve energy)."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app.surface_contact import ElementSurfaces

QUADS = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]   # outward
CUBE_TRIS = np.array([[q[0], q[1], q[2]] for q in QUADS] + [[q[0], q[2], q[3]] for q in QUADS])


def unit_cube(origin) -> np.ndarray:
    return np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], float) + origin


def two_cubes(shift, depth: float, **options) -> tuple[ElementSurfaces, np.ndarray]:
    x = np.vstack([unit_cube((0, 0, 0)), unit_cube((shift[0], shift[1], 1.0 - depth))])
    s = ElementSurfaces(np.arange(16), x, np.vstack([CUBE_TRIS, CUBE_TRIS + 8]), np.repeat([0, 1], 8),
                        penalty=1e6, **options)
    return s, x


@pytest.mark.parametrize("shift, spacing, tol", [
    ((0.0, 0.0), None, 1e-12),      # vertex on vertex, edge on edge: measured 6e-14
    ((0.5, 0.0), None, 1e-12),      # two nodes of each on the other's edge lines: measured 4e-14 (symmetric)
    ((0.5, 0.5), 0.05, 5e-3),       # a corner over the other's face centre: measured 1.2e-3
    ((0.37, 0.21), 0.025, 6e-3),    # nothing aligned: measured 1.8e-3 (11.6 %, 1.8 %, 1.1 % at spacings
])                                  # 0.5, 0.1, 0.05: the overlap's outline resolved to ~ the spacing)
def test_pressed_cubes_carry_penalty_times_overlap_times_depth(shift, spacing, tol):
    """The upper cube 1 mm into the lower one: the force is penalty x overlap area x depth (both passes,
    half each), to the sampling's resolution of the overlap's outline; no node-on-edge special case."""
    s, x = two_cubes(shift, 1e-3, spacing=spacing)
    f = s.detect(x)
    overlap = (1 - shift[0]) * (1 - shift[1])
    assert f[8:, 2].sum() == pytest.approx(1e6 * overlap * 1e-3, rel=tol)
    assert np.abs(f[8:, :2].sum(axis=0)).max() < 1e-12 * f[8:, 2].sum()      # no sideways push: measured 1e-14
    assert np.abs(f.sum(axis=0)).max() < 1e-12 * np.abs(f).sum()
    assert s.max_depth == pytest.approx(1e-3, rel=1e-9)


def test_forces_are_the_gradient_of_the_contact_energy():
    """Two cubes tilted against each other, a corner and edges inside the other: F = -dE/dx by central
    differences on every coordinate (the energy is a potential: what the undamped runs conserve)."""
    rng = np.random.default_rng(3)
    s, x = two_cubes((0.3, 0.2), 0.02)
    x = x + rng.normal(scale=5e-3, size=x.shape)
    f = s.detect(x).copy()
    assert s.n_contacts >= 10

    def energy(y):
        s.detect(y)
        return s.energy
    h = 1e-7
    grad = np.zeros_like(x)
    for i in range(len(x)):
        for a in range(3):
            xp, xm = x.copy(), x.copy()
            xp[i, a] += h
            xm[i, a] -= h
            grad[i, a] = (energy(xp) - energy(xm)) / (2 * h)
    err = np.abs(f + grad).max() / np.abs(f).max()
    assert err < 1e-8                                         # measured 1.0e-9 (the differences' own error)
    moment = np.cross(x, f).sum(axis=0)
    assert np.abs(moment).max() < 1e-14 * np.abs(f).sum()    # measured 4e-17


def test_a_point_deeper_than_the_capture_depth_stops_the_detection():
    from mupif_lite.errors import InstabilityError
    s, x = two_cubes((0.25, 0.25), 0.01, capture=0.05)
    s.detect(x)
    x2 = x.copy()
    for dz in (0.015, 0.03, 0.045):         # 15 mm per detection: under the step check (half the capture)
        x2[8:, 2] = x[8:, 2] - dz
        if 0.01 + dz > 0.05:
            with pytest.raises(InstabilityError, match="deeper than the capture depth"):
                s.detect(x2)
        else:
            s.detect(x2)


def test_the_gap_is_the_surfaces_distance_near_and_a_lower_bound_from_the_verlet_list_far():
    """Two unit cubes apart by d (capture 0.5, skin 0.25: the list's reach 0.75): within the reach the gap is
    d (the lower cube's top against the upper one's bottom); beyond it the list's bound reach - the bodies'
    largest moves since it was built, never more than the true distance."""
    s, x = two_cubes((0.3, 0.1), -0.2)                       # depth -0.2: 0.2 m apart
    s.detect(x)
    assert s.n_contacts == 0 and s.gap == pytest.approx(0.2, abs=1e-14)     # measured 1.1e-16 off
    far, xf = two_cubes((0.3, 0.1), -2.0)                   # 2 m apart: no candidate pair
    far.detect(xf)
    reach = far.capture + far.skin
    assert far.gap == reach == 0.75
    moved = xf.copy()
    moved[8:, 2] -= 0.05                                     # the upper cube 5 cm down: within the skin, no rebuild
    moved[:8, 0] += 0.02                                     # the lower one 2 cm sideways
    far.detect(moved)
    assert far.rebuilds == 1 and far.gap == pytest.approx(reach - 0.07, abs=1e-14) and far.gap < 1.95
    s, x = two_cubes((0.3, 0.1), 1e-3)                       # in contact: no gap
    s.detect(x)
    assert s.n_contacts > 0 and s.gap == 0.0


def test_node_motion_and_loaded_rows_kernels_are_numpys_formulas_bit_for_bit():
    from apps.dem_app.surface_contact_kernels import node_motion, nonzero_rows
    rng = np.random.default_rng(5)
    x = rng.standard_normal((5000, 3))
    x_prev = x + 1e-3 * rng.standard_normal((5000, 3)) * rng.random((5000, 1))
    x_built = x + 1e-2 * rng.standard_normal((5000, 3))
    x_prev[17] = x[17] - 1.0                      # the largest step, twice: argmax keeps the first
    x_prev[4000] = x[4000] + 1.0
    moved = np.empty(5000)
    finite, worst, step, moved_max = node_motion(x, x_prev, x_built, moved)
    numpy_step = np.sqrt(((x - x_prev) ** 2).sum(axis=1))
    numpy_moved = np.sqrt(((x - x_built) ** 2).sum(axis=1))
    assert finite and worst == int(np.argmax(numpy_step)) == 17 and step == numpy_step[17]
    assert moved.tobytes() == numpy_moved.tobytes() and moved_max == numpy_moved.max()
    x[123, 1] = np.nan
    assert not node_motion(x, x_prev, x_built, moved)[0]
    force = np.zeros((300, 3))
    force[[3, 50, 299], [0, 2, 1]] = [1.0, -2.0, 1e-300]
    force[7] = -0.0                               # a negative zero is no load
    assert nonzero_rows(force).tolist() == np.flatnonzero(np.any(force != 0.0, axis=1)).tolist() == [3, 50, 299]


def box_surface(nx: int) -> tuple[np.ndarray, np.ndarray]:
    """The closed surface of an nx x 1 x 1 box of unit cells: nodes and outward triangles (convex: each
    triangle turned to face away from the box's centre)."""
    corners = [(i, j, k) for i in range(nx + 1) for j in (0, 1) for k in (0, 1)]
    node = {c: n for n, c in enumerate(corners)}
    quads = [q for i in range(nx) for q in (
        [(i, 0, 0), (i + 1, 0, 0), (i + 1, 1, 0), (i, 1, 0)], [(i, 0, 1), (i + 1, 0, 1), (i + 1, 1, 1), (i, 1, 1)],
        [(i, 0, 0), (i + 1, 0, 0), (i + 1, 0, 1), (i, 0, 1)], [(i, 1, 0), (i + 1, 1, 0), (i + 1, 1, 1), (i, 1, 1)])]
    quads += [[(i, 0, 0), (i, 1, 0), (i, 1, 1), (i, 0, 1)] for i in (0, nx)]
    x = np.array(corners, float)
    tris = []
    for q in quads:
        a, b, c, d = (node[v] for v in q)
        for t in ([a, b, c], [a, c, d]):
            normal = np.cross(x[t[1]] - x[t[0]], x[t[2]] - x[t[0]])
            tris.append(t if normal @ (x[t].mean(axis=0) - [nx / 2, 0.5, 0.5]) > 0 else t[::-1])
    return x, np.array(tris)


def strip_and_cube(depth: float, friction: float = 0.3) -> tuple[ElementSurfaces, np.ndarray]:
    """A 6 x 1 x 1 box and a unit cube on its first cell, ``depth`` into it: most of the box's nodes are far
    from the cube."""
    lower, lt = box_surface(6)
    upper, ut = box_surface(1)
    x = np.vstack([lower, upper + [0.2, 0.0, 1.0 - depth]])
    return ElementSurfaces(np.arange(len(x)), x, np.vstack([lt, ut + len(lower)]),
                           np.repeat([0, 1], [len(lower), len(upper)]), penalty=1e6, friction=friction), x


def test_the_lists_rows_with_the_senders_motion_detect_as_all_positions_bit_for_bit():
    """The cube slides along the box (rebuilds on the way) with every node jittering: a detection given
    only the Verlet list's rows (the others NaN: any read of them would show) and the FEM step window's motion
    of all nodes gives the forces, energies, gaps and slip of one given all positions, bit for bit."""
    from apps.fem_app.step_window import StepWindow
    a, x = strip_and_cube(1e-3)
    b, _ = strip_and_cube(1e-3)
    n = len(x)
    win = StepWindow().update({"watch": np.arange(n), "watch_body": b.body, "rows": b.rows, "rows_version": b.rows_version,
                               "built": b.x_built, "rebuild_moved": 0.5 * b.skin, "previous": True}, n_nodes=n, sets={})
    rng = np.random.default_rng(2)
    x_prev, partial = x.copy(), 0
    for step in range(200):
        x = x_prev + 1e-5 * rng.standard_normal(x.shape)
        x[28:, 0] += 0.02                                   # 2 cm per step along the box
        fa = a.detect(x).copy()
        rec = win.row_records(x.copy(), x_prev.copy(), 1)
        motion = b.check_motion(rec["motion"])
        if rec["motion"]["full"]:
            fb = b.detect(rec["position"], previous=rec["previous_position"], motion=motion)
        else:
            given = np.full_like(x, np.nan)
            given[b.rows] = rec["position"]
            fb = b.detect(given, motion=motion, rows=b.rows)
            partial += len(b.rows) < n
        if b.rebuilt:
            win.update({"rows": b.rows, "rows_version": b.rows_version}, n_nodes=n, sets={})
        assert fa.tobytes() == fb.tobytes(), step
        assert (a.energy, a.dissipated, a.gap, a.n_contacts, a.rebuilds) == (b.energy, b.dissipated, b.gap,
                                                                            b.n_contacts, b.rebuilds), step
        x_prev = x
    assert a.rebuilds >= 10 and partial > 100 and a.dissipated > 0     # measured 29 rebuilds, 148 on fewer rows


def test_the_lists_rows_are_refused_without_motion_at_another_version_or_when_a_rebuild_is_due():
    from apps.dem_app.app import DemApp
    from mupif_lite import Field, TimeStep
    from mupif_lite.errors import InvalidInput
    s, x = strip_and_cube(1e-3, friction=0.0)
    spec = {"ids": np.arange(len(x)), "positions": x, "triangles": s.tris, "body": s.body, "penalty": 1e6}
    dem = DemApp()
    dem.initialize(element_surfaces=spec, objectID="s")
    info = dem.getProperty("surface_node_rows", 0.0, "s").value
    rows, version = info["rows"], info["rows_version"]
    assert 0 < len(rows) < len(x) and info["rebuild_moved"] == 0.5 * s.skin and not info["previous"]
    motion = {"finite": True, "worst": 0, "step": 0.0, "moved": 0.0, "moved_body": [0.0, 0.0]}
    with pytest.raises(InvalidInput, match="need the motion of all nodes"):
        dem.setField(Field("surface_node_position", x[rows], meta={"rows_version": version}), "s")
    with pytest.raises(InvalidInput, match="is not this Verlet list's"):
        dem.setField(Field("surface_node_position", x[rows], meta={"rows_version": version + 1, "motion": motion}), "s")
    with pytest.raises(InvalidInput, match="moved_body one value per body"):
        dem.setField(Field("surface_node_position", x[rows], meta={"rows_version": version,
                                                                   "motion": {**motion, "moved_body": [0.0]}}), "s")
    dem.setField(Field("surface_node_position", x[rows], meta={"rows_version": version, "motion": {**motion, "moved": 1.0}}), "s")
    with pytest.raises(InvalidInput, match="the rebuild needs all node positions"):
        dem.solveStep(TimeStep(1, 1e-4, 1e-4, 1.0))
    dem.setField(Field("surface_node_position", x[rows], meta={"rows_version": version, "motion": motion}), "s")
    dem.solveStep(TimeStep(1, 1e-4, 1e-4, 1.0))                  # the app serves on
    f = dem.getField("contact_node_force", 0.0, "s")
    assert len(f.indices) and np.isin(f.indices, rows).all() and "rows" not in f.meta
