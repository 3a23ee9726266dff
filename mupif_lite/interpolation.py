"""Point location in a :class:`~mupif_lite.mesh.Mesh`, interpolation of nodal fields, and its exact transpose.

- :func:`locate` finds, for each point, a cell and the reference coordinates ``xi`` with ``x(xi) = point``.
  Candidate cells come from a sparse uniform grid of cell bounding boxes, built once per mesh and cached;
  the isoparametric map is inverted by Newton's method vectorised over all (point, candidate) pairs
  (one step for the affine triangle and tetra, iterations for tetra10, quad and hexahedron).
- Volume cells (tetra, tetra10, hexahedron) accept a point when ``xi`` lies in the reference element grown
  by ``tol``. Surface cells (triangle, quad; also a 2D mesh in the plane z = 0) project the point onto the
  cell (Gauss-Newton on ``|x(xi) - point|``) and accept it when ``xi`` is inside and the normal distance
  is at most ``normal_tol`` times the cell size; the signed distance is reported.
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
from .shapes import REFERENCE_CELLS, ReferenceCell

_NEWTON_MAX_ITER = 30
_NEWTON_STEP_TOL = 1e-13      # reference units; Newton converges quadratically, so the last step is ~1e-26
_XI_BOUND = 4.0               # clip diverging iterates of candidates far outside their cell
_MAX_BIN_ENTRIES_PER_CELL = 64
_CHUNK = 2048                 # (point, cell) pairs per vectorised Newton batch


@dataclass(eq=False)
class CellLocation:
    """Where each of p points lies: ``block`` (index into ``mesh.cells``, -1 if not found), ``cell`` (row in
    that block), ``xi`` (p, 3) reference coordinates (unused trailing ones are 0), ``distance`` (signed
    normal distance to a surface cell, 0 for volume cells), and the interpolation weights ``weights``
    (p, k_max) on mesh nodes ``nodes`` (p, k_max) (padded with weight 0)."""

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
    size: np.ndarray            # (n_cells,) box diagonals
    block_of: np.ndarray        # (n_cells,) block index
    offsets: np.ndarray         # (n_blocks + 1,) first global cell of each block


_CACHE: "weakref.WeakKeyDictionary[Mesh, dict[float, _SearchGrid]]" = weakref.WeakKeyDictionary()


def _cell_boxes(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    los, his, blocks, offsets = [], [], [], [0]
    for b, (_, conn) in enumerate(mesh.cells):
        xyz = mesh.points[conn]                      # (m, k, 3)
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
        spacing = float(np.median(extent)) or float(extent.max()) or 1.0
    while True:
        ilo = np.floor((glo - origin) / spacing).astype(np.int64)
        ihi = np.floor((ghi - origin) / spacing).astype(np.int64)
        counts = (ihi - ilo + 1).prod(axis=1) if n_cells else np.zeros(0, dtype=np.int64)
        if counts.sum() <= _MAX_BIN_ENTRIES_PER_CELL * n_cells + 1024:
            break
        spacing *= 2.0  # a few very large cells would cover too many bins
    dims = (ihi.max(axis=0) + 1) if n_cells else np.ones(3, dtype=np.int64)
    total = int(counts.sum())
    cell_rep = np.repeat(np.arange(n_cells), counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    span = (ihi - ilo + 1)[cell_rep]
    ix = ilo[cell_rep, 0] + local % span[:, 0]
    iy = ilo[cell_rep, 1] + (local // span[:, 0]) % span[:, 1]
    iz = ilo[cell_rep, 2] + local // (span[:, 0] * span[:, 1])
    keys = ix + dims[0] * (iy + dims[1] * iz)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    bin_keys, first = np.unique(keys, return_index=True)
    return _SearchGrid(margin, origin, spacing, dims, bin_keys, np.append(first, total).astype(np.int64),
                       cell_rep[order], lo, hi, size, block_of, offsets)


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


def _candidates(grid: _SearchGrid, pts: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(point index, global cell) pairs whose grown bounding box contains the point."""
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
    grow = (margin * grid.size[cells])[:, None] + 1e-12 * grid.size[cells][:, None]
    x = pts[pt]
    inside = np.all((x >= grid.lo[cells] - grow) & (x <= grid.hi[cells] + grow), axis=1)
    return pt[inside], cells[inside]


