"""Reference shape functions of the supported cells, in meshio / VTK node order, vectorised over points.

Reference elements:

- ``triangle`` (tri3), ``tetra`` (tet4), ``tetra10`` (tet10): the unit simplex, ``xi_i >= 0``, ``sum xi <= 1``.
  tet10 (VTK_QUADRATIC_TETRA): vertices 0..3, then the mid-edge nodes of edges 01, 12, 20, 03, 13, 23.
- ``quad`` (quad4), ``hexahedron`` (hex8): the cube ``[-1, 1]^d``; VTK order, counter-clockwise bottom face
  first (hex8: nodes 0..3 at ``zeta = -1``, 4..7 above them at ``zeta = +1``).

All functions take reference coordinates ``xi`` of shape (p, d) and return arrays with a leading p axis.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import InvalidInput
from .mesh import CELL_ALIASES

TET10_EDGES = ((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))
_QUAD_SIGNS = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
_HEX_SIGNS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                       [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float)


def _barycentric(xi: np.ndarray) -> np.ndarray:
    """(p, d) simplex coordinates -> (p, d + 1) barycentric coordinates ``[1 - sum xi, xi_0, ...]``."""
    return np.hstack([1.0 - xi.sum(axis=1, keepdims=True), xi])


def _barycentric_gradient(dim: int) -> np.ndarray:
    """d L_j / d xi_a as a (d + 1, d) matrix."""
    return np.vstack([-np.ones((1, dim)), np.eye(dim)])


def _linear_simplex_n(xi: np.ndarray) -> np.ndarray:
    return _barycentric(xi)


def _linear_simplex_dn(xi: np.ndarray) -> np.ndarray:
    g = _barycentric_gradient(xi.shape[1])
    return np.broadcast_to(g, (len(xi),) + g.shape).copy()


_E0 = np.array([i for i, _ in TET10_EDGES])
_E1 = np.array([j for _, j in TET10_EDGES])
_G3 = _barycentric_gradient(3)  # (4, 3)


def _tet10_n(xi: np.ndarray) -> np.ndarray:
    lam = _barycentric(xi)
    out = np.empty((len(xi), 10))
    out[:, :4] = lam * (2.0 * lam - 1.0)
    out[:, 4:] = 4.0 * lam[:, _E0] * lam[:, _E1]
    return out


def _tet10_dn(xi: np.ndarray) -> np.ndarray:
    lam = _barycentric(xi)
    out = np.empty((len(xi), 10, 3))
    out[:, :4] = (4.0 * lam - 1.0)[:, :, None] * _G3
    out[:, 4:] = 4.0 * (lam[:, _E1, None] * _G3[_E0] + lam[:, _E0, None] * _G3[_E1])
    return out


def _tensor_factors(signs: np.ndarray, xi: np.ndarray) -> list[np.ndarray]:
    """The 1D factors ``(1 + s_a xi_a) / 2`` of each node, one (p, k) array per axis."""
    return [0.5 * (1.0 + xi[:, a, None] * signs[None, :, a]) for a in range(signs.shape[1])]


def _tensor_n(signs: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    def n(xi: np.ndarray) -> np.ndarray:
        f = _tensor_factors(signs, xi)
        out = f[0] * f[1]
        return out * f[2] if len(f) == 3 else out
    return n


def _tensor_dn(signs: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    half = 0.5 * signs

    def dn(xi: np.ndarray) -> np.ndarray:
        f = _tensor_factors(signs, xi)
        out = np.empty(f[0].shape + (len(f),))
        if len(f) == 2:
            out[:, :, 0] = half[:, 0] * f[1]
            out[:, :, 1] = half[:, 1] * f[0]
        else:
            out[:, :, 0] = half[:, 0] * f[1] * f[2]
            out[:, :, 1] = half[:, 1] * f[0] * f[2]
            out[:, :, 2] = half[:, 2] * f[0] * f[1]
        return out
    return dn


@dataclass(frozen=True)
class ReferenceCell:
    """One cell type: its reference dimension, node coordinates and shape functions.

    >>> import numpy as np
    >>> tet = REFERENCE_CELLS["tetra"]
    >>> tet.n_nodes, tet.family, tet.affine
    (4, 'simplex', True)
    >>> tet.n(tet.centroid[None, :])            # (points, nodes): equal weights at the centroid
    array([[0.25, 0.25, 0.25, 0.25]])
    >>> hex27 = REFERENCE_CELLS["hexahedron27"]
    >>> bool(np.allclose(hex27.n(hex27.nodes), np.eye(27)))   # 1 at its own node, 0 at the others
    True
    """

    name: str
    dim: int
    family: str          # "simplex" or "cube"
    nodes: np.ndarray    # (k, dim) reference coordinates of the nodes
    affine: bool         # the isoparametric map is affine (one Newton step inverts it exactly)
    n: Callable[[np.ndarray], np.ndarray]
    dn: Callable[[np.ndarray], np.ndarray]

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def centroid(self) -> np.ndarray:
        return self.nodes[: self.dim + 1].mean(axis=0) if self.family == "simplex" else np.zeros(self.dim)


# hex27: VTK_TRIQUADRATIC_HEXAHEDRON order (corners, the 12 edge midpoints, the 6 face centres, the centre)
HEX27_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
HEX27_NODES = np.vstack([_HEX_SIGNS, [(_HEX_SIGNS[a] + _HEX_SIGNS[b]) / 2 for a, b in HEX27_EDGES],
                         [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], [[0, 0, 0]]])
HEX27_GRID_INDEX = (HEX27_NODES + 1).astype(int)  # each node's position 0, 1, 2 along each axis


def quadratic_lagrange_1d(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1D quadratic Lagrange functions on -1, 0, 1 and their derivatives, (m, 3) each."""
    return (np.stack([0.5 * x * (x - 1), 1 - x * x, 0.5 * x * (x + 1)], axis=-1),
            np.stack([x - 0.5, -2 * x, x + 0.5], axis=-1))


