"""Point location, interpolation and its transpose on every cell type.

Tolerances: coordinates, fields and forces are O(1), so 1e-12 (absolute, or relative to the sum of
magnitudes for sums over many points) leaves ~1000 ulp for rounding in Newton's method and the sums.
"""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite import Field, InvalidInput, Mesh
from mupif_lite import interpolation
from mupif_lite.interpolation import CellLocation, interpolate, locate, spread
from mupif_lite.shapes import REFERENCE_CELLS

from .meshgen import MESHES, hex_mesh, min_jacobian, points_in_cells, random_reference_points, tet10_mesh, tet_mesh

CELL_TYPES = list(MESHES)
TOL = 1e-12


def _random_points(mesh: Mesh, count: int, rng: np.random.Generator, margin: float = 0.05):
    """Points x(xi) at random reference coordinates of random cells of block 0, with the cells and xi."""
    name, conn = mesh.cells[0]
    cells = rng.integers(0, len(conn), count)
    xi = random_reference_points(name, count, rng, margin)
    return points_in_cells(mesh, 0, cells, xi), cells, xi


def _linear_field(rng: np.random.Generator):
    """A random linear field with 2 components, as a function of the points."""
    a = rng.normal(size=(3, 2))
    b = rng.normal(size=2)
    return lambda p: p @ a + b


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_meshes_are_valid(cell_type):
    assert min_jacobian(MESHES[cell_type]()) > 0


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_locate_finds_the_generating_cell_and_reference_coordinates(cell_type):
    rng = np.random.default_rng(10)
    mesh = MESHES[cell_type](rng=rng)
    x, cells, xi = _random_points(mesh, 400, rng)
    loc = locate(mesh, x)
    dim = REFERENCE_CELLS[cell_type].dim
    assert loc.found.all()
    np.testing.assert_array_equal(loc.block, 0)
    np.testing.assert_array_equal(loc.cell, cells)  # strictly interior points belong to one cell only
    np.testing.assert_allclose(loc.xi[:, :dim], xi, atol=1e-10)  # xi error ~ eps * condition of the map
    assert np.abs(loc.distance).max() < TOL


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_evaluate_is_exact_for_linear_fields(cell_type):
    rng = np.random.default_rng(11)
    mesh = MESHES[cell_type](rng=rng)
    x, _, _ = _random_points(mesh, 500, rng, margin=0.0)  # including points on faces, edges and nodes
    x = np.vstack([x, mesh.points])
    f = _linear_field(rng)
    np.testing.assert_allclose(mesh.evaluate(f(mesh.points), x), f(x), rtol=0, atol=TOL)


def test_evaluate_is_exact_for_quadratic_fields_on_straight_tet10():
    rng = np.random.default_rng(12)
    mesh = tet10_mesh(n=2, rng=rng, distortion=0.15, curvature=0.0)  # mid-edge nodes on straight edges
    quad = rng.normal(size=(3, 3))

    def f(p):
        return np.einsum("pi,ij,pj->p", p, quad, p) + p @ np.array([1.0, -2.0, 0.5]) + 3.0

    x, _, _ = _random_points(mesh, 500, rng, margin=0.0)
    np.testing.assert_allclose(mesh.evaluate(f(mesh.points), x), f(x), rtol=0, atol=TOL)


def test_quadratic_fields_are_not_exact_on_curved_tet10():
    """The reason the exactness claim above is for straight edges: on curved cells x(xi) is quadratic."""
    rng = np.random.default_rng(13)
    mesh = tet10_mesh(n=2, rng=rng, curvature=0.05)
    x, _, _ = _random_points(mesh, 200, rng)
    f = lambda p: (p ** 2).sum(axis=1)  # noqa: E731
    assert np.abs(mesh.evaluate(f(mesh.points), x) - f(x)).max() > 1e-6


def test_strongly_distorted_hexahedron_needs_and_gets_newton_iterations():
    pts = np.array([[0, 0, 0], [2, 0, 0], [1.6, 1.1, 0], [0.1, 0.7, 0],
                    [0.2, 0.1, 1.3], [1.5, 0.3, 0.8], [1.8, 1.4, 1.5], [0, 1, 1]], dtype=float)
    mesh = Mesh(pts, [("hexahedron", np.arange(8)[None, :])])
    assert min_jacobian(mesh) > 0
    rng = np.random.default_rng(14)
    xi = random_reference_points("hexahedron", 300, rng, margin=0.0)
    x = points_in_cells(mesh, 0, np.zeros(300, dtype=int), xi)
    loc = locate(mesh, x)
    np.testing.assert_allclose(loc.xi, xi, atol=1e-10)
    f = _linear_field(rng)
    np.testing.assert_allclose(interpolate(mesh, loc, f(pts)), f(x), rtol=0, atol=TOL)


