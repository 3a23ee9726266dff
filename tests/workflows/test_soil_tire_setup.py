"""The soil–tire scene's ingredients (workflows/scenes/soil_tire_setup.py): the tire mesh against the exact
polygon it must fill, its surface and hub; the hub history against code 1's deck; the blocked band."""
import itertools

import numpy as np
import pytest

from mupif_lite.errors import InvalidInput
from workflows.scenes import soil_tire_setup as S

QUICK = S.QUICK_ELEMENT_SIZE


def _tet_volumes(mesh):
    x = mesh.points[mesh.cells[0][1]]
    return np.einsum("ei,ei->e", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0])) / 6


def _faces(tets):
    """Triangles of the tets and how many tets hold each."""
    tri = np.sort(tets[:, list(itertools.combinations(range(4), 3))].reshape(-1, 3), axis=1)
    return np.unique(tri, axis=0, return_counts=True)


def _rim_angles(mesh):
    p = mesh.points
    on_rim = np.isclose(np.hypot(p[:, 0], p[:, 1]), S.TIRE_RADIUS, rtol=0, atol=1e-12) & (p[:, 2] == p[:, 2].min())
    return np.sort(np.arctan2(p[on_rim, 1], p[on_rim, 0]))


@pytest.fixture(scope="module", params=[QUICK, S.ELEMENT_SIZE], ids=["quick", "default"])
def tire(request):
    mesh, hub = S.tire_mesh(request.param)
    return request.param, mesh, hub


def test_tire_volume_is_the_inscribed_polygon_times_the_width(tire):
    _, mesh, _ = tire
    theta = _rim_angles(mesh)
    dtheta = np.diff(np.append(theta, theta[0] + 2 * np.pi))
    polygon = 0.5 * S.TIRE_RADIUS ** 2 * np.sin(dtheta).sum()
    volume = _tet_volumes(mesh).sum()
    assert volume == pytest.approx(polygon * S.TIRE_WIDTH, rel=1e-12)    # measured 1e-15 (round-off)
    disc = np.pi * S.TIRE_RADIUS ** 2 * S.TIRE_WIDTH
    polygon_error = disc - polygon * S.TIRE_WIDTH                       # 1.1 % (quick), 0.19 % (default)
    assert 0 < disc - volume <= polygon_error * (1 + 1e-9)


def test_tire_tets_are_positive_and_conforming_with_a_closed_outer_surface(tire):
    _, mesh, _ = tire
    vol = _tet_volumes(mesh)
    assert vol.min() > 0
    faces, count = _faces(mesh.cells[0][1])
    assert count.max() == 2, "an interior triangle is shared by exactly two tets"
    boundary = faces[count == 1]
    p = mesh.points[boundary]                                          # (nb, 3, 3)
    on_rim = np.all(np.isclose(np.hypot(p[..., 0], p[..., 1]), S.TIRE_RADIUS, rtol=0, atol=1e-12), axis=1)
    on_side = np.all(np.isclose(np.abs(p[..., 2]), 0.5 * S.TIRE_WIDTH, rtol=0, atol=1e-15), axis=1) & \
        np.all(p[..., 2] == p[:, :1, 2], axis=1)
    assert np.all(on_rim | on_side), "a non-conforming seam would leave once-held triangles inside"
    edges = np.sort(boundary[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, edge_count = np.unique(edges, axis=0, return_counts=True)
    assert np.all(edge_count == 2), "closed: every surface edge borders exactly two surface triangles"
    # the surface area is the polygon prism's: two polygons and the rim's rectangles
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    theta = _rim_angles(mesh)
    dtheta = np.diff(np.append(theta, theta[0] + 2 * np.pi))
    expected = S.TIRE_RADIUS ** 2 * np.sin(dtheta).sum() + 2 * S.TIRE_RADIUS * np.sin(dtheta / 2).sum() * S.TIRE_WIDTH
    assert area == pytest.approx(expected, rel=1e-12)                    # measured 2e-16


def test_hub_nodes_are_exactly_those_within_the_hub_radius(tire):
    _, mesh, hub = tire
    r = np.hypot(mesh.points[:, 0], mesh.points[:, 1])
    inside = np.flatnonzero(r <= S.HUB_RADIUS * (1 + 1e-12))
    assert np.array_equal(hub, inside)
    on_circle = np.isclose(r[hub], S.HUB_RADIUS, rtol=1e-14, atol=0)
    assert on_circle.sum() == len(_rim_angles(mesh)) * len(np.unique(mesh.points[:, 2])), \
        "a full ring of nodes on the hub circle in every z layer"
    assert r[np.setdiff1d(np.arange(mesh.n_points), hub)].min() > S.HUB_RADIUS * 1.01


def test_rim_is_refined_where_the_tire_meets_the_soil(tire):
    h, mesh, _ = tire
    theta = _rim_angles(mesh)
    arc = S.TIRE_RADIUS * np.diff(theta)
    mid = 0.5 * (theta[1:] + theta[:-1])
    contact = np.abs(mid + 0.5 * np.pi) < S.CONTACT_HALF_ANGLE
    assert arc[contact].max() <= h / 3 * (1 + 1e-3)                       # graded by interpolation: 1e-4
    assert arc.max() <= h * (1 + 1e-9)
    z = np.unique(mesh.points[:, 2])
    assert np.diff(z).max() <= min(h, 2 * h / 3) + 1e-15


def test_tire_mesh_refuses_bad_sizes():
    with pytest.raises(InvalidInput, match="element_size"):
        S.tire_mesh(element_size=-1.0)
    with pytest.raises(InvalidInput, match="hub_radius"):
        S.tire_mesh(hub_radius=0.5)
    with pytest.raises(InvalidInput, match="contact_size"):
        S.tire_mesh(element_size=0.05, contact_size=0.1)


def test_hub_history_is_code_1s_piecewise_linear_function():
    u = S.hub_history()
    assert u.shape == (1000, 3)
    assert np.all(u[:, [0, 2]] == 0)
    # PiecewiseLinFunction t 0 500 1000 f(t) 0 0.01 0, pushed in -y: steps 1..1000 at t = step
    t = np.arange(1, 1001)
    expected = -np.where(t <= 500, 0.01 * t / 500, 0.01 * (1000 - t) / 500)
    assert np.allclose(u[:, 1], expected, rtol=0, atol=1e-17)
    assert u[499, 1] == -0.01 and u[-1, 1] == 0.0
    with pytest.raises(InvalidInput, match="nsteps"):
        S.hub_history(1)


def test_blocked_band_is_the_sides_and_bottom_not_the_top():
    r = S.SPHERE_RADIUS
    w = 3 * r
    lo, hi = np.array(S.SOIL_LO), np.array(S.SOIL_HI)
    mid = 0.5 * (lo + hi)
    probes, expected = [], []
    for axis, sign in itertools.product(range(3), (-1, 1)):
        face = hi[axis] if sign > 0 else lo[axis]
        for depth, inside in ((0.9 * w, True), (1.1 * w, False)):
            p = mid.copy()
            p[axis] = face - sign * depth
            probes.append(p)
            expected.append(inside and not (axis == 1 and sign > 0))      # the top is free
    mask = S.blocked_particles(np.array(probes), lo, hi, w)
    assert mask.tolist() == expected
    with pytest.raises(InvalidInput, match="centers"):
        S.blocked_particles(np.zeros((3, 2)))
