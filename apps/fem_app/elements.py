"""Reference elements: shape functions, Gauss rules and faces, in OOFEM / VTK node order.

- ``tetra`` (OOFEM LTRSpace): N1 = xi1, N2 = xi2, N3 = xi3, N4 = 1 - xi1 - xi2 - xi3; one Gauss point.
- ``tetra10`` (VTK_QUADRATIC_TETRA): corners 0..3, then the mid-edge nodes of edges (0,1), (1,2), (0,2),
  (0,3), (1,3), (2,3); a 4-point rule (degree 2, exact for the stiffness of straight-sided elements).
- ``hexahedron`` (OOFEM LSpace = VTK_HEXAHEDRON): OOFEM's natural coordinates of the nodes, 2x2x2
  Gauss-Legendre with the first natural coordinate varying slowest and the third fastest (OOFEM's
  Gauss point numbering, so ``#ELEMENT ... gp g`` checks address the same point).
- ``hexahedron`` with ``bbar`` (OOFEM LSpaceBB): the same brick with a B-bar strain, the volumetric part of
  B replaced by its element mean (Hughes' mean dilatation: exact for linear fields on any shape, so the
  patch test holds on distorted bricks; OOFEM takes the centroid value, the same on parallelepipeds, but
  on a distorted 3x3x3 patch it missed the linear field by 3e-4 in u and 2e-3 in strain, relative).
- ``hexahedron20`` (OOFEM QSpace = VTK_QUADRATIC_HEXAHEDRON: the hex8 corners, then the mid-edge nodes of
  edges 1-2, 2-3, 3-4, 4-1, 5-6, 6-7, 7-8, 8-5, 1-5, 2-6, 3-7, 4-8 in OOFEM's numbering -- the same order,
  so the map is the identity): serendipity functions in OOFEM's natural coordinates, 3x3x3 Gauss-Legendre
  (QSpace's 27 points, OOFEM's order).
- ``hexahedron27`` (VTK_TRIQUADRATIC_HEXAHEDRON, meshio ``hexahedron27``; no OOFEM deck record): corners,
  the 12 mid-edge nodes, the face centres of x=-1, x=+1, y=-1, y=+1, z=-1, z=+1, the body centre;
  3x3x3 Gauss-Legendre in the same order as the hex8 rule.

Faces are listed in OOFEM's surface numbering (surface ``s`` of a deck is ``faces[s - 1]``) with their
local node indices; every face type comes with its own shape functions and rule for surface loads.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from mupif_lite.shapes import HEX27_EDGES, HEX27_NODES, REFERENCE_CELLS, quadratic_lagrange_1d, serendipity20


@dataclass(frozen=True)
class FaceType:
    name: str                       # "tri3", "tri6", "quad4"
    n_nodes: int
    points: np.ndarray              # (nq, 2) reference coordinates of the face rule
    weights: np.ndarray             # (nq,)
    shape: np.ndarray               # (nq, n_nodes)
    dshape: np.ndarray              # (nq, n_nodes, 2)
    triangles: np.ndarray           # (nt, 3) face-local node indices: the face split into flat triangles


@dataclass(frozen=True)
class ElementType:
    name: str                       # meshio cell type name
    oofem_name: str
    n_nodes: int
    gauss_points: np.ndarray        # (nq, 3) reference coordinates, OOFEM order
    gauss_weights: np.ndarray       # (nq,)
    shape_fn: object                # callable xi (m, 3) -> N (m, n_nodes)
    dshape_fn: object               # callable xi (m, 3) -> dN/dxi (m, n_nodes, 3)
    node_coords: np.ndarray         # (n_nodes, 3) reference coordinates of the nodes
    faces: tuple[tuple[int, ...], ...]
    face_type: FaceType
    mass_degree: int                # polynomial degree of N_a N_b: rule used for the lumped mass
    bbar: bool = False              # mean-dilatation B-bar strain (LSpaceBB)

    @property
    def n_gauss(self) -> int:
        return len(self.gauss_weights)

    def shape(self, xi: np.ndarray) -> np.ndarray:
        return self.shape_fn(np.atleast_2d(np.asarray(xi, float)))

    def dshape(self, xi: np.ndarray) -> np.ndarray:
        return self.dshape_fn(np.atleast_2d(np.asarray(xi, float)))

    def mass_rule(self) -> tuple[np.ndarray, np.ndarray]:
        return _mass_rule(self.name)


# ---- rules ----------------------------------------------------------------------------------------
def gauss_legendre_cube(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n x n x n Gauss-Legendre on [-1, 1]^3, first coordinate slowest (OOFEM's order)."""
    x, w = np.polynomial.legendre.leggauss(n)
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    pts = np.stack([x[i.ravel()], x[j.ravel()], x[k.ravel()]], axis=1)
    return pts, w[i.ravel()] * w[j.ravel()] * w[k.ravel()]