def test_mixed_blocks_and_trailing_value_shapes():
    """A tet mesh plus a block of its boundary triangles (as meshio reads it), tensor-valued nodal data."""
    rng = np.random.default_rng(15)
    t = tet_mesh(n=2, rng=rng)
    tets = t.cells[0][1]
    faces = np.sort(np.vstack([tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]], tets[:, [1, 2, 3]]]), axis=1)
    uniq, counts = np.unique(faces, axis=0, return_counts=True)
    mesh = Mesh(t.points, [("tetra", tets), ("triangle", uniq[counts == 1])])
    x_in, _, _ = _random_points(mesh, 200, rng, margin=0.0)
    xi_tri = random_reference_points("triangle", 100, rng, margin=0.0)
    x_on = points_in_cells(mesh, 1, rng.integers(0, len(mesh.cells[1][1]), 100), xi_tri)
    x = np.vstack([x_in, x_on])
    a = rng.normal(size=(3, 2, 3))
    values = np.einsum("pi,ijk->pjk", mesh.points, a) + 1.0
    got = mesh.evaluate(values, x)
    assert got.shape == (300, 2, 3)
    np.testing.assert_allclose(got, np.einsum("pi,ijk->pjk", x, a) + 1.0, atol=TOL)
    loc = mesh.locate(x)
    assert set(np.unique(loc.block)) <= {0, 1}
    assert (loc.block[:200] == 0).mean() > 0.9  # interior points of the volume are in tetrahedra


@pytest.mark.parametrize("cells", [("triangle", [[0, 1, 2], [0, 2, 3]]), ("quad", [[0, 1, 2, 3]])])
def test_plane_mesh_accepts_2d_points(cells):
    pts = np.array([[0, 0], [1, 0], [1.2, 1], [0, 0.8]], dtype=float)
    mesh = Mesh(pts, [cells])
    values = 2.0 * mesh.points[:, 0] - mesh.points[:, 1]
    q = np.array([[0.25, 0.5], [0.9, 0.1], [1.2, 1.0]])
    np.testing.assert_allclose(mesh.evaluate(values, q), 2 * q[:, 0] - q[:, 1], atol=TOL)
    np.testing.assert_array_equal(mesh.locate(q).distance, 0.0)


# --- the transpose: conservation and adjointness ------------------------------------------------------
# For a point force F at x spread as f_k = N_k(xi) F: sum_k f_k = F (partition of unity), and
# sum_k x_k x f_k = (sum_k N_k x_k) x F = x(xi) x F, because every isoparametric cell maps xi by the same
# shape functions. So force AND moment about any point are exact on all five cell types, distorted hex8
# and curved tet10 included (for surface cells, the moment is the one of the force moved to its projection).

@pytest.mark.parametrize("cell_type", CELL_TYPES + ["hexahedron-affine"])
def test_spread_conserves_force_and_moment(cell_type):
    rng = np.random.default_rng(20)
    mesh = hex_mesh(rng=rng, distortion=0.0) if cell_type == "hexahedron-affine" else MESHES[cell_type](rng=rng)
    x, _, _ = _random_points(mesh, 1000, rng, margin=0.0)
    forces = rng.normal(size=(len(x), 3))
    nodal = mesh.spread(x, forces)
    scale = np.abs(forces).sum()
    np.testing.assert_allclose(nodal.sum(axis=0), forces.sum(axis=0), rtol=0, atol=TOL * scale)
    for centre in (np.zeros(3), rng.normal(size=3) * 10):
        m_nodes = np.cross(mesh.points - centre, nodal).sum(axis=0)
        m_points = np.cross(x - centre, forces).sum(axis=0)
        np.testing.assert_allclose(m_nodes, m_points, rtol=0, atol=TOL * scale * (1 + np.abs(centre).max()))


@pytest.mark.parametrize("cell_type", ["triangle", "quad"])
def test_off_surface_points_are_projected_with_their_signed_distance(cell_type):
    rng = np.random.default_rng(21)
    mesh = MESHES[cell_type](rng=rng)
    on, cells, _ = _random_points(mesh, 300, rng, margin=0.1)
    loc_on = locate(mesh, on)
    normals = _normals(mesh, loc_on)
    offset = rng.uniform(-0.01, 0.01, len(on))
    off = on + offset[:, None] * normals
    with pytest.raises(InvalidInput, match="lies in no cell"):
        locate(mesh, off)  # default normal_tol = tol = 1e-9 of the cell size
    loc = locate(mesh, off, normal_tol=0.1)
    np.testing.assert_array_equal(loc.cell, cells)
    np.testing.assert_allclose(loc.distance, offset, atol=1e-12)
    np.testing.assert_allclose(interpolate(mesh, loc, mesh.points), on, atol=1e-12)  # the projection
    forces = rng.normal(size=(len(off), 3))
    nodal = spread(mesh, loc, forces)
    np.testing.assert_allclose(np.cross(mesh.points, nodal).sum(0), np.cross(on, forces).sum(0), atol=1e-12 * np.abs(forces).sum())


