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
