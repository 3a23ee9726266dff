"""Conjugate gradients preconditioned by smoothed-aggregation AMG (pyamg), for large 3D elasticity without CHOLMOD.

The near-null space of the free body is the six rigid-body modes (three translations, three rotations,
built from the node coordinates; DOF of (node a, component i) is ``3 a + i`` as in the rest of the app).
Prescribed DOFs are kept in the matrix as decoupled rows (zero off-diagonals, the original diagonal) so
the operator keeps its 3x3 node blocks and aggregation works on nodes; the rigid-body modes are zero
there. The hierarchy is built once per matrix and kept: every later right-hand side costs only the
iterations. Each solve starts from the Galerkin multiple of the previous solution (the best multiple
in the energy norm, never worse than a zero start), which makes a sequence of nearby right-hand sides
(load steps, coupling iterations) cheap.

CG's dot products and the coarse solve run with one BLAS thread: on a busy machine OpenBLAS threads
waiting for a core made a 95k-DOF dot product take 15 ms instead of 0.05 ms.

Stopping rule: ||b - A x|| <= rtol ||b|| (relative residual, default :data:`DEFAULT_RTOL`). The error in
the energy norm is at most sqrt(cond(A)) times that; the bench reports its effect on the tip deflection.

>>> import numpy as np
>>> from apps.fem_app.bench import cantilever
>>> from apps.fem_app.model import FemModel
>>> from apps.fem_app.problem import problem_from_dict
>>> model = FemModel(problem_from_dict(cantilever("hexahedron", 2)))
>>> k, f, fixed = model.stiffness, model.load(1.0), model.fixed_dofs
>>> solver = AmgCg(k, fixed, model.problem.points, rtol=1e-10)
>>> u = np.zeros(len(f)); u[solver.free] = solver.solve(f[solver.free])
>>> r = f - k @ u; r[fixed] = 0.0
>>> bool(np.linalg.norm(r) <= 1e-10 * np.linalg.norm(f)), solver.iterations < 100
(True, True)
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from mupif_lite.errors import InstabilityError, InvalidInput

DEFAULT_RTOL = 1e-8
MAX_ITER = 2000
_SMOOTHER = ("gauss_seidel", {"sweep": "symmetric"})


def rigid_body_modes(points: np.ndarray) -> np.ndarray:
    """(3 n, 6): translations x, y, z and rotations about x, y, z (about the centroid), DOF 3 a + i."""
    x = np.asarray(points, float) - np.asarray(points, float).mean(axis=0)
    n = len(x)
    b = np.zeros((n, 3, 6))
    for i in range(3):
        b[:, i, i] = 1.0
    b[:, 1, 3], b[:, 2, 3] = -x[:, 2], x[:, 1]      # about x: (0, -z, y)
    b[:, 0, 4], b[:, 2, 4] = x[:, 2], -x[:, 0]      # about y: (z, 0, -x)
    b[:, 0, 5], b[:, 1, 5] = -x[:, 1], x[:, 0]      # about z: (-y, x, 0)
    return b.reshape(3 * n, 6)


class AmgCg:
    """Solves K_ff u_f = b_f for the free DOFs of ``k`` (all DOFs, node-major) with ``fixed`` DOFs removed.

    ``solve`` takes and returns vectors over the free DOFs (in increasing DOF order), like a factor.
    ``iterations`` and ``residual`` describe the last solve; ``setup_s`` the hierarchy's build time.
    """

    method = "amg-cg"

    def __init__(self, k: sp.spmatrix, fixed: np.ndarray, points: np.ndarray, rtol: float = DEFAULT_RTOL):
        import pyamg  # ~1 s to import: only when this solver is used
        n = k.shape[0]
        if n % 3 or len(points) * 3 != n:
            raise InvalidInput(f"amg-cg: {n} DOFs do not match 3 x {len(points)} nodes")
        if not 0.0 < rtol < 1.0:
            raise InvalidInput(f"amg-cg: rtol must be in (0, 1), got {rtol}")
        self.rtol = float(rtol)
        mask = np.ones(n, bool)
        mask[np.asarray(fixed, np.int64)] = False
        self.free = np.flatnonzero(mask)
        t0 = time.perf_counter()
        keep = sp.diags(mask.astype(float))
        diag = k.diagonal()
        a = keep @ sp.csr_matrix(k) @ keep + sp.diags(np.where(mask, 0.0, np.where(diag > 0, diag, 1.0)))
        self.a = sp.bsr_matrix(a, blocksize=(3, 3))
        b = rigid_body_modes(points)
        b[~mask] = 0.0
        # Jacobi-smoothed prolongation with the local (row-sum) weighting: no Arnoldi estimate of the
        # spectral radius (60 % of the setup at 95k DOFs); no candidate improvement (the rigid-body modes
        # are exact near-null vectors; the smoothing sweeps on them were half of the rest); a sparse LU on
        # the coarsest level (pyamg's default dense pseudo-inverse slowed every cycle 10x when BLAS threads
        # competed for the cores of a busy machine).
        with threadpool_limits(1, user_api="blas"):
            self.hierarchy = pyamg.smoothed_aggregation_solver(
                self.a, B=b, symmetry="hermitian", strength="symmetric",
                smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}),
                presmoother=_SMOOTHER, postsmoother=_SMOOTHER, improve_candidates=None, max_coarse=500,
                coarse_solver="splu")
        for level in self.hierarchy.levels:  # node blocks served the aggregation; CSR relaxes 2x faster
            for name in ("A", "P", "R"):
                if hasattr(level, name):
                    setattr(level, name, sp.csr_matrix(getattr(level, name)))
        self.a = sp.csr_matrix(self.a)
        self._preconditioner = self.hierarchy.aspreconditioner(cycle="V")
        self.setup_s = time.perf_counter() - t0
        self.iterations = 0
        self.residual = 0.0
        self._previous: np.ndarray | None = None

    def _start(self, rhs: np.ndarray) -> np.ndarray:
        x = self._previous
        if x is None:
            return np.zeros_like(rhs)
        ax = self.a @ x
        xax = float(x @ ax)
        return x * (float(x @ rhs) / xax) if xax > 0 else np.zeros_like(rhs)

    def solve(self, b_free: np.ndarray) -> np.ndarray:
        rhs = np.zeros(self.a.shape[0])
        rhs[self.free] = b_free
        norm_b = float(np.linalg.norm(rhs))
        if norm_b == 0.0:
            self.iterations, self.residual = 0, 0.0
            return np.zeros(len(self.free))
        count = [0]

        def counter(_: np.ndarray) -> None:
            count[0] += 1

        with threadpool_limits(1, user_api="blas"):
            x, _ = spla.cg(self.a, rhs, x0=self._start(rhs), rtol=self.rtol, atol=0.0, maxiter=MAX_ITER,
                           M=self._preconditioner, callback=counter)
        self.iterations = count[0]
        self.residual = float(np.linalg.norm(rhs - self.a @ x)) / norm_b
        if not np.all(np.isfinite(x)) or self.residual > 1e3 * self.rtol:
            raise InstabilityError(f"amg-cg: relative residual {self.residual:.2e} after {self.iterations} iterations "
                                   f"(target {self.rtol:.0e}); is the body fixed against rigid motions (or the tangent indefinite)? "
                                   f"A direct solver (--solver superlu) reports a singular matrix")
        self._previous = x
        return x[self.free]