def _solve(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched solve of small (m, d, d) systems by Cramer's rule; ``ok`` is False where ``a`` is singular."""
    d = a.shape[1]
    if d == 2:
        det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
        adj = np.stack([np.stack([a[:, 1, 1], -a[:, 0, 1]], -1), np.stack([-a[:, 1, 0], a[:, 0, 0]], -1)], 1)
    else:
        c0 = np.cross(a[:, :, 1], a[:, :, 2])
        c1 = np.cross(a[:, :, 2], a[:, :, 0])
        c2 = np.cross(a[:, :, 0], a[:, :, 1])
        det = np.einsum("mi,mi->m", a[:, :, 0], c0)
        adj = np.stack([c0, c1, c2], axis=1)  # rows of the adjugate
    scale = np.abs(a).reshape(len(a), -1).max(axis=1) ** d
    ok = np.abs(det) > 1e-14 * scale
    safe = np.where(ok, det, 1.0)
    return np.einsum("mij,mj->mi", adj, b) / safe[:, None], ok


def _invert_map(ref: ReferenceCell, xyz: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve ``x(xi) = x`` (volume) or minimise ``|x(xi) - x|`` (surface) for m cells ``xyz`` (m, k, 3).

    Returns ``xi`` (m, d), the signed normal distance (m,) (0 for volume cells) and a converged mask.
    """
    m = len(x)
    # Cell-local coordinates, so that the rounding noise of a step is ~eps in reference units.
    origin = xyz[:, :1, :]
    xyz = xyz - origin
    x = x - origin[:, 0, :]
    xi = np.tile(ref.centroid, (m, 1))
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
        small = np.abs(step).max(axis=1) <= _NEWTON_STEP_TOL
        converged[active[ok & (small | ref.affine)]] = True
        # Stop on convergence, on a singular Jacobian, or for an iterate a whole element away from the
        # reference cell after a few steps (a candidate whose box, not whose cell, contains the point).
        done = ~ok | small | ref.affine | ((it >= 3) & (_violation(ref, xia) > 1.0))
        active = active[~done]
        if len(active) == 0:
            break
    distance = np.zeros(m)
    if ref.dim == 2:
        jac = np.matmul(xyz.transpose(0, 2, 1), ref.dn(xi))
        normal = np.cross(jac[:, :, 0], jac[:, :, 1])
        norm = np.linalg.norm(normal, axis=1)
        converged &= norm > 0
        normal /= np.where(norm > 0, norm, 1.0)[:, None]
        distance = np.einsum("mi,mi->m", x - np.matmul(ref.n(xi)[:, None, :], xyz)[:, 0, :], normal)
    return xi, distance, converged


def _violation(ref: ReferenceCell, xi: np.ndarray) -> np.ndarray:
    if ref.family == "simplex":
        worst = -np.hstack([1.0 - xi.sum(axis=1, keepdims=True), xi]).min(axis=1)
    else:
        worst = np.abs(xi).max(axis=1) - 1.0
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
            xi, dist, ok = _invert_map(ref, mesh.points[conn[cells - grid.offsets[b]]], pts[pair_pt[sel]])
            viol = _violation(ref, xi)
            rel_dist = np.abs(dist) / np.maximum(grid.size[cells], 1e-300)
            accept = ok & (viol <= tol) & (rel_dist <= normal_tol)
            score[sel] = np.where(accept, np.maximum(viol, rel_dist), np.inf)
            xi_all[sel, : ref.dim] = xi
            dist_all[sel] = dist


def locate(mesh: Mesh, points: np.ndarray, tol: float = 1e-9, *, normal_tol: float | None = None,
           allow_outside: bool = False) -> CellLocation:
    """Locate ``points`` (p, 3) (or (p, 2) for z = 0) in the cells of ``mesh``.

    ``tol``: how far outside the reference element (in reference coordinates) a point may lie.
    ``normal_tol``: for surface cells, the accepted normal distance as a fraction of the cell size
    (its bounding-box diagonal); defaults to ``tol``. Where several cells accept a point, the one it lies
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
    pair_pt, pair_cell = _candidates(grid, pts, margin)

    k_max = max((REFERENCE_CELLS[name].n_nodes for name, _ in mesh.cells), default=1)
    pair_block = grid.block_of[pair_cell] if len(pair_cell) else np.zeros(0, dtype=np.int64)
    xi_all = np.zeros((len(pair_pt), 3))
    dist_all = np.zeros(len(pair_pt))
    score = np.full(len(pair_pt), np.inf)
    # Round 1: each point's candidate with the nearest box centre; a score of 0 (strictly inside a volume
    # cell) cannot be beaten, so round 2 tries the other candidates only of the points not settled.
    centre = 0.5 * (grid.lo[pair_cell] + grid.hi[pair_cell])
    near = np.linalg.norm(pts[pair_pt] - centre, axis=1) / np.maximum(grid.size[pair_cell], 1e-300)
    order = np.lexsort((near, pair_pt))
    is_first = np.ones(len(order), dtype=bool)
    is_first[1:] = pair_pt[order[1:]] != pair_pt[order[:-1]]
    round1 = order[is_first]
    _score_pairs(mesh, grid, pts, pair_pt, pair_cell, pair_block, round1, tol, normal_tol, xi_all, dist_all, score)
    settled = np.zeros(p, dtype=bool)
    settled[pair_pt[round1[score[round1] == 0.0]]] = True
    round2 = order[~is_first]
    round2 = round2[~settled[pair_pt[round2]]]
    _score_pairs(mesh, grid, pts, pair_pt, pair_cell, pair_block, round2, tol, normal_tol, xi_all, dist_all, score)

    good = np.nonzero(np.isfinite(score))[0]
    order = good[np.lexsort((pair_cell[good], score[good], pair_pt[good]))]
    first = order[np.unique(pair_pt[order], return_index=True)[1]] if len(order) else order
    winner = np.full(p, -1, dtype=np.int64)
    winner[pair_pt[first]] = first

    found = winner >= 0
    if not allow_outside and not found.all():
        bad = int(np.nonzero(~found)[0][0])
        lo, hi = (mesh.points.min(axis=0), mesh.points.max(axis=0)) if mesh.n_points else (np.zeros(3), np.zeros(3))
        raise InvalidInput(
            f"locate: point {bad} at {pts[bad].tolist()} lies in no cell of the mesh (tol={tol}, normal_tol="
            f"{normal_tol}); {int((~found).sum())} of {p} points missed; mesh bounding box {lo.tolist()}..{hi.tolist()}")

    w = winner[found]
    block = np.full(p, -1, dtype=np.int64)
    cell = np.full(p, -1, dtype=np.int64)
    block[found] = pair_block[w]
    cell[found] = pair_cell[w] - grid.offsets[block[found]]
    xi = np.zeros((p, 3))
    xi[found] = xi_all[w]
    distance = np.zeros(p)
    distance[found] = dist_all[w]
    nodes = np.zeros((p, k_max), dtype=np.int64)
    weights = np.zeros((p, k_max))
    for b, (name, conn) in enumerate(mesh.cells):
        rows = np.nonzero(block == b)[0]
        if len(rows):
            ref = REFERENCE_CELLS[name]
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
    flat = values.reshape(mesh.n_points, -1)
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
    flat = forces.reshape(loc.n_points, -1)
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
