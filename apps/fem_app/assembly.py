"""Batched assembly over the elements of one block: geometry, stiffness, lumped mass, loads, strains.

Everything is vectorised over elements (numpy matmul / einsum); there is no Python loop over elements
or over local DOF pairs. Global DOF of (node a, component i) is ``3 a + i``. Strain matrices B use
:mod:`mupif_lite.voigt`'s order ``[xx, yy, zz, yz, zx, xy]`` with engineering shear.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from mupif_lite.errors import InvalidInput

from .elements import ElementType, FaceType

CHUNK = 4096  # elements per batch: bounds the memory of the (chunk, nq, 6, 3 nn) strain matrices


@dataclass
class BlockGeometry:
    """Derivatives of the shape functions at the Gauss points of every element of a block."""

    etype: ElementType
    conn: np.ndarray          # (ne, nn) 0-based node indices
    dndx: np.ndarray          # (ne, nq, nn, 3)
    wdet: np.ndarray          # (ne, nq)  |det J| * weight
    gauss_xyz: np.ndarray     # (ne, nq, 3)
    mean_dndx: np.ndarray | None = None   # (ne, nn, 3) element mean of dN/dx: B-bar elements only

    def subset(self, elems: np.ndarray) -> "BlockGeometry":
        mean = None if self.mean_dndx is None else self.mean_dndx[elems]
        return BlockGeometry(self.etype, self.conn[elems], self.dndx[elems], self.wdet[elems], self.gauss_xyz[elems], mean)

    @property
    def dofs(self) -> np.ndarray:
        """(ne, 3 nn) global DOFs of each element, node-major."""
        return (3 * self.conn[:, :, None] + np.arange(3)).reshape(len(self.conn), -1)

    @property
    def volumes(self) -> np.ndarray:
        return self.wdet.sum(axis=1)


def jacobians(etype: ElementType, xe: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J (ne, nq, 3, 3) with J_ik = dx_i/dxi_k, and dN/dxi (nq, nn, 3), at reference points ``xi``."""
    dn = etype.dshape(xi)
    jac = np.tensordot(xe, dn, axes=([1], [1]))               # (ne, i, nq, k)
    return np.ascontiguousarray(jac.transpose(0, 2, 1, 3)), dn


