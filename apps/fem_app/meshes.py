"""Structured box meshes for tests and benchmarks: the hex8/tet4/tet10 generators of
:mod:`mupif_lite.meshgen` plus hex20 and hex27, as (points, connectivity) pairs."""
from __future__ import annotations

import numpy as np

from mupif_lite.errors import InvalidInput
from mupif_lite.meshgen import box_hex8, hex_to_tet4, tet4_to_tet10  # noqa: F401 (re-exported)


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


def box_hex20(size: tuple[float, float, float], divisions: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Serendipity bricks (VTK_QUADRATIC_HEXAHEDRON order): the hex27 box without face and body centres."""
    points, conn27 = box_hex27(size, divisions)
    conn = conn27[:, :20]
    used = np.unique(conn)
    renumber = np.full(len(points), -1, np.int64)
    renumber[used] = np.arange(len(used))
    return points[used], renumber[conn]


def box_mesh(element: str, size: tuple[float, float, float], divisions: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Points and connectivity of a box in ``hexahedron``, ``hexahedron20``, ``hexahedron27``, ``tetra`` or
    ``tetra10`` cells."""
    if element in ("hexahedron27", "hex27"):
        return box_hex27(size, divisions)
    if element in ("hexahedron20", "hex20"):
        return box_hex20(size, divisions)
    points, hexes = box_hex8(size, divisions)
    if element in ("hexahedron", "hex8"):
        return points, hexes
    tets = hex_to_tet4(points, hexes)
    if element in ("tetra", "tet4"):
        return points, tets
    if element in ("tetra10", "tet10"):
        return tet4_to_tet10(points, tets)
    raise InvalidInput(f"box mesh: element {element!r} is not one of hexahedron, hexahedron20, hexahedron27, tetra, tetra10")
