"""Closed-form answers for a frictionless random packing deformed affinely (every DOF blocked, so a cell
deformation F moves every centre x -> F x and nothing relaxes): the stress after F and its exact derivative,
eq. 17 plus the prestress terms eq. 17 leaves out. Plain numpy on the contact list of the initial state, no
engine code: the reference of tests/dem/test_builtin_periodic.py and of :mod:`apps.dem_app.tangent_delta_bench`.

>>> b = affine_packing(60, seed=1)
>>> c, vol = b.contacts(), abs(np.linalg.det(b.cell()))
>>> bool(np.abs(stress_after_affine(c, vol, np.eye(3)) - b.stress()).max() < 1e-9 * np.abs(b.stress()).max())
True
"""
from __future__ import annotations

import numpy as np

from mupif_lite.voigt import stress_to_voigt, tangent_to_voigt, voigt_to_stress

from . import periodic as P
from .engine import BuiltinBackend
from .packing import periodic_packing
from .scene import Engines, Material, Scene, Spheres

RADIUS, YOUNG = 0.01, 1e8


def affine_packing(n: int = 300, seed: int = 2, pressure: float = 1e5, tol: float = 1e-4) -> BuiltinBackend:
    """n spheres, ks = 0 and no friction (linear normal springs only), compressed to ``pressure`` and relaxed
    to unbalanced force < tol, then copied into a scene whose spheres have every DOF blocked."""
    mat = Material(young=YOUNG, poisson=0.0, friction_angle=0.0)
    pk = periodic_packing(n, RADIUS, 0.2, mat, pressure=pressure, tol=tol, seed=seed)
    b = BuiltinBackend(Scene(materials=[mat], spheres=Spheres(pk.positions(), pk.radii(), blocked=["xyzXYZ"] * n),
                             cell=pk.cell(), engines=Engines(damping=0.0, dt=pk.dt)))
    b.step(1)                      # contacts and forces of this (unmoving) geometry
    return b


def stress_after_affine(contacts: dict, volume: float, f: np.ndarray) -> np.ndarray:
    """Love-Weber stress once every branch l became F l: normal force kN (r1 + r2 - |F l|) along F l, over
    det(F) V (r1 + r2 = |l| + fn / kN from the initial state)."""
    l = contacts["branch"]
    length = np.linalg.norm(l, axis=1)
    fn = np.einsum("ci,ci->c", contacts["force"], contacts["normal"])
    a = l @ np.asarray(f).T
    la = np.linalg.norm(a, axis=1)
    fn_new = np.maximum(contacts["kn"] * (length + fn / contacts["kn"] - la), 0.0)
    return stress_to_voigt(-np.einsum("c,ci,cj->ij", fn_new / la, a, a) / (volume * np.linalg.det(f)))


def prestress_tangent(contacts: dict, volume: float, sigma0: np.ndarray) -> np.ndarray:
    """What eq. 17 leaves out: the linearised change of the Love-Weber stress due to the forces already
    there, -(1/V) sum fn |l| [(eps n) n + n (eps n) - (n.eps.n) n n] - tr(eps) sigma0, as 6x6."""
    l = contacts["branch"]
    length = np.linalg.norm(l, axis=1)
    n = l / length[:, None]
    w = np.einsum("ci,ci->c", contacts["force"], contacts["normal"]) * length / volume
    d = np.eye(3)
    c4 = -(np.einsum("c,ik,cl,cj->ijkl", w, d, n, n) + np.einsum("c,ci,jk,cl->ijkl", w, n, d, n)
           - np.einsum("c,ci,cj,ck,cl->ijkl", w, n, n, n, n)) - np.einsum("ij,kl->ijkl", voigt_to_stress(sigma0), d)
    c4 = 0.25 * (c4 + c4.transpose(0, 1, 3, 2) + c4.transpose(1, 0, 2, 3) + c4.transpose(1, 0, 3, 2))
    return tangent_to_voigt(c4)


def exact_tangent(backend: BuiltinBackend) -> np.ndarray:
    """d sigma / d eps at the current state of an affine packing: eq. 17 plus :func:`prestress_tangent`."""
    c, vol = backend.contacts(), abs(np.linalg.det(backend.cell()))
    return P.analytical_stiffness(c, vol) + prestress_tangent(c, vol, backend.stress())
