"""Point location in a :class:`~mupif_lite.mesh.Mesh`, interpolation of nodal fields, and its exact transpose.

- :func:`locate` finds, for each point, a cell and the reference coordinates ``xi`` with ``x(xi) = point``.
  Candidate cells come from a sparse uniform grid of cell bounding boxes, built once per mesh and cached;
  the isoparametric map is inverted by Newton's method vectorised over all (point, candidate) pairs
  (one step for the affine triangle and tetra, iterations for tetra10, quad and hexahedron).
- Volume cells (tetra, tetra10, hexahedron) accept a point when ``xi`` lies in the reference element grown
  by ``tol``. Surface cells (triangle, quad; also a 2D mesh in the plane z = 0) take the nearest point of
  the cell (Gauss-Newton on ``|x(xi) - point|``, or the nearest point of an edge when that projection
  falls outside) and accept it when its distance is at most ``normal_tol`` times the cell size; the
  distance is reported, signed by the side of the cell normal.
- :func:`interpolate` gives ``sum_k N_k(xi) v_k``; :func:`spread` gives ``f_k = N_k(xi) f`` summed over the
  points, the transpose of the same operator. Partition of unity makes the total force exact, and
  ``sum_k N_k(xi) x_k = x(xi)`` (any isoparametric cell) makes the moment about any point exact.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from .errors import InvalidInput
from .mesh import Mesh
from .shapes import HEX27_GRID_INDEX, TET10_EDGES, REFERENCE_CELLS, ReferenceCell

_NEWTON_MAX_ITER = 30
# Newton's last step, in reference units. Volume cells: x(xi) = x is solved with quadratic convergence, so
# after a step of 1e-8 the error is ~C 1e-16. Surface cells: off-surface points converge only linearly.
_NEWTON_STEP_TOL = {3: 1e-8, 2: 1e-13}
_XI_BOUND = 4.0               # clip diverging iterates of candidates far outside their cell
_MAX_BIN_ENTRIES_PER_CELL = 64
_SCREEN = 1.0                 # reference units: an iterate this far outside its cell is a wrong candidate
_BIN_PER_CELL = 0.75          # bin width / median cell extent (0.5-1 all cost the same here; 0.75 gives ~10 bins per cell)
_BUILD_CHUNK = 65536          # cells per block while binning
_CHUNK = 2048                 # (point, cell) pairs per vectorised Newton batch
_POINT_CHUNK = 4096           # points per search batch (keeps the temporaries in cache)


@dataclass(eq=False)
class CellLocation:
    """Where each of p points lies: ``block`` (index into ``mesh.cells``, -1 if not found), ``cell`` (row in
    that block), ``xi`` (p, 3) reference coordinates (unused trailing ones are 0), ``distance`` (signed
    normal distance to a surface cell, 0 for volume cells), and the interpolation weights ``weights``
    (p, k_max) on mesh nodes ``nodes`` (p, k_max) (padded with weight 0).

    >>> import numpy as np
    >>> mesh = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [("tetra", [[0, 1, 2, 3]])])
    >>> loc = locate(mesh, np.array([[0.1, 0.2, 0.3], [2.0, 0.0, 0.0]]), allow_outside=True)
    >>> loc.found.tolist(), loc.global_cell.tolist()
    ([True, False], [0, -1])
    >>> loc.weights[0].round(12).tolist()       # barycentric weights of the first point
    [0.4, 0.1, 0.2, 0.3]
    >>> loc.matrix().shape
    (2, 4)
    """

    mesh_hash: str
    n_mesh_points: int
    block: np.ndarray
    cell: np.ndarray
    xi: np.ndarray
    distance: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    cell_offsets: np.ndarray  # first global cell index of each block

    @property
    def found(self) -> np.ndarray:
        return self.block >= 0

    @property
    def n_points(self) -> int:
        return len(self.block)

    @property
    def global_cell(self) -> np.ndarray:
        """Cell index over all blocks in order (as Field rows with Location.CELL), -1 if not found."""
        out = np.full(len(self.block), -1, dtype=np.int64)
        ok = self.found
        out[ok] = self.cell_offsets[self.block[ok]] + self.cell[ok]
        return out

    def matrix(self):
        """The interpolation operator as a scipy.sparse CSR matrix (p, n_mesh_points); spread is its transpose."""
        import scipy.sparse as sp
        p, k = self.weights.shape
        rows = np.repeat(np.arange(p), k)
        return sp.csr_matrix((self.weights.ravel(), (rows, self.nodes.ravel())), shape=(p, self.n_mesh_points))


@dataclass(eq=False)
class _SearchGrid:
    """Cell bounding boxes binned on a sparse uniform grid (only occupied bins are stored)."""

    margin: float               # relative growth of each box (times the cell size) used to build the bins
    origin: np.ndarray
    spacing: float
    dims: np.ndarray            # bins per axis
    bin_keys: np.ndarray        # sorted linear keys of occupied bins
    bin_start: np.ndarray       # CSR offsets into bin_cells
    bin_cells: np.ndarray       # global cell ids
    lo: np.ndarray              # (n_cells, 3) unexpanded boxes
    hi: np.ndarray
    box_columns: np.ndarray     # (6, n_cells) boxes grown by the margin: lo x, y, z, hi x, y, z (1D takes are fast)
    size: np.ndarray            # (n_cells,) box diagonals
    block_of: np.ndarray        # (n_cells,) block index
    offsets: np.ndarray         # (n_blocks + 1,) first global cell of each block
    affine: dict[int, tuple[np.ndarray, ...]]  # block -> (x0, inverse map, unit normal, screen radius)


_CACHE: "weakref.WeakKeyDictionary[Mesh, dict[float, _SearchGrid]]" = weakref.WeakKeyDictionary()


def _cell_boxes(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    los, his, blocks, offsets = [], [], [], [0]
    for b, (name, conn) in enumerate(mesh.cells):
        xyz = mesh.points[conn]                      # (m, k, 3)
        if name == "tetra10":
            # A curved edge can bulge beyond its nodes; its Bernstein control point 2 m - (a + b) / 2 cannot.
            edges = np.array(TET10_EDGES)
            xyz = np.concatenate([xyz[:, :4], 2 * xyz[:, 4:] - 0.5 * (xyz[:, edges[:, 0]] + xyz[:, edges[:, 1]])], axis=1)
        elif name == "hexahedron27":
            # the same for the triquadratic brick: its Bernstein control net (convex hull property)
            grid = np.empty((len(conn), 3, 3, 3, 3))
            grid[:, HEX27_GRID_INDEX[:, 0], HEX27_GRID_INDEX[:, 1], HEX27_GRID_INDEX[:, 2]] = xyz
            to_bernstein = np.array([[1.0, 0.0, 0.0], [-0.5, 2.0, -0.5], [0.0, 0.0, 1.0]])
            xyz = np.einsum("ai,bj,ck,mijkd->mabcd", to_bernstein, to_bernstein, to_bernstein, grid).reshape(-1, 27, 3)
        los.append(xyz.min(axis=1))
        his.append(xyz.max(axis=1))
        blocks.append(np.full(len(conn), b, dtype=np.int64))
        offsets.append(offsets[-1] + len(conn))
    if not los:
        empty = np.zeros((0, 3))
        return empty, empty, np.zeros(0, dtype=np.int64), np.array(offsets, dtype=np.int64)
    return np.vstack(los), np.vstack(his), np.concatenate(blocks), np.array(offsets, dtype=np.int64)


def _build_grid(mesh: Mesh, margin: float) -> _SearchGrid:
    lo, hi, block_of, offsets = _cell_boxes(mesh)
    size = np.linalg.norm(hi - lo, axis=1)
    n_cells = len(lo)
    grow = (1.01 * margin * size + 1e-300)[:, None]  # 1 % more than any query grows a box
    glo, ghi = lo - grow, hi + grow
    if n_cells == 0:
        origin, spacing = np.zeros(3), 1.0
    else:
        origin = glo.min(axis=0)
        extent = (ghi - glo).max(axis=1)
        spacing = _BIN_PER_CELL * (float(np.median(extent)) or float(extent.max()) or 1.0)
    while True:
        ilo = np.floor((glo - origin) / spacing).astype(np.int64)
        ihi = np.floor((ghi - origin) / spacing).astype(np.int64)
        counts = (ihi - ilo + 1).prod(axis=1) if n_cells else np.zeros(0, dtype=np.int64)
        dims = (ihi.max(axis=0) + 1) if n_cells else np.ones(3, dtype=np.int64)
        # a few very large cells would cover too many bins; linear bin keys must fit in int64
        if counts.sum() <= _MAX_BIN_ENTRIES_PER_CELL * n_cells + 1024 and math.prod(map(int, dims)) < 2 ** 62:
            break
        spacing *= 2.0
    total = int(counts.sum())
    cell_rep = np.repeat(np.arange(n_cells), counts)
    keys = np.empty(total, dtype=np.int64)
    first_entry = np.append(0, np.cumsum(counts))
    for c0 in range(0, n_cells, _BUILD_CHUNK):  # the bins each cell covers, a block of cells at a time
        c1 = min(c0 + _BUILD_CHUNK, n_cells)
        e0, e1 = first_entry[c0], first_entry[c1]
        rep = cell_rep[e0:e1]
        local = np.arange(e1 - e0) - np.repeat(first_entry[c0:c1] - e0, counts[c0:c1])
        span = (ihi - ilo + 1)[rep]
        ix = ilo[rep, 0] + local % span[:, 0]
        iy = ilo[rep, 1] + (local // span[:, 0]) % span[:, 1]
        iz = ilo[rep, 2] + local // (span[:, 0] * span[:, 1])
        keys[e0:e1] = ix + dims[0] * (iy + dims[1] * iz)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    bin_keys, first = np.unique(keys, return_index=True)
    return _SearchGrid(margin, origin, spacing, dims, bin_keys, np.append(first, total).astype(np.int64),
                       cell_rep[order], lo, hi, np.ascontiguousarray(np.hstack([glo, ghi]).T), size, block_of, offsets,
                       _affine_maps(mesh))


def _affine_maps(mesh: Mesh) -> dict[int, tuple[np.ndarray, ...]]:
    """For triangle and tetra blocks: x0, the (pseudo-)inverse of the constant Jacobian and the unit normal
    (surfaces), so that ``xi = inv @ (x - x0)`` and ``distance = n . (x - x0)`` without any iteration.
    For tetra10 blocks the same of the vertex tetrahedra, a starting point for Newton, and a screen radius:
    with mid-node offsets d_e from the edge midpoints, x(xi) = x0 + J xi + sum_e 4 l_i l_j d_e where the sum's
    weights total at most 3/2 inside the cell, so a point of the cell has vertex-tetrahedron coordinates
    within |J^-1|_F * 3/2 * max|d_e| (times sqrt 3 for the barycentric l_0) of its true ones."""
    out = {}
    for b, (name, conn) in enumerate(mesh.cells):
        ref = REFERENCE_CELLS[name]
        if not (ref.affine or name == "tetra10") or len(conn) == 0:
            continue
        xyz = mesh.points[conn]
        x0 = xyz[:, 0]
        jac = (xyz[:, 1 : ref.dim + 1] - x0[:, None, :]).transpose(0, 2, 1)          # (m, 3, d)
        normal = np.zeros_like(x0)
        with np.errstate(divide="ignore", invalid="ignore"):
            if ref.dim == 3:
                inv = np.full((len(conn), 3, 3), np.nan)
                det = np.linalg.det(jac)
                ok = np.abs(det) > 1e-14 * np.abs(jac).reshape(len(conn), -1).max(axis=1) ** 3
                inv[ok] = np.linalg.inv(jac[ok])
            else:
                jt = jac.transpose(0, 2, 1)
                gram = jt @ jac
                inv = np.full((len(conn), 2, 3), np.nan)
                det = np.linalg.det(gram)
                ok = det > 1e-14 * np.abs(gram).reshape(len(conn), -1).max(axis=1) ** 2
                inv[ok] = np.linalg.solve(gram[ok], jt[ok])
                normal = _cross(jac[:, :, 0], jac[:, :, 1])
                normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        screen = np.zeros(len(conn))
        if name == "tetra10":
            edges = np.array(TET10_EDGES)
            offsets = xyz[:, 4:] - 0.5 * (xyz[:, edges[:, 0]] + xyz[:, edges[:, 1]])
            screen = np.sqrt(3.0) * 1.5 * np.linalg.norm(inv, axis=(1, 2)) * np.linalg.norm(offsets, axis=2).max(axis=1)
        out[b] = (x0, inv, normal, screen)
    return out


def _grid(mesh: Mesh, margin: float) -> _SearchGrid:
    """The cached grid whose build margin covers ``margin`` (margins are rounded up to powers of ten)."""
    margin = max(margin, 1e-6)
    margin = 10.0 ** math.ceil(math.log10(margin))
    grids = _CACHE.setdefault(mesh, {})
    for m, g in grids.items():
        if m >= margin and m <= 100 * margin:
            return g
    grids[margin] = g = _build_grid(mesh, margin)
    return g


def _candidates(grid: _SearchGrid, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point index, global cell) pairs whose grown bounding box contains the point, sorted by point."""
    p = len(pts)
    if len(grid.bin_keys) == 0 or p == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    idx = np.floor((pts - grid.origin) / grid.spacing)
    ok = np.all((idx >= 0) & (idx < grid.dims), axis=1)
    idx = np.where(ok[:, None], idx, 0).astype(np.int64)
    keys = idx[:, 0] + grid.dims[0] * (idx[:, 1] + grid.dims[1] * idx[:, 2])
    pos = np.minimum(np.searchsorted(grid.bin_keys, keys), len(grid.bin_keys) - 1)
    hit = ok & (grid.bin_keys[pos] == keys)
    start = grid.bin_start[pos]
    count = np.where(hit, grid.bin_start[pos + 1] - start, 0)
    pt = np.repeat(np.arange(p), count)
    local = np.arange(len(pt)) - np.repeat(np.cumsum(count) - count, count)
    cells = grid.bin_cells[np.repeat(start, count) + local]
    inside = np.ones(len(cells), dtype=bool)
    for c in range(3):  # the boxes grown by the build margin (>= margin): the map inversion decides the rest
        x = pts[:, c].take(pt)
        inside &= (x >= grid.box_columns[c].take(cells)) & (x <= grid.box_columns[3 + c].take(cells))
    return pt[inside], cells[inside]


