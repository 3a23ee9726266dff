"""Linear algebra of the three analyses: a kept factorisation, the stable explicit step, central differences.

- :class:`Factor` factorises once (CHOLMOD through scikit-sparse, or SuperLU) and back-substitutes for
  every new right-hand side; ``amg-cg`` (:mod:`.amg`, pip-only pyamg) keeps an AMG hierarchy instead.
- :func:`choose_solver` resolves ``auto``: CHOLMOD when importable; else SuperLU for small systems
  (< AUTO_AMG_MIN_DOFS free DOFs) and for analyses announcing many solves with one matrix, else AMG-CG.
  Measured on the hex8 cantilever (2 shared cores, loaded): first solve SuperLU / AMG-CG 0.38 / 0.41 s at
  9k DOFs, 1.4 / 0.66 s at 20k, 44 / 2.0 s at 37k; a further right-hand side 0.23 / 0.6 s at 37k, so a
  kept SuperLU factor pays off after ~100 solves there (SuperLU: 231 s to factorise 95k DOFs).
- :class:`ConstrainedSystem` partitions K into free / prescribed DOFs and keeps the factor of K_ff.
- :func:`stable_time_step` gives 2 / omega_max with omega_max^2 = lambda_max(M^-1 K) on the free DOFs, from
  Lanczos (scipy ``eigsh``); if Lanczos does not converge it falls back to the Gershgorin bound, which is
  an upper bound of lambda_max and therefore a safe (smaller) step. Mass-proportional damping C = c M
  does not change the central-difference limit (the Jury conditions give omega dt < 2 for every c >= 0).
- :class:`CentralDifference` is OOFEM DEIDynamic's update written in increments:
  ``w_{n+1/2} = c1 w_{n-1/2} + dt^2 / ((1 + c dt/2) m) (f - K u_n)``, ``u_{n+1} = u_n + w_{n+1/2}``,
  ``c1 = (1 - c dt/2) / (1 + c dt/2)``; this is algebraically the same as OOFEM's three-level formula.
  The mass scaling is folded into the rows of K once, so a step is one in-place sparse product plus
  three vector operations.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mupif_lite.errors import InstabilityError, InvalidInput

from .block_product import BlockMatrix3

try:
    from sksparse.cholmod import cholesky as _cholmod_cholesky, CholmodNotPositiveDefiniteError
    HAVE_CHOLMOD = True
except ImportError:  # scikit-sparse not installed: SuperLU
    HAVE_CHOLMOD = False

try:
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec  # y += A x, in place
except ImportError:  # pragma: no cover - private scipy API moved
    _csr_matvec = None


SOLVERS = ("auto", "cholmod", "superlu", "amg-cg")
AUTO_AMG_MIN_DOFS = 15_000        # free DOFs from which auto picks AMG-CG over SuperLU (no CHOLMOD)
AUTO_DIRECT_MIN_SOLVES = 100      # announced solves with one matrix from which auto keeps a SuperLU factor


def check_solver(name: str, where: str = "solver") -> str:
    if name not in SOLVERS:
        raise InvalidInput(f"{where}: {name!r} is not one of {', '.join(SOLVERS)}")
    return name


def choose_solver(requested: str, n_free: int, expected_solves: int = 1) -> str:
    """The concrete solver for ``requested`` (see the module docstring for the ``auto`` rule)."""
    check_solver(requested)
    if requested != "auto":
        return requested
    if HAVE_CHOLMOD:
        return "cholmod"
    if n_free < AUTO_AMG_MIN_DOFS or expected_solves >= AUTO_DIRECT_MIN_SOLVES:
        return "superlu"
    return "amg-cg"


class Factor:
    """A factorisation of a symmetric positive definite matrix, kept for repeated solves."""

    def __init__(self, a: sp.spmatrix, method: str = "auto"):
        a = sp.csc_matrix(a)
        if method == "auto":
            method = "cholmod" if HAVE_CHOLMOD else "superlu"
        if a.shape[0] == 0:
            self.method, self._solve = method, lambda b: np.zeros_like(b)
            return
        self.method = method
        if method == "cholmod":
            if not HAVE_CHOLMOD:
                raise InvalidInput("solver 'cholmod' needs scikit-sparse (pip install scikit-sparse==0.4.16)")
            asym = abs(a - a.T).max() if a.nnz else 0.0
            if asym <= 1e-12 * abs(a).max():
                try:
                    self._solve = _cholmod_cholesky(a)
                    return
                except CholmodNotPositiveDefiniteError:
                    pass  # an indefinite tangent (softening) may still be regular: LU below
            method = self.method = "superlu"
        if method == "superlu":
            try:
                self._solve = spla.splu(a).solve
            except RuntimeError as exc:
                raise InstabilityError(f"stiffness matrix is singular (is the body fixed against rigid motions?): {exc}") from exc
        else:
            raise InvalidInput(f"solver {method!r} is not a direct solver (cholmod, superlu)")

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = self._solve(np.asarray(b, float))
        if not np.all(np.isfinite(x)):
            raise InstabilityError("linear solve produced non-finite values (singular stiffness: missing supports?)")
        return x


class ConstrainedSystem:
    """K u = f with u prescribed on ``fixed`` DOFs: u_f = K_ff^-1 (f_f - K_fp u_p); the factor (or the AMG
    hierarchy) is kept. ``points`` (n_nodes, 3) are needed by amg-cg (rigid-body modes); ``expected_solves``
    is the number of right-hand sides the caller announces for this matrix (``auto`` weighs it)."""

    def __init__(self, k: sp.csr_matrix, fixed: np.ndarray, method: str = "auto", points: np.ndarray | None = None,
                 expected_solves: int = 1, rtol: float | None = None):
        n = k.shape[0]
        self.k = k
        self.fixed = np.asarray(fixed, np.int64)
        mask = np.ones(n, bool)
        mask[self.fixed] = False
        self.free = np.flatnonzero(mask)
        rows = k[self.free]
        self.k_fp = rows[:, self.fixed]
        self._rows = rows
        self.method = choose_solver(method, len(self.free), expected_solves)
        if self.method == "amg-cg" and points is None:
            raise InvalidInput("solver 'amg-cg' needs the node coordinates (rigid-body modes)")
        self.points = points
        self.rtol = rtol
        self._factor: Factor | None = None
        self._k_ff: sp.csr_matrix | None = None
        self.factorisations = 0

    @property
    def k_ff(self) -> sp.csr_matrix:
        """K on the free DOFs (the direct solvers factorise it; amg-cg works on K with decoupled fixed rows)."""
        if self._k_ff is None:
            self._k_ff = self._rows[:, self.free]
        return self._k_ff

    @property
    def factor(self):
        """The kept Factor, or the AmgCg (same ``solve``) for amg-cg."""
        if self._factor is None:
            if self.method == "amg-cg":
                from .amg import DEFAULT_RTOL, AmgCg
                self._factor = AmgCg(self.k, self.fixed, self.points, self.rtol or DEFAULT_RTOL)
            else:
                self._factor = Factor(self.k_ff, self.method)
            self.factorisations += 1
        return self._factor

    def info(self) -> dict:
        """The solver of this system and, once amg-cg has solved, its last iterations and residual."""
        out: dict = {"method": self.method, "free_dofs": int(len(self.free))}
        if self.method == "amg-cg" and self._factor is not None:
            f = self._factor
            out.update(iterations=f.iterations, relative_residual=f.residual, rtol=f.rtol, setup_s=f.setup_s)
        return out

    def solve(self, f: np.ndarray, u_fixed: np.ndarray) -> np.ndarray:
        u = np.zeros(self.k.shape[0])
        u[self.fixed] = u_fixed
        rhs = f[self.free]
        if len(self.fixed):
            rhs = rhs - self.k_fp @ u_fixed
        u[self.free] = self.factor.solve(rhs)
        return u


def stable_time_step(k: sp.csr_matrix, mass: np.ndarray, fixed: np.ndarray) -> tuple[float, float, str]:
    """(dt_crit, lambda_max, method) for central differences with the diagonal mass ``mass``."""
    n = k.shape[0]
    mask = np.ones(n, bool)
    mask[fixed] = False
    free = np.flatnonzero(mask)
    if len(free) == 0:
        return float("inf"), 0.0, "no free DOFs"
    m = mass[free]
    if np.any(m <= 0):
        node = int(free[np.argmax(m <= 0)] // 3)
        raise InvalidInput(f"explicit dynamics needs mass at every free DOF; node row {node} has zero mass "
                           f"(is the density 0, e.g. 'IsoLE ... d 0.'?)")
    s = 1.0 / np.sqrt(m)
    a = sp.diags(s) @ k[free][:, free] @ sp.diags(s)
    a = sp.csr_matrix(a)
    if len(free) <= 200:
        lam, method = float(np.linalg.eigvalsh(a.toarray())[-1]), "dense eigenvalues"
    else:
        try:
            tol = 1e-8  # ARPACK's residual tolerance bounds |lambda - theta| <= tol * theta: use the upper end
            # a fixed start vector: ARPACK's own is random, so the estimate moved by round-off from run to
            # run (a resumed run must report the same critical step as the uninterrupted one)
            v0 = np.random.default_rng(0).uniform(0.5, 1.5, a.shape[0])
            theta = float(spla.eigsh(a, k=1, which="LA", tol=tol, ncv=min(len(free), 48), v0=v0,
                                     maxiter=20 * len(free), return_eigenvectors=False)[0])
            lam, method = theta * (1.0 + tol), "Lanczos (eigsh)"
        except spla.ArpackNoConvergence:
            lam, method = float(np.abs(a).sum(axis=1).max()), "Gershgorin bound"
    if not lam > 0:
        return float("inf"), lam, method
    return 2.0 / np.sqrt(lam), lam, method


class CentralDifference:
    """Explicit central differences with a lumped mass and mass damping on a fixed DOF set.

    The increment's product with K needs only the state, not the next step's force: :meth:`prepare_increment`
    forms it ahead (an app does it after it has replied, while its caller works) and the next :meth:`step`
    uses it, re-forming only the rows whose force was set since (:meth:`set_force_rows`), in the same order
    of sums, so a step taken with it has the same bits as one without.

    >>> k = sp.csr_matrix(np.array([[2.0, -1.0], [-1.0, 2.0]]))
    >>> a = CentralDifference(k, np.ones(2), np.zeros(0, np.int64), 0.1, 0.0, np.array([0.0, 0.01]), np.zeros(2))
    >>> b = CentralDifference(k, np.ones(2), np.zeros(0, np.int64), 0.1, 0.0, np.array([0.0, 0.01]), np.zeros(2))
    >>> a.prepare_increment(); a.set_force_rows(np.array([1]), np.array([0.3])); b.set_force_rows(np.array([1]), np.array([0.3]))
    >>> a.step(); b.step(); bool(np.array_equal(a.u, b.u)), a.increments_ahead
    (True, 1)
    """

    def __init__(self, k: sp.csr_matrix, mass: np.ndarray, fixed: np.ndarray, dt: float, damping: float,
                 u0: np.ndarray, v0: np.ndarray):
        self.k = sp.csr_matrix(k)
        self.n = k.shape[0]
        self.fixed = np.asarray(fixed, np.int64)
        free_mask = np.ones(self.n, bool)
        free_mask[self.fixed] = False
        if np.any(mass[free_mask] <= 0):
            node = int(np.flatnonzero(free_mask & (mass <= 0))[0] // 3)
            raise InvalidInput(f"explicit dynamics needs mass at every free DOF; node row {node} has zero mass "
                               f"(is the density 0, e.g. 'IsoLE ... d 0.'?)")
        self.inv_mass = np.where(free_mask, 1.0 / np.where(free_mask, mass, 1.0), 0.0)
        self.mass = mass
        self.damping = float(damping)
        self.u = np.array(u0, float)
        self.dt = 0.0
        self.w = np.array(v0, float)          # rescaled to dt * v0 by set_dt: u_{-1} = u_0 - dt v_0
        self.w[self.fixed] = 0.0
        self._y = np.empty(self.n)
        self._force = np.zeros(self.n)
        self._g = np.zeros(self.n)
        self._ahead = np.empty(self.n)      # g + A u formed ahead for the next step (valid while _ahead_rows is a list)
        self._ahead_rows: list[np.ndarray] | None = None    # the DOFs whose force was set since it was formed
        self.increments_ahead = 0           # steps that used an increment formed ahead
        self.set_dt(dt)

    def set_dt(self, dt: float) -> None:
        """(Re)build the mass-scaled operator for a step ``dt``; the increment keeps the velocity."""
        a = 0.5 * self.damping * dt
        self.c1 = (1.0 - a) / (1.0 + a)
        self.scale = dt * dt / (1.0 + a) * self.inv_mass        # zero on fixed rows
        rows = sp.diags(-self.scale) @ self.k
        self.a_mat = sp.csr_matrix(rows)
        self.a_mat.eliminate_zeros()
        self.a_mat.sort_indices()
        # the product by 3 x 3 blocks (.block_product); scipy's CSR one for a size not of 3-DOF nodes
        self.blocks = BlockMatrix3.from_csr(self.a_mat) if _csr_matvec is not None else None
        if self.blocks is not None:
            self.a_mat = None            # one copy of the operator (the blocks are 0.7 of its bytes)
        self.w *= (dt / self.dt) if self.dt > 0 else dt
        self.dt = dt
        self._g = self.scale * self._force
        self._ahead_rows = None

    def set_force(self, f: np.ndarray) -> None:
        self._force = np.array(f, float)
        np.multiply(self.scale, self._force, out=self._g)
        self._ahead_rows = None

    def set_force_rows(self, dofs: np.ndarray, values: np.ndarray) -> None:
        """The force at ``dofs`` only (the others keep theirs): as set_force with the whole vector, bit for bit."""
        self._force[dofs] = values
        self._g[dofs] = self.scale[dofs] * self._force[dofs]
        if self._ahead_rows is not None:
            self._ahead_rows.append(np.asarray(dofs, np.int64))

    def _increment(self, out: np.ndarray) -> np.ndarray:
        """dt^2/((1+a) m) (f - K u) into ``out``: one in-place sparse product."""
        if _csr_matvec is None:  # pragma: no cover
            np.add(self._g, self.a_mat @ self.u, out=out)
            return out
        out[:] = self._g
        if self.blocks is not None:
            self.blocks.add_product(self.u, out)
            return out
        a = self.a_mat
        _csr_matvec(self.n, self.n, a.indptr, a.indices, a.data, self.u, out)
        return out

    def prepare_increment(self) -> None:
        """Form the next step's increment now, with the force as it is (see the class docstring)."""
        if self._ahead_rows is None:
            self._increment(self._ahead)
            self._ahead_rows = []

    def _increment_ahead(self) -> np.ndarray:
        """The increment formed ahead, its rows of a force set since formed again (g_i first, then the row's
        products in order: the sums of a whole product), into the step's buffer; it is used up."""
        y, self._ahead, self._y = self._ahead, self._y, self._ahead
        rows, self._ahead_rows = self._ahead_rows, None
        if rows and self.blocks is not None:
            nodes = np.unique(np.concatenate(rows) // 3)
            dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
            y[dofs] = self._g[dofs]
            self.blocks.add_rows_product(self.u, y, nodes)
        elif rows:
            dofs = np.unique(np.concatenate(rows))
            sub = self.a_mat[dofs]
            part = self._g[dofs]
            _csr_matvec(len(dofs), self.n, sub.indptr, sub.indices, sub.data, self.u, part)
            y[dofs] = part
        self.increments_ahead += 1
        return y

    def step(self, u_fixed_next: np.ndarray | None = None) -> None:
        y = self._increment_ahead() if self._ahead_rows is not None and _csr_matvec is not None \
            else self._increment(self._y)
        if self.c1 != 1.0:
            self.w *= self.c1
        self.w += y
        if u_fixed_next is not None:
            self.w[self.fixed] = u_fixed_next - self.u[self.fixed]
        self.u += self.w

    def velocity(self, u_fixed_next: np.ndarray | None = None) -> np.ndarray:
        """v_n = (u_{n+1} - u_{n-1}) / (2 dt), with u_{n+1} from the next increment (not stored)."""
        nxt = self.c1 * self.w + self._increment(np.empty(self.n))
        if u_fixed_next is not None:
            nxt[self.fixed] = u_fixed_next - self.u[self.fixed]
        return (self.w + nxt) / (2.0 * self.dt)