@pytest.mark.parametrize("cell_type", ["triangle", "quad"])
def test_points_above_a_convex_ridge_go_to_the_ridge(cell_type):
    """Projected onto either face, a point above a ridge lands outside both: the nearest edge point is taken."""
    h = 0.3  # the roof y = h - h |x|, both faces' normals pointing up (+z x ...)
    pts = np.array([[-1, 0, 0], [0, 0, h], [0, 1, h], [-1, 1, 0], [1, 0, 0], [1, 1, 0]], dtype=float)
    pts = pts[:, [0, 1, 2]]
    if cell_type == "quad":
        cells = [("quad", [[0, 1, 2, 3], [1, 4, 5, 2]])]
    else:
        cells = [("triangle", [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])]
    mesh = Mesh(pts, cells)
    ridge = np.array([[0.0, 0.25, h], [0.0, 0.7, h]])
    above = ridge + [0.0, 0.0, 0.02]
    loc = locate(mesh, above, normal_tol=0.1)
    np.testing.assert_allclose(np.abs(loc.distance), 0.02, atol=1e-12)
    np.testing.assert_allclose(interpolate(mesh, loc, mesh.points), ridge, atol=1e-12)
    forces = np.array([[0.0, 0.0, -1.0], [1.0, 2.0, -3.0]])
    nodal = spread(mesh, loc, forces)
    np.testing.assert_allclose(nodal.sum(0), forces.sum(0), atol=1e-12)
    np.testing.assert_allclose(np.cross(mesh.points, nodal).sum(0), np.cross(ridge, forces).sum(0), atol=1e-12)
    with pytest.raises(InvalidInput):
        locate(mesh, above, normal_tol=0.01)  # 0.02 is more than 1 % of the cell size (~1.5)


def _normals(mesh: Mesh, loc: CellLocation) -> np.ndarray:
    name, conn = mesh.cells[0]
    ref = REFERENCE_CELLS[name]
    jac = np.einsum("pki,pka->pia", mesh.points[conn[loc.cell]], ref.dn(loc.xi[:, :2]))
    n = np.cross(jac[:, :, 0], jac[:, :, 1])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize("cell_type", CELL_TYPES)
def test_spread_is_the_adjoint_of_interpolate(cell_type):
    rng = np.random.default_rng(22)
    mesh = MESHES[cell_type](rng=rng)
    x, _, _ = _random_points(mesh, 700, rng, margin=0.0)
    loc = locate(mesh, x)
    u = rng.normal(size=(mesh.n_points, 3))
    f = rng.normal(size=(len(x), 3))
    lhs = np.sum(spread(mesh, loc, f) * u)
    rhs = np.sum(f * interpolate(mesh, loc, u))
    assert abs(lhs - rhs) <= TOL * np.abs(f).sum() * np.abs(u).max()
    dense = loc.matrix().toarray()
    np.testing.assert_allclose(dense @ u, interpolate(mesh, loc, u), atol=TOL)
    np.testing.assert_allclose(dense.T @ f, spread(mesh, loc, f), atol=TOL)


# --- bad input ------------------------------------------------------------------------------------------

def test_point_outside_raises_naming_it():
    mesh = hex_mesh(n=2, distortion=0.0)
    pts = np.array([[0.5, 0.5, 0.5], [0.1, 0.2, 0.3], [1.5, 0.5, 0.5], [2.0, 2.0, 2.0]])
    with pytest.raises(InvalidInput, match=r"point 2 at \[1.5, 0.5, 0.5\] lies in no cell.*2 of 4 points missed"):
        mesh.evaluate(np.zeros(mesh.n_points), pts)
    loc = locate(mesh, pts, allow_outside=True)
    np.testing.assert_array_equal(loc.found, [True, True, False, False])
    np.testing.assert_array_equal(loc.global_cell[2:], -1)
    values = interpolate(mesh, loc, mesh.points)
    assert np.isnan(values[2:]).all() and np.isfinite(values[:2]).all()
    with pytest.raises(InvalidInput, match="point 2 was not located"):
        spread(mesh, loc, np.ones((4, 3)))
    forces = np.array([[1.0, 1, 1], [1, 1, 1], [np.nan, np.inf, 1], [1, 1, 1]])
    nodal = spread(mesh, loc, forces, drop_outside=True)
    np.testing.assert_allclose(nodal.sum(axis=0), [2.0, 2.0, 2.0], atol=TOL)  # the NaN of a dropped point too
    np.testing.assert_allclose(mesh.spread(pts, forces, allow_outside=True), nodal, atol=TOL)
    assert np.isnan(mesh.evaluate(mesh.points, pts, allow_outside=True)[2:]).all()


