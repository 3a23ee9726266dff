"""The explicit step's product by 3 x 3 blocks (apps/fem_app/block_product.py): the sums of scipy's
csr_matvec on the sorted CSR, bit for bit, over all rows and over a few nodes' rows."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse._sparsetools import csr_matvec

from apps.fem_app.block_product import BlockMatrix3
from apps.fem_app.model import FemModel
from apps.fem_app.problem import problem_from_dict

from .test_force_rows import clamped_bar


def operator() -> sp.csr_matrix:
    """A mass-scaled stiffness as the integrator forms it: rows of the clamped DOFs zero, zeros dropped."""
    model = FemModel(problem_from_dict(clamped_bar()))
    scale = np.random.default_rng(0).uniform(0.5, 2.0, model.n_dofs)
    scale[model.fixed_dofs] = 0.0
    a = sp.csr_matrix(sp.diags(-scale) @ model.stiffness)
    a.eliminate_zeros()
    a.sort_indices()
    return a


def test_the_block_product_has_the_bits_of_the_sorted_csr_product_on_every_row_and_on_a_few():
    a = operator()
    blocks = BlockMatrix3.from_csr(a)
    rng = np.random.default_rng(1)
    x, g = rng.standard_normal(a.shape[0]), rng.standard_normal(a.shape[0])
    ref = g.copy()
    csr_matvec(a.shape[0], a.shape[1], a.indptr, a.indices, a.data, x, ref)
    ours = g.copy()
    blocks.add_product(x, ours)
    assert ours.tobytes() == ref.tobytes()
    nodes = np.array([0, 3, 7])
    dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
    part = np.zeros(a.shape[0])
    part[dofs] = g[dofs]
    blocks.add_rows_product(x, part, nodes)
    assert part[dofs].tobytes() == ref[dofs].tobytes() and not part[np.setdiff1d(np.arange(len(part)), dofs)].any()
    assert a.nnz < blocks.data.size          # the clamped rows' zeros are held in blocks: they changed nothing


def test_a_matrix_not_of_three_dof_blocks_keeps_the_csr_product():
    assert BlockMatrix3.from_csr(sp.identity(10, format="csr")) is None
