"""Structured box meshes (VTK node order, positive orientation) for tests and benchmarks."""
from __future__ import annotations

import numpy as np

from mupif_lite.errors import InvalidInput

# Kuhn subdivision of a hexahedron (VTK local numbering) into 6 tetrahedra around the 0-6 diagonal
_KUHN = np.array([[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]])
TET10_EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))


def box_hex8(size: tuple[float, float, float], divisions: tuple[int, int, int],
             origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    nx, ny, nz = (int(n) for n in divisions)
    if min(nx, ny, nz) < 1:
        raise InvalidInput(f"box mesh: divisions must be >= 1, got {divisions}")
    xs = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, (nx, ny, nz))]
    x, y, z = np.meshgrid(*xs, indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    node = np.arange(len(points)).reshape(nx + 1, ny + 1, nz + 1)
    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    conn = np.stack([node[i, j, k], node[i + 1, j, k], node[i + 1, j + 1, k], node[i, j + 1, k],
                     node[i, j, k + 1], node[i + 1, j, k + 1], node[i + 1, j + 1, k + 1], node[i, j + 1, k + 1]], axis=1)
    return points, conn


def orient_tets(points: np.ndarray, conn: np.ndarray) -> np.ndarray:
    """Swap nodes 1 and 2 of negatively oriented tetrahedra (OOFEM's LTRSpace needs positive volume)."""
    x = points[conn[:, :4]]
    vol = np.einsum("ei,ei->e", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))
    conn = conn.copy()
    neg = vol < 0
    conn[neg, 1], conn[neg, 2] = conn[neg, 2].copy(), conn[neg, 1].copy()
    if conn.shape[1] == 10:  # edges (0,1)<->(0,2) and (1,3)<->(2,3) swap with nodes 1, 2
        conn[neg, 4], conn[neg, 6] = conn[neg, 6].copy(), conn[neg, 4].copy()
        conn[neg, 8], conn[neg, 9] = conn[neg, 9].copy(), conn[neg, 8].copy()
    return conn


def hex_to_tet4(points: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    return orient_tets(points, hexes[:, _KUHN].reshape(-1, 4))


def tet4_to_tet10(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add mid-edge nodes (straight edges) in VTK_QUADRATIC_TETRA order."""
    edges = np.stack([np.sort(tets[:, list(e)], axis=1) for e in TET10_EDGES], axis=1)  # (ne, 6, 2)
    uniq, inv = np.unique(edges.reshape(-1, 2), axis=0, return_inverse=True)
    mid = 0.5 * (points[uniq[:, 0]] + points[uniq[:, 1]])
    conn = np.hstack([tets, len(points) + inv.reshape(-1, 6)])
    return np.vstack([points, mid]), conn


def box_hex27(size: tuple[float, float, float], divisions: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Triquadratic bricks (straight edges) in VTK_TRIQUADRATIC_HEXAHEDRON order."""
    from .elements import HEX27
    nx, ny, nz = (int(n) for n in divisions)
    points, _ = box_hex8(size, (2 * nx, 2 * ny, 2 * nz))
    node = np.arange(len(points)).reshape(2 * nx + 1, 2 * ny + 1, 2 * nz + 1)
    off = (HEX27.node_coords + 1).astype(int)                      # (27, 3) in 0, 1, 2
    i, j, k = (2 * a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    conn = node[i[:, None] + off[:, 0], j[:, None] + off[:, 1], k[:, None] + off[:, 2]]
    return points, conn


def box_mesh(element: str, size: tuple[float, float, float], divisions: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Points and connectivity of a box in ``hexahedron``, ``tetra`` or ``tetra10`` cells."""
    if element in ("hexahedron27", "hex27"):
        return box_hex27(size, divisions)
    points, hexes = box_hex8(size, divisions)
    if element in ("hexahedron", "hex8"):
        return points, hexes
    tets = hex_to_tet4(points, hexes)
    if element in ("tetra", "tet4"):
        return points, tets
    if element in ("tetra10", "tet10"):
        return tet4_to_tet10(points, tets)
    raise InvalidInput(f"box mesh: element {element!r} is not one of hexahedron, hexahedron27, tetra, tetra10")
