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
    assert volume == pytest.approx(polygon * S.TIRE_WIDTH, rel=1e-12)    # measured 0 (round-off level)
    disc = np.pi * S.TIRE_RADIUS ** 2 * S.TIRE_WIDTH
    polygon_error = disc - polygon * S.TIRE_WIDTH                       # 0.75 % (quick), 0.19 % (default)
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
    assert area == pytest.approx(expected, rel=1e-12)                    # measured 0 (round-off level)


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
    assert arc[contact].max() <= h / 3 * (1 + 1e-3)                       # measured 4e-4 below h/3 (default)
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


# --- the soil packing ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def packing(tmp_path_factory):
    cache = tmp_path_factory.mktemp("packings")
    centers, radii, info = S.soil_packing(radius=S.QUICK_SPHERE_RADIUS, cache_dir=cache, return_info=True)
    return centers, radii, info, cache


def test_packing_is_dense_random_and_inside_the_box(packing):
    centers, radii, info, _ = packing
    lo, hi = np.array(S.SOIL_LO), np.array(S.SOIL_HI)
    r = S.QUICK_SPHERE_RADIUS
    # porosity of the bulk (2 r_max inside the walls and the top) on a regular grid, independent of the
    # Monte Carlo estimate: a dense random packing lies between random close (0.36 for equal spheres,
    # ~0.355 at 10 % polydispersity) and random loose (~0.44); a crystal would be below 0.30 (FCC 0.26)
    from scipy.spatial import cKDTree
    m = 2.2 * r
    h = r / 4                                                           # cell-centred grid, 260k points
    axes = [np.arange(lo[a] + m + h / 2, hi[a] - m, h) for a in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist, idx = cKDTree(centers).query(grid, k=8)
    porosity = 1 - np.any(dist < radii[idx], axis=1).mean()
    assert 0.35 <= porosity <= 0.40                                     # measured 0.369
    assert abs(porosity - info["porosity_bulk"]) < 5e-3                 # MC vs grid: measured 7e-5 (1e-3 over seeds)
    # no sphere-sphere overlap beyond contact (measured 1e-4 of the radii sum)
    pairs = cKDTree(centers).query_pairs(2.5 * r, output_type="ndarray")
    gap = np.linalg.norm(centers[pairs[:, 0]] - centers[pairs[:, 1]], axis=1) / radii[pairs].sum(1)
    assert gap.min() > 0.999
    # inside the walls up to a contact overlap (measured 2e-4 r), every top at or below the box top
    below = min((centers - radii[:, None] - lo).min(), (hi - centers - radii[:, None])[:, [0, 2]].min())
    assert below > -2e-3 * r
    top = centers[:, 1] + radii
    assert top.max() <= hi[1]
    # filled: the highest sphere top of each 4r x 4r column is near the box top (measured: mean 0.5 r
    # below, lowest 1.85 r below)
    col = np.floor((centers[:, [0, 2]] - lo[[0, 2]]) / (4 * r)).astype(int)
    _, cid = np.unique(col, axis=0, return_inverse=True)
    col_top = np.full(cid.max() + 1, -np.inf)
    np.maximum.at(col_top, cid.ravel(), top)
    assert hi[1] - col_top.mean() < r and hi[1] - col_top.min() < 3 * r


def _yade_missing():
    from apps.dem_app.yade_backend.env import yade_missing_reason
    return yade_missing_reason()


@pytest.mark.parametrize("backend", ["builtin", pytest.param("yade", marks=pytest.mark.slow)])
def test_packing_is_at_rest_and_the_blocked_band_carries_the_weight(packing, backend):
    """Stepped further as the soil scene (by our engine, and by YADE as an independent code), the packing
    does not move, and the force of the free particles on the blocked ones equals their weight (Newton's
    third law at equilibrium)."""
    from mupif_lite import TimeStep
    from mupif_lite.workflow import AppSet
    if backend == "yade" and _yade_missing() is not None:
        pytest.skip(f"YADE not installed: {_yade_missing()}")
    centers, radii, _, _ = packing
    lo, hi = np.array(S.SOIL_LO), np.array(S.SOIL_HI)
    blocked = S.blocked_particles(centers, lo, hi, 3 * S.QUICK_SPHERE_RADIUS)
    mode, args = ("inprocess", []) if backend == "builtin" else ("process", ["--backend", "yade"])
    with AppSet(mode) as apps:
        dem = apps.get("dem", args=args)
        dem.initialize(scene=S.dem_scene(centers, radii, blocked))
        dt = dem.getProperty("time_step", 0.0).value
        dem.solveStep(TimeStep(1, 1000 * dt, 1000 * dt))
        moved = np.linalg.norm(dem.getField("particle_position", 0.0).values - centers, axis=1)
        ub = dem.getProperty("unbalanced_force", 0.0).value
        force = dem.getField("particle_force", 0.0).values
    # the bulk does not move; a few surface spheres perched on others (no rolling resistance) roll on
    r = S.QUICK_SPHERE_RADIUS
    assert np.quantile(moved, 0.99) < 0.02 * r                           # measured 0.005 r (both backends)
    assert moved.max() < 0.2 * r                                         # measured 0.04 r (both)
    assert ub < S.REST_TOL                                               # measured 0.003 (both)
    density = S.SOIL_MATERIAL["density"]
    weight = density * 4 / 3 * np.pi * (radii[~blocked] ** 3).sum() * S.GRAVITY[1]
    on_band = force[blocked].sum(0)
    assert on_band[1] == pytest.approx(weight, rel=5e-3)                 # measured 9e-4 (both)
    assert np.abs(on_band[[0, 2]]).max() < 3e-3 * abs(weight)           # measured 4e-4


def test_packing_is_cached_by_its_inputs(packing):
    centers, radii, info, cache = packing
    assert not info["cached"]
    again_c, again_r, again = S.soil_packing(radius=S.QUICK_SPHERE_RADIUS, cache_dir=cache, return_info=True)
    assert again["cached"] and again["cache"] == info["cache"]
    assert np.array_equal(again_c, centers) and np.array_equal(again_r, radii)
    assert len(list(cache.glob("soil_packing_*.h5"))) == 1


@pytest.mark.slow
def test_packing_is_the_same_with_the_dem_app_as_a_process(tmp_path):
    small = dict(lo=(0.0, 0.0, 0.0), hi=(0.08, 0.07, 0.08), radius=0.008, seed=3)
    local = S.soil_packing(**small, cache_dir=tmp_path / "a")
    remote = S.soil_packing(**small, cache_dir=tmp_path / "b", mode="process")
    assert np.array_equal(local[0], remote[0]) and np.array_equal(local[1], remote[1])


def test_packing_refuses_bad_inputs(tmp_path):
    with pytest.raises(InvalidInput, match="radius"):
        S.soil_packing(radius=0.05, cache_dir=tmp_path)
    with pytest.raises(InvalidInput, match="hi > lo"):
        S.soil_packing(lo=(0, 0, 0), hi=(1, -1, 1), cache_dir=tmp_path)
    with pytest.raises(InvalidInput, match="rel_fuzz"):
        S.soil_packing(rel_fuzz=0.7, cache_dir=tmp_path)
