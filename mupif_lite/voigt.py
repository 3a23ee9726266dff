"""The one Voigt and sign convention of mupif_lite (FEM app, both DEM backends, workflows).

- Order: ``[xx, yy, zz, yz, zx, xy]`` (OOFEM's order).
- Strain vectors use engineering shear: ``gamma_yz = 2 eps_yz``; stress vectors do not.
- So ``sigma_v = D @ eps_v`` and the energy density is ``0.5 * sigma_v @ eps_v``.
- Tension and extension are positive (a compressed packing has negative stress).
- Units are SI: Pa, m, N, s, kg.
"""
from __future__ import annotations

import numpy as np

VOIGT_PAIRS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (2, 2), (1, 2), (2, 0), (0, 1))
VOIGT_NAMES: tuple[str, ...] = ("xx", "yy", "zz", "yz", "zx", "xy")
_INDEX = np.array([[0, 5, 4], [5, 1, 3], [4, 3, 2]])  # tensor (i, j) -> Voigt index

_I = np.array([p[0] for p in VOIGT_PAIRS])
_J = np.array([p[1] for p in VOIGT_PAIRS])
_SHEAR_FACTOR = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])


def stress_to_voigt(t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) symmetric stress tensor(s) -> (..., 6)."""
    t = np.asarray(t, dtype=float)
    sym = 0.5 * (t + np.swapaxes(t, -1, -2))
    return sym[..., _I, _J]


def strain_to_voigt(t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) strain tensor(s) -> (..., 6) with engineering shear."""
    return stress_to_voigt(t) * _SHEAR_FACTOR


def voigt_to_stress(v: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) symmetric stress tensor(s)."""
    v = np.asarray(v, dtype=float)
    return v[..., _INDEX]


def voigt_to_strain(v: np.ndarray) -> np.ndarray:
    """(..., 6) engineering-shear strain -> (..., 3, 3) tensor strain."""
    return voigt_to_stress(np.asarray(v, dtype=float) / _SHEAR_FACTOR)


def tangent_to_voigt(c: np.ndarray) -> np.ndarray:
    """A 4th-order tensor C_ijkl (..., 3, 3, 3, 3) with minor symmetry -> 6x6 D with sigma_v = D eps_v."""
    c = np.asarray(c, dtype=float)
    return c[..., _I[:, None], _J[:, None], _I[None, :], _J[None, :]]


def voigt_to_tangent(d: np.ndarray) -> np.ndarray:
    """6x6 D (engineering-shear convention) -> C_ijkl."""
    d = np.asarray(d, dtype=float)
    return d[..., _INDEX[:, :, None, None], _INDEX[None, None, :, :]]


def isotropic_stiffness(young: float, poisson: float) -> np.ndarray:
    """6x6 isotropic linear-elastic D in this convention."""
    lam = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    mu = young / (2 * (1 + poisson))
    d = np.zeros((6, 6))
    d[:3, :3] = lam
    d[np.arange(3), np.arange(3)] += 2 * mu
    d[np.arange(3, 6), np.arange(3, 6)] = mu
    return d


def mean_stress(v: np.ndarray) -> np.ndarray:
    """Mean normal stress (..., 6) -> (...): positive in tension; pressure is its negative."""
    v = np.asarray(v, dtype=float)
    return v[..., :3].mean(axis=-1)
