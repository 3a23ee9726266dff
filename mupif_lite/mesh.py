"""Mesh: points plus blocks of cells, with point location, interpolation and its transpose.

Cell types use meshio's names and VTK node order (which is OOFEM's LTRSpace/LSpace order):
``triangle`` (tri3), ``quad`` (quad4), ``tetra`` (tet4), ``tetra10`` (tet10), ``hexahedron`` (hex8),
``hexahedron27`` (hex27).
A mesh is immutable by convention; its :attr:`content_hash` lets the transport send it once and refer
to it afterwards.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidInput

CELL_ALIASES = {
    "tri3": "triangle", "triangle": "triangle",
    "quad4": "quad", "quad": "quad",
    "tet4": "tetra", "tetra": "tetra",
    "tet10": "tetra10", "tetra10": "tetra10",
    "hex8": "hexahedron", "hexahedron": "hexahedron",
    "hex27": "hexahedron27", "hexahedron27": "hexahedron27",
}
NODES_PER_CELL = {"triangle": 3, "quad": 4, "tetra": 4, "tetra10": 10, "hexahedron": 8, "hexahedron27": 27}


@dataclass(eq=False)
class Mesh:
    """``points`` (n, 3) float64; ``cells`` a list of ``(cell_type, connectivity (m, k) int64)``.

    Two tetrahedra of a unit cube's corner; a point force spread onto the nodes keeps its resultant:

    >>> import numpy as np
    >>> corners = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]
    >>> mesh = Mesh(corners, [("tet4", [[0, 1, 2, 3], [1, 2, 3, 4]])])
    >>> mesh.n_points, mesh.n_cells, mesh.cells[0][0]
    (5, 2, 'tetra')
    >>> x = np.array([[0.2, 0.2, 0.2], [0.6, 0.6, 0.6]])
    >>> mesh.evaluate(mesh.points, x)           # interpolating the coordinates is exact
    array([[0.2, 0.2, 0.2],
           [0.6, 0.6, 0.6]])
    >>> nodal = mesh.spread(x, np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -2.0]]))
    >>> nodal.sum(axis=0)
    array([ 0.,  0., -3.])
    >>> len(mesh.content_hash)                  # the same in every process: meshes travel once, then by hash
    32
    """

    points: np.ndarray
    cells: list[tuple[str, np.ndarray]]
    _hash: str | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise InvalidInput(f"Mesh.points: expected shape (n, 3) or (n, 2), got {pts.shape}")
        if pts.shape[1] == 2:
            pts = np.hstack([pts, np.zeros((len(pts), 1))])
        self.points = np.ascontiguousarray(pts)
        blocks = []
        for cell_type, conn in self.cells:
            name = CELL_ALIASES.get(cell_type)
            if name is None:
                raise InvalidInput(f"Mesh.cells: cell type {cell_type!r} not supported; expected one of {sorted(CELL_ALIASES)}")
            conn = np.ascontiguousarray(conn, dtype=np.int64)
            k = NODES_PER_CELL[name]
            if conn.ndim != 2 or conn.shape[1] != k:
                raise InvalidInput(f"Mesh.cells: {name} connectivity must have shape (m, {k}), got {conn.shape}")
            if conn.size and (conn.min() < 0 or conn.max() >= len(pts)):
                raise InvalidInput(f"Mesh.cells: {name} connectivity refers to nodes outside 0..{len(pts) - 1}")
            blocks.append((name, conn))
        self.cells = blocks

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_cells(self) -> int:
        return sum(len(c) for _, c in self.cells)

    @property
    def content_hash(self) -> str:
        """blake2b of points and connectivity: equal meshes have equal hashes in every process."""
        if self._hash is None:
            h = hashlib.blake2b(digest_size=16)
            h.update(self.points.tobytes())
            for name, conn in self.cells:
                h.update(name.encode())
                h.update(conn.tobytes())
            self._hash = h.hexdigest()
        return self._hash

    def evaluate(self, values: np.ndarray, points: np.ndarray, tol: float = 1e-9, *, normal_tol: float | None = None,
                 allow_outside: bool = False) -> np.ndarray:
        """Interpolate the nodal field ``values`` (n_points, ...) at ``points`` (p, 3); see :func:`locate`
        (:mod:`mupif_lite.interpolation`) for the tolerances. Points outside get NaN if ``allow_outside``."""
        from .interpolation import locate, interpolate
        loc = locate(self, points, tol=tol, normal_tol=normal_tol, allow_outside=allow_outside)
        return interpolate(self, loc, values)

    def locate(self, points: np.ndarray, tol: float = 1e-9, *, normal_tol: float | None = None,
               allow_outside: bool = False):
        """Find the cell and reference coordinates of each point (see :mod:`mupif_lite.interpolation`)."""
        from .interpolation import locate
        return locate(self, points, tol=tol, normal_tol=normal_tol, allow_outside=allow_outside)

    def spread(self, points: np.ndarray, forces: np.ndarray, tol: float = 1e-9, *, normal_tol: float | None = None,
               allow_outside: bool = False) -> np.ndarray:
        """Transpose of :meth:`evaluate`: point forces (p, ...) -> nodal forces (n_points, ...), conserving force
        and moment. Forces at points outside are dropped if ``allow_outside``, else an error."""
        from .interpolation import locate, spread
        loc = locate(self, points, tol=tol, normal_tol=normal_tol, allow_outside=allow_outside)
        return spread(self, loc, forces, drop_outside=allow_outside)

    def to_meshio(self):
        import meshio
        return meshio.Mesh(self.points, [(n, c) for n, c in self.cells])

    @classmethod
    def from_meshio(cls, m) -> "Mesh":
        return cls(m.points, [(b.type, b.data) for b in m.cells if b.type in CELL_ALIASES])