def collapsed_tet_rule(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """A conical-product rule on the unit tetrahedron exact for polynomials of ``degree``."""
    n = (degree + 3) // 2 + 1
    x, w = np.polynomial.legendre.leggauss(n)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    a, b, c = np.meshgrid(x, x, x, indexing="ij")
    wa, wb, wc = np.meshgrid(w, w, w, indexing="ij")
    xi = a
    eta = b * (1 - a)
    zeta = c * (1 - a) * (1 - b)
    weight = wa * wb * wc * (1 - a) ** 2 * (1 - b)
    return np.stack([xi.ravel(), eta.ravel(), zeta.ravel()], axis=1), weight.ravel()


_TET4_POINT = (np.full((1, 3), 0.25), np.array([1.0 / 6.0]))
_A, _B = 0.5854101966249685, 0.1381966011250105
_TET_DEG2 = (np.array([[_B, _B, _B], [_A, _B, _B], [_B, _A, _B], [_B, _B, _A]]), np.full(4, 1.0 / 24.0))


# ---- tet4 (OOFEM natural coordinates) -------------------------------------------------------------
def _tet4_shape(xi: np.ndarray) -> np.ndarray:
    return np.stack([xi[:, 0], xi[:, 1], xi[:, 2], 1.0 - xi.sum(axis=1)], axis=1)


def _tet4_dshape(xi: np.ndarray) -> np.ndarray:
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, -1.0, -1.0]])
    return np.broadcast_to(d, (len(xi), 4, 3)).copy()


# ---- tet10 (VTK parametrisation: node 0 at the origin) ---------------------------------------------
_TET10_EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))