def _row_max(a: np.ndarray) -> np.ndarray:
    """Max over the (few) columns of a 2D array; numpy's axis-1 reduction is slow on short rows."""
    out = a[:, 0].copy()
    for c in range(1, a.shape[1]):
        np.maximum(out, a[:, c], out=out)
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (m, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (m, 3) arrays (np.cross is several times slower on small rows)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _solve(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched solve of small (m, d, d) systems by Cramer's rule; ``ok`` is False where ``a`` is singular."""
    d = a.shape[1]
    if d == 2:
        det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
        sol = np.stack([a[:, 1, 1] * b[:, 0] - a[:, 0, 1] * b[:, 1], a[:, 0, 0] * b[:, 1] - a[:, 1, 0] * b[:, 0]], 1)
    else:
        col = np.ascontiguousarray(a.transpose(2, 0, 1))  # col[j] = a[:, :, j]
        c0 = _cross(col[1], col[2])
        c1 = _cross(col[2], col[0])
        c2 = _cross(col[0], col[1])
        det = _dot(col[0], c0)
        sol = np.stack([_dot(c0, b), _dot(c1, b), _dot(c2, b)], 1)  # adjugate @ b
    scale = _row_max(np.abs(a).reshape(len(a), -1)) ** d
    ok = np.abs(det) > 1e-14 * scale
    return sol / np.where(ok, det, 1.0)[:, None], ok


def _invert_map(ref: ReferenceCell, xyz: np.ndarray, x: np.ndarray,
                xi0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve ``x(xi) = x`` (volume) or minimise ``|x(xi) - x|`` (surface) for m cells ``xyz`` (m, k, 3),
    starting from ``xi0`` (default: the reference centroid).

    Returns ``xi`` (m, d), the signed normal distance (m,) (0 for volume cells) and a converged mask.
    """
    m = len(x)
    # Cell-local coordinates, so that the rounding noise of a step is ~eps in reference units.
    origin = xyz[:, :1, :]
    xyz = xyz - origin
    x = x - origin[:, 0, :]
    xi = np.tile(ref.centroid, (m, 1)) if xi0 is None else np.array(xi0, dtype=float)
    converged = np.zeros(m, dtype=bool)
    active = np.arange(m)
    for it in range(1 if ref.affine else _NEWTON_MAX_ITER):
        xa, xia = xyz[active], xi[active]
        jac = np.matmul(xa.transpose(0, 2, 1), ref.dn(xia))                      # (a, 3, d)
        r = x[active] - np.matmul(ref.n(xia)[:, None, :], xa)[:, 0, :]
        if ref.dim == 3:
            step, ok = _solve(jac, r)
        else:
            jt = jac.transpose(0, 2, 1)
            step, ok = _solve(np.matmul(jt, jac), np.matmul(jt, r[:, :, None])[:, :, 0])
        xia = np.clip(xia + step, -_XI_BOUND, _XI_BOUND)
        xi[active] = xia
        small = _row_max(np.abs(step)) <= _NEWTON_STEP_TOL[ref.dim]
        converged[active[ok & (small | ref.affine)]] = True
        # Stop on convergence, on a singular Jacobian, or for an iterate a whole element away from the
        # reference cell after a few steps (a candidate whose box, not whose cell, contains the point).
        done = ~ok | small | ref.affine | ((it >= 3) & (_violation(ref, xia) > _SCREEN))
        active = active[~done]
        if len(active) == 0:
            break
    distance = np.zeros(m)
    if ref.dim == 2:
        jac = np.matmul(xyz.transpose(0, 2, 1), ref.dn(xi))
        normal = _cross(jac[:, :, 0], jac[:, :, 1])
        norm = np.sqrt(_dot(normal, normal))
        converged &= norm > 0
        normal /= np.where(norm > 0, norm, 1.0)[:, None]
        distance = np.einsum("mi,mi->m", x - np.matmul(ref.n(xi)[:, None, :], xyz)[:, 0, :], normal)
    return xi, distance, converged


def _nearest_on_edges(ref: ReferenceCell, xyz: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point to ``x`` on the (straight) edges of m surface cells: its xi and the distance to it,
    signed by the side of the cell normal."""
    corners = ref.dim + 1 if ref.family == "simplex" else 4
    best = np.full(len(x), np.inf)
    xi = np.zeros((len(x), 2))
    near = np.zeros_like(x)
    for a in range(corners):
        b = (a + 1) % corners
        pa, ab = xyz[:, a], xyz[:, b] - xyz[:, a]
        t = np.clip(_dot(x - pa, ab) / np.maximum(_dot(ab, ab), 1e-300), 0.0, 1.0)
        p = pa + t[:, None] * ab
        d2 = _dot(x - p, x - p)
        better = d2 < best
        best[better] = d2[better]
        near[better] = p[better]
        xi[better] = (1.0 - t[better, None]) * ref.nodes[a] + t[better, None] * ref.nodes[b]
    jac = np.matmul(xyz.transpose(0, 2, 1), ref.dn(xi))
    side = np.sign(_dot(x - near, _cross(jac[:, :, 0], jac[:, :, 1])))
    return xi, np.where(side < 0, -1.0, 1.0) * np.sqrt(best)


def _violation(ref: ReferenceCell, xi: np.ndarray) -> np.ndarray:
    if ref.family == "simplex":
        worst = _row_max(-np.hstack([1.0 - xi.sum(axis=1, keepdims=True), xi]))
    else:
        worst = _row_max(np.abs(xi)) - 1.0
    return np.maximum(worst, 0.0)


def _as_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 1 and pts.shape[0] in (2, 3):
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise InvalidInput(f"locate: points must have shape (p, 3) or (p, 2), got {pts.shape}")
    if pts.shape[1] == 2:
        pts = np.hstack([pts, np.zeros((len(pts), 1))])
    if not np.all(np.isfinite(pts)):
        bad = int(np.nonzero(~np.isfinite(pts).all(axis=1))[0][0])
        raise InvalidInput(f"locate: point {bad} is not finite: {pts[bad].tolist()}")
    return pts


def _score_pairs(mesh: Mesh, grid: _SearchGrid, pts: np.ndarray, pair_pt: np.ndarray, pair_cell: np.ndarray,
                 pair_block: np.ndarray, which: np.ndarray, tol: float, normal_tol: float,
                 xi_all: np.ndarray, dist_all: np.ndarray, score: np.ndarray) -> None:
    """Invert the maps of the pairs ``which`` and write their xi, distance and score (inf = rejected)."""
    for b, (name, conn) in enumerate(mesh.cells):
        sel_block = which[pair_block[which] == b]
        ref = REFERENCE_CELLS[name]
        for start in range(0, len(sel_block), _CHUNK):  # chunks keep the temporaries in cache
            sel = sel_block[start : start + _CHUNK]
            cells = pair_cell[sel]
            local = cells - grid.offsets[b]
            x = pts[pair_pt[sel]]
            if b in grid.affine:
                x0, inv, normal, screen = (a[local] for a in grid.affine[b])
                r = x - x0
                xi = np.matmul(inv, r[:, :, None])[:, :, 0]
                dist = _dot(normal, r) if ref.dim == 2 else np.zeros(len(sel))
                ok = np.isfinite(xi).all(axis=1)
                xi = np.where(ok[:, None], xi, 0.0)
                if not ref.affine:
                    # tetra10: the coordinates in its vertex tetrahedron start Newton and screen out
                    # the candidates that cannot contain the point (see _affine_maps)
                    near = np.flatnonzero(ok & (_violation(ref, xi) <= tol + 1e-9 + screen))
                    ok[:] = False
                    xi[near], _, ok[near] = _invert_map(ref, mesh.points[conn[local[near]]], x[near], xi[near])
            else:
                xi, dist, ok = _invert_map(ref, mesh.points[conn[local]], x)
            viol = _violation(ref, xi)
            rel_dist = np.abs(dist) / np.maximum(grid.size[cells], 1e-300)
            if ref.dim == 2:
                # The projection left the cell: take the nearest point of its edges (a point above a convex
                # ridge of a surface projects past both faces). Its distance is at least the normal one.
                out = np.flatnonzero(ok & (viol > tol) & (rel_dist <= normal_tol))
                if len(out):
                    xi[out], dist[out] = _nearest_on_edges(ref, mesh.points[conn[local[out]]], x[out])
                    viol[out] = 0.0
                    rel_dist[out] = np.abs(dist[out]) / np.maximum(grid.size[cells[out]], 1e-300)
            accept = ok & (viol <= tol) & (rel_dist <= normal_tol)
            score[sel] = np.where(accept, np.maximum(viol, rel_dist), np.inf)
            xi_all[sel, : ref.dim] = xi
            dist_all[sel] = dist


def _segment_argmin(values: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per segment (pairs of one point, starting at ``starts``): the segment number and the index of its
    first smallest finite value; segments whose values are all infinite are left out."""
    mins = np.minimum.reduceat(values, starts)
    lengths = np.diff(np.append(starts, len(values)))
    hits = np.flatnonzero((values == np.repeat(mins, lengths)) & np.isfinite(values))
    segment = np.searchsorted(starts, hits, side="right") - 1
    first = np.ones(len(hits), dtype=bool)
    first[1:] = segment[1:] != segment[:-1]
    return segment[first], hits[first]


def _likelihood_rank(grid: _SearchGrid, pts: np.ndarray, pair_pt: np.ndarray, pair_cell: np.ndarray,
                     pair_block: np.ndarray) -> np.ndarray:
    """Smaller = more likely to contain the point: the squared distance to the box centre over the box
    size, and for simplices (whose boxes overlap much) how far outside the vertex simplex the point is."""
    offset = (pts[pair_pt] - 0.5 * (grid.lo[pair_cell] + grid.hi[pair_cell])) / np.maximum(grid.size[pair_cell], 1e-300)[:, None]
    rank = _dot(offset, offset)
    for b, maps in grid.affine.items():
        sel = np.flatnonzero(pair_block == b)
        if len(sel):
            local = pair_cell[sel] - grid.offsets[b]
            x0, inv = maps[0][local], maps[1][local]
            xi = np.matmul(inv, (pts[pair_pt[sel]] - x0)[:, :, None])[:, :, 0]
            with np.errstate(invalid="ignore"):
                rank[sel] = np.nan_to_num(_row_max(-np.hstack([1.0 - xi.sum(axis=1, keepdims=True), xi])), nan=np.inf)
    return rank


def _locate_chunk(mesh: Mesh, grid: _SearchGrid, pts: np.ndarray, tol: float, normal_tol: float):
    """block, cell, xi (p, 3) and distance of each point (block -1 where none accepts it)."""
    p = len(pts)
    block = np.full(p, -1, dtype=np.int64)
    cell = np.full(p, -1, dtype=np.int64)
    xi = np.zeros((p, 3))
    distance = np.zeros(p)
    pair_pt, pair_cell = _candidates(grid, pts)
    if len(pair_pt) == 0:
        return block, cell, xi, distance
    pair_block = grid.block_of[pair_cell]
    xi_all = np.zeros((len(pair_pt), 3))
    dist_all = np.zeros(len(pair_pt))
    score = np.full(len(pair_pt), np.inf)
    starts = np.flatnonzero(np.append(True, pair_pt[1:] != pair_pt[:-1]))
    # Round 1: each point's most likely candidate; a score of 0 (strictly inside a volume cell) cannot be
    # beaten, so round 2 tries the other candidates only of the points not settled.
    _, round1 = _segment_argmin(_likelihood_rank(grid, pts, pair_pt, pair_cell, pair_block), starts)
    _score_pairs(mesh, grid, pts, pair_pt, pair_cell, pair_block, round1, tol, normal_tol, xi_all, dist_all, score)
    todo = np.ones(p, dtype=bool)
    todo[pair_pt[round1[score[round1] == 0.0]]] = False
    rest = np.ones(len(pair_pt), dtype=bool)
    rest[round1] = False
    round2 = np.flatnonzero(rest & todo[pair_pt])
    _score_pairs(mesh, grid, pts, pair_pt, pair_cell, pair_block, round2, tol, normal_tol, xi_all, dist_all, score)
    _, win = _segment_argmin(score, starts)
    at = pair_pt[win]
    block[at] = pair_block[win]
    cell[at] = pair_cell[win] - grid.offsets[pair_block[win]]
    xi[at] = xi_all[win]
    distance[at] = dist_all[win]
    return block, cell, xi, distance


def locate(mesh: Mesh, points: np.ndarray, tol: float = 1e-9, *, normal_tol: float | None = None,
           allow_outside: bool = False) -> CellLocation:
    """Locate ``points`` (p, 3) (or (p, 2) for z = 0) in the cells of ``mesh``.

    ``tol``: how far outside the reference element (in reference coordinates) a point may lie.
    ``normal_tol``: for surface cells, the accepted distance to the cell's nearest point as a fraction
    of the cell size (its bounding-box diagonal); defaults to ``tol``. Where several cells accept a point, the one it lies
    deepest in wins (for a point strictly inside several volume cells, e.g. on a shared face within
    rounding, the one with the nearest box centre). A point no cell accepts raises
    :class:`InvalidInput` naming it, unless ``allow_outside`` (then its ``block`` is -1 and weights 0).
    """
    if not (tol >= 0 and math.isfinite(tol)):
        raise InvalidInput(f"locate: tol must be a finite number >= 0, got {tol!r}")
    normal_tol = tol if normal_tol is None else normal_tol
    if not (normal_tol >= 0 and math.isfinite(normal_tol)):
        raise InvalidInput(f"locate: normal_tol must be a finite number >= 0, got {normal_tol!r}")
    pts = _as_points(points)
    p = len(pts)
    margin = max(tol, normal_tol)
    grid = _grid(mesh, margin)
    k_max = max((REFERENCE_CELLS[name].n_nodes for name, _ in mesh.cells), default=1)
    block = np.full(p, -1, dtype=np.int64)
    cell = np.full(p, -1, dtype=np.int64)
    xi = np.zeros((p, 3))
    distance = np.zeros(p)
    for start in range(0, p, _POINT_CHUNK):
        rows = slice(start, start + _POINT_CHUNK)
        block[rows], cell[rows], xi[rows], distance[rows] = _locate_chunk(mesh, grid, pts[rows], tol, normal_tol)

    found = block >= 0
    if not allow_outside and not found.all():
        bad = int(np.nonzero(~found)[0][0])
        lo, hi = (mesh.points.min(axis=0), mesh.points.max(axis=0)) if mesh.n_points else (np.zeros(3), np.zeros(3))
        raise InvalidInput(
            f"locate: point {bad} at {pts[bad].tolist()} lies in no cell of the mesh (tol={tol}, normal_tol="
            f"{normal_tol}); {int((~found).sum())} of {p} points missed; mesh bounding box {lo.tolist()}..{hi.tolist()}")

    nodes = np.zeros((p, k_max), dtype=np.int64)
    weights = np.zeros((p, k_max))
    for b, (name, conn) in enumerate(mesh.cells):
        rows = np.nonzero(block == b)[0]
        if len(rows):
            ref = REFERENCE_CELLS[name]
            nodes[rows] = conn[cell[rows], :1]  # padding (weight 0) on a node of the cell: no NaN from elsewhere
            nodes[rows, : ref.n_nodes] = conn[cell[rows]]
            weights[rows, : ref.n_nodes] = ref.n(xi[rows, : ref.dim])
    return CellLocation(mesh.content_hash, mesh.n_points, block, cell, xi, distance, nodes, weights, grid.offsets)


def _check(mesh: Mesh, loc: CellLocation, what: str) -> None:
    if not isinstance(loc, CellLocation):
        raise InvalidInput(f"{what}: expected a CellLocation from locate(), got {type(loc).__name__}")
    if loc.n_mesh_points != mesh.n_points or loc.mesh_hash != mesh.content_hash:
        raise InvalidInput(f"{what}: the location was computed on another mesh ({loc.mesh_hash}, not {mesh.content_hash})")


def interpolate(mesh: Mesh, loc: CellLocation, values: np.ndarray) -> np.ndarray:
    """``sum_k N_k(xi) values[node_k]`` for nodal ``values`` (n_points, ...) -> (p, ...); NaN at missed points."""
    _check(mesh, loc, "interpolate")
    values = np.asarray(values)
    if values.ndim == 0 or values.shape[0] != mesh.n_points:
        raise InvalidInput(f"interpolate: values must have one row per mesh point ({mesh.n_points}), got shape {values.shape}")
    dtype = np.result_type(values.dtype, np.float64)
    flat = values.reshape(mesh.n_points, math.prod(values.shape[1:]))
    out = np.einsum("pk,pkc->pc", loc.weights.astype(dtype), flat[loc.nodes].astype(dtype, copy=False))
    missed = ~loc.found
    if missed.any():
        out[missed] = np.nan
    return out.reshape((loc.n_points,) + values.shape[1:])


def spread(mesh: Mesh, loc: CellLocation, forces: np.ndarray, *, drop_outside: bool = False) -> np.ndarray:
    """Transpose of :func:`interpolate`: point forces (p, ...) -> nodal forces (n_points, ...), ``f_k = sum N_k f``.

    Forces at points that were not found raise :class:`InvalidInput` (they would be lost) unless ``drop_outside``.
    """
    _check(mesh, loc, "spread")
    forces = np.asarray(forces)
    if forces.ndim == 0 or forces.shape[0] != loc.n_points:
        raise InvalidInput(f"spread: forces must have one row per located point ({loc.n_points}), got shape {forces.shape}")
    missed = ~loc.found
    if missed.any() and not drop_outside:
        bad = int(np.nonzero(missed)[0][0])
        raise InvalidInput(f"spread: point {bad} was not located in the mesh, its force would be lost "
                           f"(pass drop_outside=True to drop the {int(missed.sum())} missed points)")
    flat = forces.reshape(loc.n_points, math.prod(forces.shape[1:]))
    if missed.any():
        flat = np.where(missed[:, None], 0, flat)  # dropped: not even a NaN may reach a node
    nodes = loc.nodes.ravel()
    cols = []
    for c in range(flat.shape[1]):
        contrib = loc.weights * flat[:, c : c + 1]
        if np.iscomplexobj(contrib):
            cols.append(np.bincount(nodes, contrib.real.ravel(), mesh.n_points)
                        + 1j * np.bincount(nodes, contrib.imag.ravel(), mesh.n_points))
        else:
            cols.append(np.bincount(nodes, contrib.ravel(), mesh.n_points))
    out = np.stack(cols, axis=1) if cols else np.zeros((mesh.n_points, 0))
    return out.reshape((mesh.n_points,) + forces.shape[1:])