def det_inv3(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Determinant and inverse of stacked 3x3 matrices by cofactors (faster than LAPACK for tiny blocks)."""
    c00 = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c01 = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c02 = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    det = a[..., 0, 0] * c00 + a[..., 0, 1] * c01 + a[..., 0, 2] * c02
    inv = np.empty_like(a)
    inv[..., 0, 0], inv[..., 1, 0], inv[..., 2, 0] = c00, c01, c02
    inv[..., 0, 1] = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    inv[..., 1, 1] = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    inv[..., 2, 1] = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    inv[..., 0, 2] = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    inv[..., 1, 2] = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    inv[..., 2, 2] = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv /= det[..., None, None]
    return det, inv


def block_geometry(points: np.ndarray, conn: np.ndarray, etype: ElementType, labels: np.ndarray | None = None) -> BlockGeometry:
    xe = points[conn]
    jac, dn = jacobians(etype, xe, etype.gauss_points)
    det, jinv = det_inv3(jac)                                  # jinv[..., k, i] = dxi_k/dx_i
    scale = np.abs(xe.max(axis=1) - xe.min(axis=1)).max(axis=1)
    bad = np.abs(det).min(axis=1) <= 1e-12 * scale ** 3
    if bad.any():
        e = int(np.argmax(bad))
        name = f"element {int(labels[e])}" if labels is not None else f"element index {e}"
        raise InvalidInput(f"{etype.oofem_name} {name}: degenerate geometry (det J = {det[e].min():.3e}); nodes {conn[e].tolist()}")
    dndx = np.matmul(dn[None], jinv)                           # (ne, nq, nn, 3)
    gauss_xyz = np.tensordot(xe, etype.shape(etype.gauss_points), axes=([1], [1])).transpose(0, 2, 1)
    wdet = np.abs(det) * etype.gauss_weights
    mean = None
    if etype.bbar:  # volume mean of dN/dx: the divergence every Gauss point of the element sees
        mean = np.einsum("eq,eqai->eai", wdet, dndx) / wdet.sum(axis=1)[:, None, None]
    return BlockGeometry(etype, conn, dndx, wdet, np.ascontiguousarray(gauss_xyz), mean)


def strain_matrix(dndx: np.ndarray, mean_dndx: np.ndarray | None = None) -> np.ndarray:
    """B (ne, nq, 6, 3 nn) from dN/dx (ne, nq, nn, 3); with ``mean_dndx`` (ne, nn, 3) the B-bar matrix
    B + m (b_mean - b) / 3, m = [1 1 1 0 0 0]: the dilatation replaced by its element mean."""
    ne, nq, nn, _ = dndx.shape
    b = np.zeros((ne, nq, 6, nn, 3))
    dx, dy, dz = dndx[..., 0], dndx[..., 1], dndx[..., 2]
    if mean_dndx is not None:
        b[:, :, :3] = ((mean_dndx[:, None] - dndx) / 3.0)[:, :, None]
    b[:, :, 0, :, 0] += dx
    b[:, :, 1, :, 1] += dy
    b[:, :, 2, :, 2] += dz
    b[:, :, 3, :, 1] = dz
    b[:, :, 3, :, 2] = dy
    b[:, :, 4, :, 0] = dz
    b[:, :, 4, :, 2] = dx
    b[:, :, 5, :, 0] = dy
    b[:, :, 5, :, 1] = dx
    return b.reshape(ne, nq, 6, 3 * nn)


def element_stiffness(geom: BlockGeometry, d: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """K_e = sum_q B^T D B |J| w, (ne, 3nn, 3nn). ``d`` is (6, 6), (ne, 6, 6) or (ne, nq, 6, 6)."""
    ne, nq = geom.wdet.shape
    ndof = 3 * geom.etype.n_nodes
    ke = np.empty((ne, ndof, ndof)) if out is None else out
    d = np.asarray(d, float)
    for s in range(0, ne, CHUNK):
        sl = slice(s, min(s + CHUNK, ne))
        b = strain_matrix(geom.dndx[sl], None if geom.mean_dndx is None else geom.mean_dndx[sl])  # (c, nq, 6, ndof)
        if d.ndim == 2:
            db = np.matmul(d, b)
        elif d.ndim == 3:
            db = np.matmul(d[sl][:, None], b)
        else:
            db = np.matmul(d[sl], b)
        db *= geom.wdet[sl][:, :, None, None]
        c = b.shape[0]
        ke[sl] = np.matmul(b.reshape(c, nq * 6, ndof).transpose(0, 2, 1), db.reshape(c, nq * 6, ndof))
    return ke


def element_stiffness_isotropic(geom: BlockGeometry, lam: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """K_e for isotropic elasticity without B: with P[a i, b j] = sum_q w dN_a/dx_i dN_b/dx_j,
    K[a i, b j] = lam P[a i, b j] + mu P[a j, b i] + mu delta_ij sum_k P[a k, b k]. ``lam``, ``mu`` (ne,).
    B-bar: the energy is 2 mu |dev eps|^2 + kappa (div u)^2 with kappa = lam + 2 mu / 3, so the mean dilatation
    replaces kappa P (the Gauss-point divergence) by kappa V b_mean b_mean^T."""
    ne, nq = geom.wdet.shape
    nn = geom.etype.n_nodes
    ke = np.empty((ne, 3 * nn, 3 * nn))
    for s in range(0, ne, CHUNK):
        sl = slice(s, min(s + CHUNK, ne))
        g = geom.dndx[sl].reshape(-1, nq, 3 * nn)
        p = np.matmul((g * geom.wdet[sl][:, :, None]).transpose(0, 2, 1), g).reshape(-1, nn, 3, nn, 3)
        lap = np.einsum("eakbk->eab", p)
        k = lam[sl, None, None, None, None] * p + mu[sl, None, None, None, None] * p.transpose(0, 1, 4, 3, 2)
        for i in range(3):
            k[:, :, i, :, i] += mu[sl, None, None] * lap
        k = k.reshape(-1, 3 * nn, 3 * nn)
        if geom.mean_dndx is not None:
            kappa = (lam[sl] + 2.0 * mu[sl] / 3.0)[:, None, None]
            bm = geom.mean_dndx[sl].reshape(-1, 3 * nn)
            vol = geom.wdet[sl].sum(axis=1)[:, None, None]
            k += kappa * (vol * bm[:, :, None] * bm[:, None, :] - p.reshape(k.shape))
        ke[sl] = k
    return ke


class NodePattern:
    """The sparsity of K as 3x3 node blocks: built once per mesh; summing element matrices into it is
    nine bincounts plus scipy's BSR-to-CSR conversion (no sort of the DOF-level entries)."""

    def __init__(self, conns: list[np.ndarray], n_nodes: int):
        self.n_nodes = n_nodes
        keys = [(c[:, :, None] * n_nodes + c[:, None, :]).ravel() for c in conns]
        uniq, inv = np.unique(np.concatenate(keys), return_inverse=True)
        self.block_rows, self.block_cols = np.divmod(uniq, n_nodes)
        self.indptr = np.searchsorted(self.block_rows, np.arange(n_nodes + 1)).astype(np.int64)
        self.indices = self.block_cols.astype(np.int64)
        self.n_blocks = len(uniq)
        self.maps, start = [], 0
        for k in keys:
            self.maps.append(inv[start:start + len(k)])
            start += len(k)

    def assemble(self, local: list[np.ndarray]) -> sp.csr_matrix:
        """local[i]: (ne, 3 nn, 3 nn) element matrices of block i, node-major DOFs."""
        data = np.zeros((self.n_blocks, 3, 3))
        idx = np.concatenate(self.maps)
        for i in range(3):
            for j in range(3):
                vals = np.concatenate([self._blocks(k)[..., i, j].ravel() for k in local])
                data[:, i, j] = np.bincount(idx, weights=vals, minlength=self.n_blocks)
        n = 3 * self.n_nodes
        bsr = sp.bsr_matrix((data, self.indices, self.indptr), shape=(n, n))
        csr = bsr.tocsr()
        csr.has_sorted_indices = True
        return csr

    @staticmethod
    def _blocks(ke: np.ndarray) -> np.ndarray:
        ne, nd, _ = ke.shape
        nn = nd // 3
        return ke.reshape(ne, nn, 3, nn, 3).transpose(0, 1, 3, 2, 4)   # (ne, a, b, i, j)


def scatter_matrix(dofs: list[np.ndarray], local: list[np.ndarray], n_dofs: int) -> sp.csr_matrix:
    """Sum element matrices (ne, k, k) into one CSR matrix (duplicates summed by scipy's C code)."""
    rows = np.concatenate([np.repeat(dd, dd.shape[1], axis=1).ravel() for dd in dofs])
    cols = np.concatenate([np.tile(dd, (1, dd.shape[1])).ravel() for dd in dofs])
    data = np.concatenate([k.ravel() for k in local])
    m = sp.coo_matrix((data, (rows, cols)), shape=(n_dofs, n_dofs)).tocsr()
    m.sum_duplicates()
    return m


def lumped_mass(points: np.ndarray, conn: np.ndarray, etype: ElementType, density: np.ndarray) -> np.ndarray:
    """HRZ lumping: diagonal of the consistent mass rescaled to the element mass; (ne, nn) per node."""
    xi, w = etype.mass_rule()
    jac, _ = jacobians(etype, points[conn], xi)
    wdet = np.abs(np.linalg.det(jac)) * w                      # (ne, nqm)
    n = etype.shape(xi)                                        # (nqm, nn)
    diag = wdet @ (n * n)                                      # (ne, nn)
    vol = wdet.sum(axis=1)
    return diag * (density * vol / diag.sum(axis=1))[:, None]


def body_force(geom: BlockGeometry, density: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Consistent nodal forces of rho * g over each element: (ne, nn, 3)."""
    n = geom.etype.shape(geom.etype.gauss_points)              # (nq, nn)
    mass_weights = (geom.wdet * density[:, None]) @ n          # (ne, nn) = int rho N_a dV
    return mass_weights[:, :, None] * np.asarray(accel, float)[None, None, :]


def surface_force(points: np.ndarray, face_nodes: np.ndarray, ftype: FaceType, traction: np.ndarray) -> np.ndarray:
    """Consistent nodal forces of a constant traction over faces (nf, k) -> (nf, k, 3)."""
    xf = points[face_nodes]                                    # (nf, k, 3)
    tang = np.einsum("qak,fai->fqik", ftype.dshape, xf)       # (nf, nq, 3, 2)
    area = np.linalg.norm(np.cross(tang[..., 0], tang[..., 1]), axis=-1) * ftype.weights  # (nf, nq)
    return (area @ ftype.shape)[:, :, None] * np.asarray(traction, float)[None, None, :]


def element_displacements(geom: BlockGeometry, u: np.ndarray) -> np.ndarray:
    return u.reshape(-1, 3)[geom.conn]                        # (ne, nn, 3)


def gauss_strain(geom: BlockGeometry, u: np.ndarray) -> np.ndarray:
    """Voigt strain (engineering shear) at the Gauss points: (ne, nq, 6)."""
    g = np.einsum("eqak,eai->eqik", geom.dndx, element_displacements(geom, u), optimize=True)  # du_i/dx_k
    eps = np.empty(g.shape[:2] + (6,))
    eps[..., 0], eps[..., 1], eps[..., 2] = g[..., 0, 0], g[..., 1, 1], g[..., 2, 2]
    eps[..., 3] = g[..., 1, 2] + g[..., 2, 1]
    eps[..., 4] = g[..., 2, 0] + g[..., 0, 2]
    eps[..., 5] = g[..., 0, 1] + g[..., 1, 0]
    if geom.mean_dndx is not None:
        div_mean = np.einsum("eai,eai->e", geom.mean_dndx, element_displacements(geom, u))
        eps[..., :3] += ((div_mean[:, None] - np.einsum("eqii->eq", g)) / 3.0)[..., None]
    return eps


def internal_force(geom: BlockGeometry, stress: np.ndarray) -> np.ndarray:
    """Element internal forces sum_q B^T sigma |J| w from Voigt stresses (ne, nq, 6): (ne, nn, 3)."""
    s = stress * geom.wdet[:, :, None]
    sx, sy, sz, syz, szx, sxy = (s[..., i] for i in range(6))
    tensor = np.stack([np.stack([sx, sxy, szx], -1), np.stack([sxy, sy, syz], -1), np.stack([szx, syz, sz], -1)], -2)
    f = np.einsum("eqik,eqak->eai", tensor, geom.dndx, optimize=True)
    if geom.mean_dndx is not None:  # B-bar^T sigma = B^T sigma + (b_mean - b) tr(sigma) / 3
        p = (sx + sy + sz) / 3.0
        f += np.einsum("eq,eqai->eai", p, geom.mean_dndx[:, None] - geom.dndx, optimize=True)
    return f


def scatter_vector(conn: np.ndarray, values: np.ndarray, n_nodes: int) -> np.ndarray:
    """Sum per-element nodal vectors (ne, nn, 3) into a global DOF vector (3 n_nodes,)."""
    out = np.zeros((n_nodes, 3))
    for i in range(3):
        out[:, i] = np.bincount(conn.ravel(), weights=values[..., i].ravel(), minlength=n_nodes)
    return out.ravel()