def _bary(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lam = np.stack([1.0 - xi.sum(axis=1), xi[:, 0], xi[:, 1], xi[:, 2]], axis=1)
    dlam = np.array([[-1.0, -1.0, -1.0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    return lam, dlam


def _tet10_shape(xi: np.ndarray) -> np.ndarray:
    lam, _ = _bary(xi)
    corners = lam * (2 * lam - 1)
    edges = np.stack([4 * lam[:, i] * lam[:, j] for i, j in _TET10_EDGES], axis=1)
    return np.concatenate([corners, edges], axis=1)


def _tet10_dshape(xi: np.ndarray) -> np.ndarray:
    lam, dlam = _bary(xi)
    corners = (4 * lam - 1)[:, :, None] * dlam[None, :, :]
    edges = np.stack([4 * (lam[:, i, None] * dlam[j] + lam[:, j, None] * dlam[i]) for i, j in _TET10_EDGES], axis=1)
    return np.concatenate([corners, edges], axis=1)


# ---- hex8 (OOFEM natural coordinates, VTK node order) ---------------------------------------------
_HEX8_NODES = np.array([[-1, -1, 1], [-1, 1, 1], [1, 1, 1], [1, -1, 1],
                        [-1, -1, -1], [-1, 1, -1], [1, 1, -1], [1, -1, -1]], dtype=float)
# OOFEM's LSpace surfaces 1..6 as outward corner loops (the same node indices in VTK order)
_HEX_CORNER_LOOPS = ((0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


def _hex8_shape(xi: np.ndarray) -> np.ndarray:
    f = 1.0 + xi[:, None, :] * _HEX8_NODES[None, :, :]
    return 0.125 * f.prod(axis=2)


def _hex8_dshape(xi: np.ndarray) -> np.ndarray:
    f = 1.0 + xi[:, None, :] * _HEX8_NODES[None, :, :]
    d = np.empty(f.shape)
    d[..., 0] = _HEX8_NODES[:, 0] * f[..., 1] * f[..., 2]
    d[..., 1] = _HEX8_NODES[:, 1] * f[..., 0] * f[..., 2]
    d[..., 2] = _HEX8_NODES[:, 2] * f[..., 0] * f[..., 1]
    return 0.125 * d


# ---- hex27 (VTK_TRIQUADRATIC_HEXAHEDRON order, VTK parameters mapped to [-1, 1]) -------------------
_HEX27_EDGES = HEX27_EDGES
_HEX27_NODES = HEX27_NODES
_VTK_HEX_CORNERS = HEX27_NODES[:8]
_hex27_shape = REFERENCE_CELLS["hexahedron27"].n
_hex27_dshape = REFERENCE_CELLS["hexahedron27"].dn


def _hex27_faces() -> tuple[tuple[int, ...], ...]:
    """quad9 faces: the quad8 faces of hex20 (same nodes 0..19), then the face centre."""
    def centre(loop: tuple[int, ...]) -> int:
        return int(np.flatnonzero(np.all(_HEX27_NODES == _VTK_HEX_CORNERS[list(loop)].mean(axis=0), axis=1))[0])
    return tuple(face + (centre(face[:4]),) for face in _quadratic_faces(_HEX_CORNER_LOOPS))


# ---- hex20 (OOFEM QSpace: LSpace corners, mid-edge nodes in VTK_QUADRATIC_HEXAHEDRON's edge order) ------
_HEX20_NODES = np.vstack([_HEX8_NODES, [(_HEX8_NODES[a] + _HEX8_NODES[b]) / 2 for a, b in HEX27_EDGES]])
_hex20_shape, _hex20_dshape = serendipity20(_HEX20_NODES)


def _quadratic_faces(corner_loops: tuple[tuple[int, ...], ...]) -> tuple[tuple[int, ...], ...]:
    """quad8 faces of hex20: each hex8 corner loop, then the mid-edge nodes of its four edges in loop order."""
    edge_node = {frozenset(e): 8 + i for i, e in enumerate(HEX27_EDGES)}
    return tuple(tuple(loop) + tuple(edge_node[frozenset((loop[i], loop[(i + 1) % 4]))] for i in range(4))
                 for loop in corner_loops)


# ---- faces ----------------------------------------------------------------------------------------
def _tri_rule() -> tuple[np.ndarray, np.ndarray]:
    return np.array([[1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3]]), np.full(3, 1 / 6)


def _make_tri3() -> FaceType:
    p, w = _tri_rule()
    n = np.stack([1 - p[:, 0] - p[:, 1], p[:, 0], p[:, 1]], axis=1)
    dn = np.broadcast_to(np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]), (len(p), 3, 2)).copy()
    return FaceType("tri3", 3, p, w, n, dn, np.array([[0, 1, 2]]))


def _make_tri6() -> FaceType:
    p, w = _tri_rule()
    lam = np.stack([1 - p[:, 0] - p[:, 1], p[:, 0], p[:, 1]], axis=1)
    dlam = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
    edges = ((0, 1), (1, 2), (2, 0))
    n = np.concatenate([lam * (2 * lam - 1), np.stack([4 * lam[:, i] * lam[:, j] for i, j in edges], 1)], 1)
    dn = np.concatenate([(4 * lam - 1)[:, :, None] * dlam[None],
                         np.stack([4 * (lam[:, i, None] * dlam[j] + lam[:, j, None] * dlam[i]) for i, j in edges], 1)], 1)
    tris = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])
    return FaceType("tri6", 6, p, w, n, dn, tris)


def _make_quad4() -> FaceType:
    g, gw = np.polynomial.legendre.leggauss(2)
    p = np.array([[a, b] for a in g for b in g])
    w = np.array([wa * wb for wa in gw for wb in gw])
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
    f = 1 + p[:, None, :] * corners[None]
    n = 0.25 * f.prod(axis=2)
    dn = 0.25 * np.stack([corners[:, 0] * f[..., 1], corners[:, 1] * f[..., 0]], axis=2)
    return FaceType("quad4", 4, p, w, n, dn, np.array([[0, 1, 2], [0, 2, 3]]))


def _make_quad8() -> FaceType:
    """Serendipity quad8 (corners counter-clockwise, then the mid-side nodes of sides 01, 12, 23, 30), 3x3 Gauss."""
    g, gw = np.polynomial.legendre.leggauss(3)
    p = np.array([[a, b] for a in g for b in g])
    w = np.array([wa * wb for wa in gw for wb in gw])
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [0, -1], [1, 0], [0, 1], [-1, 0]], dtype=float)
    x, y = p[:, 0, None], p[:, 1, None]
    fx, fy = 1 + x * s[:, 0], 1 + y * s[:, 1]
    c, ex, ey = slice(0, 4), [4, 6], [5, 7]            # corners; mid-sides varying along x; along y
    n = np.empty((len(p), 8))
    dn = np.empty((len(p), 8, 2))
    n[:, c] = 0.25 * fx[:, c] * fy[:, c] * (x * s[c, 0] + y * s[c, 1] - 1)
    dn[:, c, 0] = 0.25 * s[c, 0] * fy[:, c] * (2 * x * s[c, 0] + y * s[c, 1])
    dn[:, c, 1] = 0.25 * s[c, 1] * fx[:, c] * (x * s[c, 0] + 2 * y * s[c, 1])
    n[:, ex] = 0.5 * (1 - x * x) * fy[:, ex]
    dn[:, ex, 0] = -x * fy[:, ex]
    dn[:, ex, 1] = 0.5 * (1 - x * x) * s[ex, 1]
    n[:, ey] = 0.5 * (1 - y * y) * fx[:, ey]
    dn[:, ey, 0] = 0.5 * (1 - y * y) * s[ey, 0]
    dn[:, ey, 1] = -y * fx[:, ey]
    tris = np.array([[0, 4, 7], [4, 1, 5], [5, 2, 6], [6, 3, 7], [4, 5, 6], [4, 6, 7]])
    return FaceType("quad8", 8, p, w, n, dn, tris)


