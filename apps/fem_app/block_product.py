"""y += A x for a sparse matrix of 3 x 3 blocks (a mesh with three DOFs per node: one block per pair of
coupled nodes), the explicit step's one product.

scipy's csr_matvec reads a column index per entry (12 bytes an entry); the blocks read one per nine
entries (8.4 bytes) and keep the three rows' sums in registers: at refine 8 of the cantilever (154k DOFs,
11.5M entries) 6.8–9.2 ms against 9.9–13.2 ms a product (five alternating rounds, loaded box); a whole
explicit step 0.51–0.73 of the CSR one (`mupif-lite bench fem`, "by 3 x 3 blocks / by scipy's CSR
product"). Each row sums g_i first, then its blocks in increasing block column, each block's three
columns in order: the sums of csr_matvec on the sorted CSR. Zero entries a block holds beside a CSR's
nonzeros add a signed zero product (a value changes only where the sum was an exact zero, and then
only its sign).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit


@njit(cache=True, nogil=True, boundscheck=False)
def _add_block_rows_product(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, x: np.ndarray,
                            out: np.ndarray, rows: np.ndarray) -> None:
    for k in range(len(rows)):
        i = rows[k]
        y0, y1, y2 = out[3 * i], out[3 * i + 1], out[3 * i + 2]
        for jj in range(indptr[i], indptr[i + 1]):
            j = 3 * indices[jj]
            x0, x1, x2 = x[j], x[j + 1], x[j + 2]
            d = data[jj]
            y0 = y0 + d[0, 0] * x0
            y0 = y0 + d[0, 1] * x1
            y0 = y0 + d[0, 2] * x2
            y1 = y1 + d[1, 0] * x0
            y1 = y1 + d[1, 1] * x1
            y1 = y1 + d[1, 2] * x2
            y2 = y2 + d[2, 0] * x0
            y2 = y2 + d[2, 1] * x1
            y2 = y2 + d[2, 2] * x2
        out[3 * i], out[3 * i + 1], out[3 * i + 2] = y0, y1, y2


class BlockMatrix3:
    """A square sparse matrix as 3 x 3 blocks, for ``out += A x`` over all rows or a few nodes' rows.

    >>> a = sp.random(9, 9, density=0.5, random_state=1, format="csr")
    >>> b = BlockMatrix3.from_csr(a)
    >>> x, out = np.arange(9.0), np.ones(9)
    >>> b.add_product(x, out); bool(np.allclose(out, 1.0 + a @ x))
    True
    """

    def __init__(self, bsr: sp.bsr_matrix):
        self.n = bsr.shape[0]
        self.indptr = bsr.indptr.astype(np.int64)
        self.indices = bsr.indices.astype(np.int32)
        self.data = np.ascontiguousarray(bsr.data)
        self.all_rows = np.arange(self.n // 3, dtype=np.int64)

    @classmethod
    def from_csr(cls, a: sp.csr_matrix) -> "BlockMatrix3 | None":
        """The blocks of ``a``, or None when its size is not a multiple of 3."""
        if a.shape[0] != a.shape[1] or a.shape[0] % 3:
            return None
        b = sp.csr_matrix(a).tobsr(blocksize=(3, 3))
        b.sort_indices()
        return cls(b)

    def add_product(self, x: np.ndarray, out: np.ndarray) -> None:
        _add_block_rows_product(self.indptr, self.indices, self.data, x, out, self.all_rows)

    def add_rows_product(self, x: np.ndarray, out: np.ndarray, nodes: np.ndarray) -> None:
        """``out += A x`` on the three rows of each node in ``nodes`` (distinct) only: the same sums as
        :meth:`add_product` gives those rows."""
        _add_block_rows_product(self.indptr, self.indices, self.data, x, out, np.asarray(nodes, np.int64))