def test_tolerance_decides_points_just_outside():
    mesh = hex_mesh(n=2, distortion=0.0)
    just_out = np.array([[1.0 + 1e-12, 0.3, 0.3]])
    further = np.array([[1.0 + 1e-6, 0.3, 0.3]])
    assert locate(mesh, just_out).found.all()
    with pytest.raises(InvalidInput):
        locate(mesh, further)
    assert locate(mesh, further, tol=1e-5).found.all()


@pytest.mark.parametrize("bad, message", [
    (np.zeros((3, 4)), "shape"),
    (np.array([[0.1, 0.1, np.nan]]), "point 0 is not finite"),
])
def test_bad_points_are_rejected(bad, message):
    with pytest.raises(InvalidInput, match=message):
        locate(hex_mesh(n=1), bad)


def test_location_from_another_mesh_or_wrong_values_are_rejected():
    a, b = hex_mesh(n=2), hex_mesh(n=3)
    loc = locate(a, np.array([[0.5, 0.5, 0.5]]))
    with pytest.raises(InvalidInput, match="another mesh"):
        interpolate(b, loc, np.zeros(b.n_points))
    with pytest.raises(InvalidInput, match="one row per mesh point"):
        interpolate(a, loc, np.zeros(a.n_points + 1))
    with pytest.raises(InvalidInput, match="one row per located point"):
        spread(a, loc, np.zeros((2, 3)))
    with pytest.raises(InvalidInput, match="tol"):
        locate(a, np.zeros((1, 3)), tol=-1.0)


def test_field_evaluate_uses_its_mesh():
    mesh = tet_mesh(n=2)
    u = np.stack([mesh.points[:, 0], 2 * mesh.points[:, 1], -mesh.points[:, 2]], axis=1)
    f = Field("displacement", u, mesh=mesh)
    q = np.array([[0.3, 0.4, 0.5], [0.6, 0.5, 0.45]])
    np.testing.assert_allclose(f.evaluate(q), q * [1, 2, -1], atol=TOL)


def test_search_structure_is_built_once_per_mesh():
    mesh = tet_mesh(n=3)
    rng = np.random.default_rng(30)
    x, _, _ = _random_points(mesh, 50, rng)
    locate(mesh, x)
    grid = interpolation._CACHE[mesh]
    first = dict(grid)
    for _ in range(3):
        locate(mesh, x)
        mesh.evaluate(np.zeros(mesh.n_points), x, tol=1e-8)
    assert interpolation._CACHE[mesh] == first and len(first) == 1
    assert all(interpolation._CACHE[mesh][k] is v for k, v in first.items())


def test_empty_mesh_and_empty_points():
    mesh = hex_mesh(n=1)
    loc = locate(mesh, np.zeros((0, 3)))
    assert loc.n_points == 0 and interpolate(mesh, loc, mesh.points).shape == (0, 3)
    assert spread(mesh, loc, np.zeros((0, 3))).shape == (mesh.n_points, 3)
    empty = Mesh(np.zeros((0, 3)), [])
    with pytest.raises(InvalidInput, match="lies in no cell"):
        locate(empty, np.zeros((1, 3)))


# --- search-structure corner cases ----------------------------------------------------------------------