def _hex27_n(xi: np.ndarray) -> np.ndarray:
    f = [quadratic_lagrange_1d(xi[:, k])[0][:, HEX27_GRID_INDEX[:, k]] for k in range(3)]
    return f[0] * f[1] * f[2]


def _hex27_dn(xi: np.ndarray) -> np.ndarray:
    fg = [quadratic_lagrange_1d(xi[:, k]) for k in range(3)]
    f = [fg[k][0][:, HEX27_GRID_INDEX[:, k]] for k in range(3)]
    g = [fg[k][1][:, HEX27_GRID_INDEX[:, k]] for k in range(3)]
    return np.stack([g[0] * f[1] * f[2], f[0] * g[1] * f[2], f[0] * f[1] * g[2]], axis=2)


def _tet10_nodes() -> np.ndarray:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    return np.vstack([v, [(v[i] + v[j]) / 2 for i, j in TET10_EDGES]])


REFERENCE_CELLS: dict[str, ReferenceCell] = {
    "triangle": ReferenceCell("triangle", 2, "simplex", np.array([[0, 0], [1, 0], [0, 1]], dtype=float), True,
                              _linear_simplex_n, _linear_simplex_dn),
    "tetra": ReferenceCell("tetra", 3, "simplex", np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float),
                           True, _linear_simplex_n, _linear_simplex_dn),
    "tetra10": ReferenceCell("tetra10", 3, "simplex", _tet10_nodes(), False, _tet10_n, _tet10_dn),
    "quad": ReferenceCell("quad", 2, "cube", _QUAD_SIGNS.copy(), False, _tensor_n(_QUAD_SIGNS), _tensor_dn(_QUAD_SIGNS)),
    "hexahedron": ReferenceCell("hexahedron", 3, "cube", _HEX_SIGNS.copy(), False, _tensor_n(_HEX_SIGNS),
                                _tensor_dn(_HEX_SIGNS)),
    "hexahedron27": ReferenceCell("hexahedron27", 3, "cube", HEX27_NODES.copy(), False, _hex27_n, _hex27_dn),
}


def reference_cell(cell_type: str) -> ReferenceCell:
    """The :class:`ReferenceCell` of a meshio cell-type name (aliases such as ``tet4`` accepted)."""
    name = CELL_ALIASES.get(cell_type)
    if name is None:
        raise InvalidInput(f"cell type {cell_type!r} not supported; expected one of {sorted(CELL_ALIASES)}")
    return REFERENCE_CELLS[name]


def _xi(ref: ReferenceCell, xi: np.ndarray) -> np.ndarray:
    xi = np.asarray(xi, dtype=float)
    if xi.ndim != 2 or xi.shape[1] != ref.dim:
        raise InvalidInput(f"{ref.name}: reference coordinates must have shape (p, {ref.dim}), got {xi.shape}")
    return xi


def shape_functions(cell_type: str, xi: np.ndarray) -> np.ndarray:
    """N_k(xi): (p, d) -> (p, k)."""
    ref = reference_cell(cell_type)
    return ref.n(_xi(ref, xi))


def shape_gradients(cell_type: str, xi: np.ndarray) -> np.ndarray:
    """dN_k / dxi_a: (p, d) -> (p, k, d)."""
    ref = reference_cell(cell_type)
    return ref.dn(_xi(ref, xi))


def reference_nodes(cell_type: str) -> np.ndarray:
    """(k, d) reference coordinates of a cell's nodes, in the node order of the connectivity."""
    return reference_cell(cell_type).nodes.copy()


def reference_violation(cell_type: str, xi: np.ndarray) -> np.ndarray:
    """How far (in reference coordinates) each point lies outside the reference element; 0 inside. (p,)."""
    ref = reference_cell(cell_type)
    xi = _xi(ref, xi)
    if ref.family == "simplex":
        worst = -_barycentric(xi).min(axis=1)
    else:
        worst = np.abs(xi).max(axis=1) - 1.0
    return np.maximum(worst, 0.0)


def is_inside(cell_type: str, xi: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """True where ``xi`` lies in the reference element grown by ``tol`` (reference units). (p,) bool."""
    return reference_violation(cell_type, xi) <= tol
