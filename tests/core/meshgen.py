"""Small test meshes of every supported cell type: distorted but valid, several cells, and points inside them."""
from __future__ import annotations

import numpy as np

from mupif_lite import Mesh
from mupif_lite.shapes import HEX27_GRID_INDEX, REFERENCE_CELLS

# Node order of the 6 tetrahedra of a cube around its 0-6 diagonal (Kuhn split), on hex8 (VTK) corners.
_KUHN = np.array([[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]])
_TET10_EDGES = ((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))


def _grid_points(n: int, rng: np.random.Generator, distortion: float, dim: int = 3) -> np.ndarray:
    g = np.linspace(0.0, 1.0, n + 1)
    pts = np.stack([a.ravel() for a in np.meshgrid(*([g] * dim), indexing="ij")], axis=1)
    pts = pts + rng.uniform(-distortion, distortion, pts.shape) / n
    return pts


def hex_mesh(n: int = 3, rng: np.random.Generator | None = None, distortion: float = 0.2) -> Mesh:
    """n^3 hexahedra on a unit box whose nodes are moved by up to ``distortion`` cell widths (valid for < 0.25)."""
    rng = rng or np.random.default_rng(0)
    pts = _grid_points(n, rng, distortion)
    idx = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    i, j, k = (a.ravel() for a in np.meshgrid(*([np.arange(n)] * 3), indexing="ij"))
    conn = np.stack([idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                     idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)], axis=1)
    return Mesh(pts, [("hexahedron", conn)])


def tet_mesh(n: int = 3, rng: np.random.Generator | None = None, distortion: float = 0.1) -> Mesh:
    """Each (distorted) hexahedron of :func:`hex_mesh` split into 6 tetrahedra."""
    h = hex_mesh(n, rng, distortion)
    conn = h.cells[0][1][:, _KUHN].reshape(-1, 4)
    return Mesh(h.points, [("tetra", conn)])


def tet10_mesh(n: int = 2, rng: np.random.Generator | None = None, distortion: float = 0.1,
               curvature: float = 0.0) -> Mesh:
    """tet4 mesh with one node per edge; ``curvature`` > 0 moves mid-edge nodes (curved, isoparametric cells)."""
    rng = rng or np.random.default_rng(0)
    t = tet_mesh(n, rng, distortion)
    tets = t.cells[0][1]
    edges = np.sort(np.stack([tets[:, [a, b]] for a, b in _TET10_EDGES], axis=1).reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = 0.5 * (t.points[unique[:, 0]] + t.points[unique[:, 1]])
    mid = mid + rng.uniform(-curvature, curvature, mid.shape) / n
    conn = np.hstack([tets, len(t.points) + inverse.reshape(len(tets), 6)])
    return Mesh(np.vstack([t.points, mid]), [("tetra10", conn)])


def hex27_mesh(n: int = 2, rng: np.random.Generator | None = None, distortion: float = 0.06) -> Mesh:
    """n^3 triquadratic bricks on a unit box: every node of the (2n+1)^3 grid (corners, edge, face and
    centre nodes alike) moved by up to ``distortion`` cell widths, so edges and faces are curved."""
    rng = rng or np.random.default_rng(0)
    m = 2 * n + 1
    g = np.linspace(0.0, 1.0, m)
    pts = np.stack([a.ravel() for a in np.meshgrid(g, g, g, indexing="ij")], axis=1)
    pts = pts + rng.uniform(-distortion, distortion, pts.shape) / n
    i, j, k = (a.ravel() for a in np.meshgrid(*([np.arange(n)] * 3), indexing="ij"))
    gx, gy, gz = (2 * c[:, None] + HEX27_GRID_INDEX[None, :, a] for a, c in enumerate((i, j, k)))
    return Mesh(pts, [("hexahedron27", (gx * m + gy) * m + gz)])


def _surface(n: int, rng: np.random.Generator, distortion: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of a bumpy surface z = f(x, y) over an n x n grid, and its quads (counter-clockwise)."""
    pts2 = _grid_points(n, rng, distortion, dim=2)
    z = 0.2 * np.sin(3.0 * pts2[:, 0]) * np.cos(2.0 * pts2[:, 1]) + rng.uniform(-0.05, 0.05, len(pts2)) / n
    pts = np.hstack([pts2, z[:, None]])
    idx = lambda i, j: i * (n + 1) + j  # noqa: E731
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    quads = np.stack([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)], axis=1)
    return pts, quads


def quad_mesh(n: int = 3, rng: np.random.Generator | None = None, distortion: float = 0.2) -> Mesh:
    """Non-planar bilinear quads on a bumpy surface in 3D."""
    pts, quads = _surface(n, rng or np.random.default_rng(0), distortion)
    return Mesh(pts, [("quad", quads)])


def triangle_mesh(n: int = 3, rng: np.random.Generator | None = None, distortion: float = 0.2) -> Mesh:
    """Each quad of :func:`quad_mesh` split into two triangles."""
    pts, quads = _surface(n, rng or np.random.default_rng(0), distortion)
    return Mesh(pts, [("triangle", quads[:, [0, 1, 2, 2, 3, 0]].reshape(-1, 3))])


MESHES = {
    "triangle": triangle_mesh,
    "quad": quad_mesh,
    "tetra": tet_mesh,
    "tetra10": lambda rng=None: tet10_mesh(rng=rng, curvature=0.04),
    "hexahedron": hex_mesh,
    "hexahedron27": hex27_mesh,
}


def random_reference_points(cell_type: str, count: int, rng: np.random.Generator, margin: float = 0.05) -> np.ndarray:
    """Reference coordinates at least ``margin`` (reference units) inside the reference element."""
    ref = REFERENCE_CELLS[cell_type]
    if ref.family == "simplex":
        lam = rng.dirichlet(np.ones(ref.dim + 1), size=count)
        lam = margin + (1.0 - (ref.dim + 1) * margin) * lam
        return lam[:, 1:]
    return rng.uniform(-1.0 + margin, 1.0 - margin, (count, ref.dim))


def points_in_cells(mesh: Mesh, block: int, cells: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """x(xi) of the given cells of one block."""
    name, conn = mesh.cells[block]
    n = REFERENCE_CELLS[name].n(xi)
    return np.einsum("pk,pki->pi", n, mesh.points[conn[cells]])


def min_jacobian(mesh: Mesh, samples: int = 20, rng: np.random.Generator | None = None) -> float:
    """Smallest det J (volume cells) or |n| (surface cells) over random points of every cell, for validity checks."""
    rng = rng or np.random.default_rng(1)
    worst = np.inf
    for name, conn in mesh.cells:
        ref = REFERENCE_CELLS[name]
        xi = random_reference_points(name, samples, rng, margin=0.0)
        xi = np.vstack([xi, ref.nodes])
        dn = ref.dn(xi)                                        # (q, k, d)
        jac = np.einsum("cki,qka->cqia", mesh.points[conn], dn)
        if ref.dim == 3:
            worst = min(worst, float(np.linalg.det(jac).min()))
        else:
            worst = min(worst, float(np.linalg.norm(np.cross(jac[..., 0], jac[..., 1]), axis=-1).min()))
    return worst