def _make_quad9() -> FaceType:
    g, gw = np.polynomial.legendre.leggauss(3)
    p = np.array([[a, b] for a in g for b in g])
    w = np.array([wa * wb for wa in gw for wb in gw])
    nodes = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [0, -1], [1, 0], [0, 1], [-1, 0], [0, 0]]) + 1
    (nr, dr), (ns, ds) = quadratic_lagrange_1d(p[:, 0]), quadratic_lagrange_1d(p[:, 1])
    n = nr[:, nodes[:, 0]] * ns[:, nodes[:, 1]]
    dn = np.stack([dr[:, nodes[:, 0]] * ns[:, nodes[:, 1]], nr[:, nodes[:, 0]] * ds[:, nodes[:, 1]]], axis=2)
    tris = np.array([[0, 4, 8], [0, 8, 7], [4, 1, 5], [4, 5, 8], [8, 5, 2], [8, 2, 6], [7, 8, 6], [7, 6, 3]])
    return FaceType("quad9", 9, p, w, n, dn, tris)


def _ref_nodes_tet10() -> np.ndarray:
    c = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    return np.vstack([c, [(c[i] + c[j]) / 2 for i, j in _TET10_EDGES]])


TET4 = ElementType(
    "tetra", "ltrspace", 4, *_TET4_POINT, _tet4_shape, _tet4_dshape,
    np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, 0]]),
    ((0, 2, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2)), _make_tri3(), 2)

TET10 = ElementType(
    "tetra10", "qtrspace", 10, *_TET_DEG2, _tet10_shape, _tet10_dshape, _ref_nodes_tet10(),
    ((0, 2, 1, 6, 5, 4), (0, 1, 3, 4, 8, 7), (1, 2, 3, 5, 9, 8), (0, 3, 2, 7, 9, 6)), _make_tri6(), 4)

HEX8 = ElementType(
    "hexahedron", "lspace", 8, *gauss_legendre_cube(2), _hex8_shape, _hex8_dshape, _HEX8_NODES,
    _HEX_CORNER_LOOPS, _make_quad4(), 2)

HEX27 = ElementType(
    "hexahedron27", "hex27", 27, *gauss_legendre_cube(3), _hex27_shape, _hex27_dshape, _HEX27_NODES,
    _hex27_faces(), _make_quad9(), 4)

HEX8_BBAR = replace(HEX8, oofem_name="lspacebb", bbar=True)

HEX20 = ElementType(
    "hexahedron20", "qspace", 20, *gauss_legendre_cube(3), _hex20_shape, _hex20_dshape, _HEX20_NODES,
    _quadratic_faces(_HEX_CORNER_LOOPS), _make_quad8(), 4)

ELEMENT_TYPES: dict[str, ElementType] = {e.name: e for e in (TET4, TET10, HEX8, HEX20, HEX27)}


def element_type(name: str) -> ElementType:
    from mupif_lite.errors import InvalidInput
    from mupif_lite.mesh import CELL_ALIASES
    key = CELL_ALIASES.get(name, name)
    if key not in ELEMENT_TYPES:
        raise InvalidInput(f"element type {name!r} is not supported; supported: {sorted(ELEMENT_TYPES)}")
    return ELEMENT_TYPES[key]


@lru_cache(maxsize=None)
def _mass_rule(name: str) -> tuple[np.ndarray, np.ndarray]:
    et = ELEMENT_TYPES[name]
    if name == "hexahedron":
        return gauss_legendre_cube(2)  # N_a N_b is quadratic per direction: 2 points are exact
    if name in ("hexahedron20", "hexahedron27"):
        return gauss_legendre_cube(3)  # quartic per direction: 3 points
    return collapsed_tet_rule(et.mass_degree)