def test_curved_tet10_edge_bulging_beyond_its_nodes_is_found():
    """The node bounding box does not contain a curved cell; the Bernstein control net's box does."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    mid = np.array([(v[a] + v[b]) / 2 for a, b in [(0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3)]])
    mid[0] += [0.3, -0.2, 0.0]  # edge 0-1 bows out to y < 0 and past x = 1
    mesh = Mesh(np.vstack([v, mid]), [("tetra10", np.arange(10)[None, :])])
    assert min_jacobian(mesh) > 0
    xi = np.array([[0.92, 0.0, 0.0], [0.5, 0.0, 0.0], [0.3, 0.2, 0.1]])
    x = points_in_cells(mesh, 0, np.zeros(3, dtype=int), xi)
    assert x[0, 0] > 1.0 and x[1, 1] < 0.0  # outside the nodes' box
    loc = locate(mesh, x)
    np.testing.assert_allclose(loc.xi, xi, atol=1e-10)


def test_strongly_curved_tet10_mesh_is_still_exact_for_linear_fields():
    rng = np.random.default_rng(40)
    mesh = tet10_mesh(n=2, rng=rng, distortion=0.05, curvature=0.08)  # near the validity limit
    assert min_jacobian(mesh) > 0
    x, cells, xi = _random_points(mesh, 500, rng, margin=0.02)
    loc = locate(mesh, x)
    np.testing.assert_array_equal(loc.cell, cells)
    f = _linear_field(rng)
    np.testing.assert_allclose(interpolate(mesh, loc, f(mesh.points)), f(x), atol=TOL)


def test_graded_mesh_with_a_few_huge_cells():
    """Bins are sized on the median cell; a cell covering many bins must not blow the structure up."""
    rng = np.random.default_rng(41)
    small = tet_mesh(n=6, rng=rng, distortion=0.0)
    big_pts = np.array([[1, 0, 0], [50, 0, 0], [1, 50, 0], [1, 0, 50]], dtype=float)
    pts = np.vstack([small.points, big_pts])
    n = small.n_points
    mesh = Mesh(pts, [("tetra", np.vstack([small.cells[0][1], [[n, n + 1, n + 2, n + 3]]]))])
    grid = interpolation._grid(mesh, 1e-9)
    assert len(grid.bin_cells) <= interpolation._MAX_BIN_ENTRIES_PER_CELL * mesh.n_cells + 1024
    x = np.array([[0.5, 0.5, 0.5], [5.0, 5.0, 5.0], [1.0 + 1e-3, 1.0, 1.0]])
    loc = locate(mesh, x)
    np.testing.assert_array_equal(loc.global_cell[1:], mesh.n_cells - 1)
    np.testing.assert_allclose(interpolate(mesh, loc, mesh.points), x, atol=1e-12 * 50)


def test_small_cells_far_from_the_origin_keep_their_accuracy():
    """Newton works in cell-local coordinates, so its steps converge below the 1e-8 stopping threshold even
    though the points themselves carry eps * 1e6 = 2e-10 of rounding, 1e-6 of a 1.7e-4 half-cell."""
    rng = np.random.default_rng(42)
    base = hex_mesh(n=3, rng=rng)
    mesh = Mesh(1e6 + 1e-3 * base.points, base.cells)
    xi = random_reference_points("hexahedron", 200, rng)
    cells = rng.integers(0, mesh.n_cells, 200)
    x = points_in_cells(mesh, 0, cells, xi)
    loc = locate(mesh, x)
    np.testing.assert_array_equal(loc.cell, cells)
    np.testing.assert_allclose(loc.xi, xi, atol=1e-5)


# --- completeness: the search neither misses a containing cell nor accepts a point no cell contains -----

def _brute_force_inside(mesh: Mesh, x: np.ndarray, tol: float) -> np.ndarray:
    """For every point, is there a cell whose map inverts to xi inside (grown by tol)? All pairs, no search.
    Tetrahedra by an explicit barycentric solve (independent of the module); others by its Newton."""
    name, conn = mesh.cells[0]
    ref = REFERENCE_CELLS[name]
    xyz = mesh.points[conn]
    p, m = len(x), len(conn)
    cell = np.repeat(np.arange(m), p)
    pt = np.tile(np.arange(p), m)
    if name == "tetra":
        jac = (xyz[:, 1:] - xyz[:, :1]).transpose(0, 2, 1)
        xi = np.linalg.solve(jac[cell], (x[pt] - xyz[cell, 0])[:, :, None])[:, :, 0]
        ok = np.ones(len(pt), dtype=bool)
    else:
        xi, _, ok = interpolation._invert_map(ref, xyz[cell], x[pt])
    inside = ok & (interpolation._violation(ref, xi) <= tol)
    return inside.reshape(m, p).any(axis=0)


@pytest.mark.parametrize("cell_type", ["tetra", "tetra10", "hexahedron", "hexahedron27"])
def test_search_agrees_with_brute_force(cell_type):
    rng = np.random.default_rng(50)
    mesh = MESHES[cell_type](rng=rng)
    lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
    x = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), (400, 3))
    loc = locate(mesh, x, tol=1e-9, allow_outside=True)
    expected = _brute_force_inside(mesh, x, 1e-9)
    assert 50 < expected.sum() < 390  # both kinds of points are present
    np.testing.assert_array_equal(loc.found, expected)
    np.testing.assert_allclose(interpolate(mesh, loc, mesh.points)[loc.found], x[loc.found], atol=TOL)
