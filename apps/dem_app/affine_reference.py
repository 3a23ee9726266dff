"""Closed-form answers for a frictionless random packing deformed affinely (every DOF blocked, so a cell
deformation F moves every centre x -> F x and nothing relaxes): the stress after F and its exact derivative,
eq. 17 plus the prestress terms eq. 17 leaves out. Plain numpy, no engine code: the stress after F from the
geometry (centres, radii, cell) by brute force, the prestress terms from the initial contact list: the
reference of tests/dem/test_builtin_periodic.py and of :mod:`apps.dem_app.tangent_delta_bench`.

>>> b = affine_packing(60, seed=1)
>>> bool(np.abs(stress_after_affine(b, np.eye(3)) - b.stress()).max() < 1e-9 * np.abs(b.stress()).max())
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


def _all_pairs(x: np.ndarray, cell: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every pair i < j with its minimum-image branch d (i to j) and length (cells wider than 2 diameters)."""
    i, j = np.triu_indices(len(x), 1)
    ds = np.linalg.solve(cell, (x[j] - x[i]).T).T
    d = (ds - np.round(ds)) @ np.asarray(cell).T
    return i, j, d, np.linalg.norm(d, axis=1)


def pair_forces_from_geometry(x: np.ndarray, r: np.ndarray, cell: np.ndarray, young: float):
    """All touching pairs by brute force (minimum image), force on j from i = kN (ri + rj - d) along d with
    kN = 2 E ri E rj / (E ri + E rj): no contact list, no stored force. Returns (i, j, d, f)."""
    i, j, d, dist = _all_pairs(x, cell)
    touch = dist < r[i] + r[j]
    i, j, d, dist = i[touch], j[touch], d[touch], dist[touch]
    kn = 2 * young * r[i] * young * r[j] / (young * r[i] + young * r[j])
    return i, j, d, (kn * (r[i] + r[j] - dist) / dist)[:, None] * d


def nearest_contact_change(backend: BuiltinBackend) -> float:
    """The smallest strain |n.eps.n| (<= any |eps_ij|, engineering shear included) at which some pair starts or
    stops touching: below it the stress is a smooth function of an affine F, so a difference quotient with a
    smaller step is a derivative (a pair 3.2e-7 from touching in the 300-sphere packing spoils a 1e-6 step)."""
    r = backend.radii()
    i, j, _, dist = _all_pairs(backend.positions(), backend.cell())
    return float(np.abs((dist - (r[i] + r[j])) / dist).min())


def stress_after_affine(backend: BuiltinBackend, f: np.ndarray, young: float = YOUNG) -> np.ndarray:
    """Love-Weber stress once every centre x became F x and the cell F h: normal force kN (r1 + r2 - |d|)
    along d of every pair that touches then, over det(F) V. From the geometry alone, so a pair that comes
    into contact under F counts (a gap of 4.3e-8 m, 2.2e-6 of its branch, closes at a shear of 1e-5 in the
    300-sphere packing)."""
    f = np.asarray(f, float)
    cell = f @ backend.cell()
    _, _, d, force = pair_forces_from_geometry(backend.positions() @ f.T, backend.radii(), cell, young)
    return stress_to_voigt(-np.einsum("ci,cj->ij", force, d) / abs(np.linalg.det(cell)))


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
