"""Periodic RVE algorithms, written once against the Backend interface (builtin and YADE backends).

- Love-Weber stress (seed eq. 15): sigma = (1/V) sum_c [f^c (x) l^c]^sym with f^c the force on the
  first sphere and l^c the branch vector from it to the (image of the) second; tension positive.
- The boundary stress: the same sum taken only over the periodic images, (1/V) sum_c f^c (x) (h k^c);
  in equilibrium (zero resultant on every sphere) both are equal.
- Analytical (Voigt) stiffness (seed eq. 17), an upper bound of the relaxed one.
- Homogeneous deformation: a strain increment is reached exactly in n steps through a constant
  velocity gradient L with (I + dt L)^n = F, then the packing is relaxed to a stated unbalanced force.
- The numerical tangent: one strain perturbation per Voigt component from a saved state.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm, logm

from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.voigt import stress_to_voigt, tangent_to_voigt, voigt_to_strain

from .backend import Backend

# Strain step of the numerical tangent, the measured optimum of the relaxed RVE tangent at the FE² scene's
# relax_tol 1e-9 (`python3 -m apps.dem_app.tangent_delta_bench`, table in README's FE² section): smaller steps
# lose the eq. 17 bound to the relaxed response's jumps (at 1e-6 the diagonal turns negative), larger ones
# truncate. At the app's default relax_tol 1e-3 the optimum is 3e-5
TANGENT_DELTA = 1e-5


def love_weber_stress(contacts: dict[str, np.ndarray], volume: float) -> np.ndarray:
    """eq. 15 from a contacts() dict (``force`` acts on sphere id2): Voigt (6,)."""
    s = -np.einsum("ci,cj->ij", contacts["force"], contacts["branch"]) / volume
    return stress_to_voigt(s)


def boundary_stress(contacts: dict[str, np.ndarray], cell: np.ndarray) -> np.ndarray:
    """Forces carried across the periodic boundary times the cell vectors they span, over V: Voigt (6,)."""
    span = contacts["shift"] @ np.asarray(cell).T
    s = -np.einsum("ci,cj->ij", contacts["force"], span) / abs(np.linalg.det(cell))
    return stress_to_voigt(s)


def analytical_stiffness(contacts: dict[str, np.ndarray], volume: float) -> np.ndarray:
    """eq. 17: D_ijkl = 1/V sum |l|^2 [(kN-kT) n_i n_j n_k n_l + kT/4 (n_i n_l d_jk + n_i n_k d_jl
    + n_j n_l d_ik + n_j n_k d_il)], returned as 6x6 (mupif_lite.voigt convention)."""
    n = contacts["normal"]
    l2 = np.einsum("ci,ci->c", contacts["branch"], contacts["branch"])
    kn, kt = contacts["kn"], contacts["ks"]
    d = np.eye(3)
    c4 = np.einsum("c,ci,cj,ck,cl->ijkl", l2 * (kn - kt), n, n, n, n)
    nn = np.einsum("c,ci,cj->ij", l2 * kt / 4.0, n, n)
    c4 += (np.einsum("il,jk->ijkl", nn, d) + np.einsum("ik,jl->ijkl", nn, d)
           + np.einsum("jl,ik->ijkl", nn, d) + np.einsum("jk,il->ijkl", nn, d))
    return tangent_to_voigt(c4 / volume)


def velocity_gradient_for(backend: Backend, f_inc: np.ndarray, nsteps: int) -> np.ndarray:
    """L such that nsteps cell updates h <- (I + dt L) h multiply the cell by f_inc exactly."""
    g = np.real(expm(logm(np.asarray(f_inc, float)) / nsteps))
    return (g - np.eye(3)) / backend.dt


def apply_deformation(backend: Backend, f_inc: np.ndarray, nsteps: int = 10) -> np.ndarray:
    """Deform the cell by f_inc over nsteps (particles follow the mean field plus their fluctuation).
    Returns the small strain actually applied, sym(h_new h_old^-1) - I, as a 3x3 tensor."""
    if nsteps < 1:
        raise InvalidInput(f"apply_deformation: nsteps must be >= 1, got {nsteps}")
    h_old = backend.cell()
    backend.set_vel_grad(velocity_gradient_for(backend, f_inc, nsteps))
    try:
        backend.step(nsteps)
    finally:
        backend.set_vel_grad(np.zeros((3, 3)))
    # contact forces are evaluated at the start of a step: one step at rest makes them those of the
    # deformed configuration (otherwise the stress lags one strain increment behind the cell)
    backend.step(1)
    f = backend.cell() @ np.linalg.inv(h_old)
    return 0.5 * (f + f.T) - np.eye(3)


def apply_strain_increment(backend: Backend, deps_voigt: np.ndarray, nsteps: int = 10) -> np.ndarray:
    """Small strain increment (Voigt, engineering shear) from the current cell; returns it as applied."""
    eps = voigt_to_strain(np.asarray(deps_voigt, float).reshape(6))
    return apply_deformation(backend, np.eye(3) + eps, nsteps)


def apply_macro_strain(backend: Backend, eps_voigt: np.ndarray, nsteps: int = 10) -> np.ndarray:
    """Bring the cell to (I + eps) h0, h0 the scene's initial cell: the total macro strain of an RVE."""
    h0 = np.asarray(backend.scene.cell, float)
    eps = voigt_to_strain(np.asarray(eps_voigt, float).reshape(6))
    f_inc = (np.eye(3) + eps) @ h0 @ np.linalg.inv(backend.cell())
    return apply_deformation(backend, f_inc, nsteps)


def relax(backend: Backend, tol: float = 1e-3, max_steps: int = 100_000, chunk: int = 50) -> dict:
    """Step until the unbalanced force ratio is below ``tol``. Returns {converged, steps, unbalanced}."""
    steps = 0
    unb = backend.unbalanced_force()
    while unb > tol and steps < max_steps:
        backend.step(chunk)
        steps += chunk
        unb = backend.unbalanced_force()
    return {"converged": bool(unb <= tol), "steps": steps, "unbalanced": float(unb)}


def relax_or_raise(backend: Backend, tol: float, max_steps: int) -> dict:
    info = relax(backend, tol, max_steps)
    if not info["converged"]:
        raise InstabilityError(f"RVE relaxation: unbalanced force {info['unbalanced']:.3g} still above the "
                               f"tolerance {tol:.3g} after {info['steps']} steps")
    return info


def numerical_tangent(backend: Backend, delta: float = TANGENT_DELTA, nsteps: int = 10, tol: float = 1e-3,
                      max_steps: int = 20_000, relax_each: bool = True, scheme: str = "forward") -> np.ndarray:
    """6x6 tangent by perturbing each Voigt strain component by ``delta`` from the current (relaxed)
    state, relaxing to ``tol`` and differencing the eq. 15 stress: ``forward`` (sigma(+delta) - sigma) /
    delta, six relaxations) or ``central`` (sigma(+delta) - sigma(-delta)) / 2 delta, twelve); the state is
    restored afterwards."""
    if scheme not in ("forward", "central"):
        raise InvalidInput(f"numerical_tangent: scheme {scheme!r} is not 'forward' or 'central'")
    snap = backend.snapshot()
    sigma0 = backend.stress()
    d = np.zeros((6, 6))

    def perturbed(j: int, sign: float) -> tuple[np.ndarray, float]:
        backend.restore(snap)
        e = np.zeros(6)
        e[j] = sign * delta
        applied = apply_strain_increment(backend, e, nsteps)
        if relax_each:
            relax(backend, tol, max_steps)
        # the strain the cell actually took (engineering shear for j >= 3)
        got = applied[(0, 1, 2, 1, 2, 0)[j], (0, 1, 2, 2, 0, 1)[j]] * (1.0 if j < 3 else 2.0)
        return backend.stress(), got

    try:
        for j in range(6):
            s_plus, e_plus = perturbed(j, 1.0)
            s_minus, e_minus = perturbed(j, -1.0) if scheme == "central" else (sigma0, 0.0)
            d[:, j] = (s_plus - s_minus) / (e_plus - e_minus)
    finally:
        backend.restore(snap)
    return d


def porosity(backend: Backend) -> float:
    r = backend.radii()
    return float(1.0 - (4.0 / 3.0 * np.pi * r ** 3).sum() / abs(np.linalg.det(backend.cell())))


def compress_isotropic(backend: Backend, pressure: float | None = None, porosity: float | None = None,
                       tol: float = 1e-3, max_steps: int = 200_000, max_rate_per_step: float = 2e-5) -> dict:
    """Isotropic servo on the cell's velocity gradient to a target mean pressure [Pa] (or porosity),
    then relaxation to unbalanced force < tol with the target held (pressure within 1 %)."""
    if (pressure is None) == (porosity is None):
        raise InvalidInput("compress_isotropic: give exactly one of pressure, porosity")
    dt = backend.dt
    steps, chunk = 0, 20
    por_fn = globals()["porosity"]
    while steps < max_steps:
        if pressure is not None:
            p = -float(np.mean(backend.stress()[:3]))
            err = (pressure - p) / pressure       # > 0: compress more
            done = abs(err) < 0.01
            rate = max_rate_per_step * float(np.clip(err, -1.0, 1.0))
        else:
            err = por_fn(backend) - porosity
            done = abs(err) < 1e-4
            rate = max_rate_per_step * float(np.clip(20 * err, -1.0, 1.0))
        if done and backend.unbalanced_force() < tol:
            backend.set_vel_grad(np.zeros((3, 3)))
            return {"steps": steps, "unbalanced": backend.unbalanced_force(), "porosity": por_fn(backend),
                    "stress": backend.stress()}
        backend.set_vel_grad(-np.eye(3) * rate / dt)
        backend.step(chunk)
        steps += chunk
    backend.set_vel_grad(np.zeros((3, 3)))
    raise InstabilityError(f"compress_isotropic: target not reached in {max_steps} steps "
                           f"(unbalanced {backend.unbalanced_force():.3g}, stress {backend.stress()})")
