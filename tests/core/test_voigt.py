"""The one Voigt convention: order xx yy zz yz zx xy, engineering shear strain, sigma_v = D eps_v.

Tolerance 1e-12 relative: every check is a handful of products of O(1) numbers (O(E) for stresses).
"""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite import voigt


def _sym(rng, n=5):
    a = rng.normal(size=(n, 3, 3))
    return 0.5 * (a + np.swapaxes(a, 1, 2))


def test_order_and_engineering_shear():
    eps = np.array([[1.0, 6.0, 5.0], [6.0, 2.0, 4.0], [5.0, 4.0, 3.0]])
    np.testing.assert_array_equal(voigt.stress_to_voigt(eps), [1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(voigt.strain_to_voigt(eps), [1, 2, 3, 8, 10, 12])
    assert voigt.VOIGT_NAMES == ("xx", "yy", "zz", "yz", "zx", "xy")


def test_round_trips():
    rng = np.random.default_rng(0)
    t = _sym(rng)
    np.testing.assert_allclose(voigt.voigt_to_stress(voigt.stress_to_voigt(t)), t, rtol=1e-15)
    np.testing.assert_allclose(voigt.voigt_to_strain(voigt.strain_to_voigt(t)), t, rtol=1e-15)
    d = rng.normal(size=(6, 6))
    d = d + d.T
    np.testing.assert_allclose(voigt.tangent_to_voigt(voigt.voigt_to_tangent(d)), d, rtol=1e-15)


def _isotropic_c(lam, mu):
    i = np.eye(3)
    return (lam * np.einsum("ij,kl->ijkl", i, i)
            + mu * (np.einsum("ik,jl->ijkl", i, i) + np.einsum("il,jk->ijkl", i, i)))


def test_isotropic_stiffness_matches_the_tensor_and_conserves_energy():
    young, poisson = 2.1e11, 0.3
    lam = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    mu = young / (2 * (1 + poisson))
    d = voigt.isotropic_stiffness(young, poisson)
    c = _isotropic_c(lam, mu)
    np.testing.assert_allclose(voigt.tangent_to_voigt(c), d, rtol=1e-12)
    np.testing.assert_allclose(voigt.voigt_to_tangent(d), c, rtol=1e-12, atol=1e-12 * young)
    rng = np.random.default_rng(1)
    for eps in _sym(rng) * 1e-3:
        sigma = np.einsum("ijkl,kl->ij", c, eps)
        sigma_v = d @ voigt.strain_to_voigt(eps)
        np.testing.assert_allclose(sigma_v, voigt.stress_to_voigt(sigma), rtol=1e-12, atol=1e-12 * np.abs(sigma).max())
        energy_tensor = 0.5 * np.sum(sigma * eps)
        energy_voigt = 0.5 * sigma_v @ voigt.strain_to_voigt(eps)
        assert energy_voigt == pytest.approx(energy_tensor, rel=1e-12)


def test_simple_shear_uses_the_shear_modulus_on_gamma():
    d = voigt.isotropic_stiffness(10.0, 0.25)
    gamma = 1e-3
    sigma = d @ np.array([0, 0, 0, 0, 0, gamma])  # gamma_xy = 2 eps_xy
    np.testing.assert_allclose(sigma, [0, 0, 0, 0, 0, 10.0 / 2.5 * gamma], rtol=1e-12)


def test_tension_is_positive_and_mean_stress():
    d = voigt.isotropic_stiffness(1.0, 0.2)
    sigma = d @ np.array([1e-3, 1e-3, 1e-3, 0, 0, 0])
    assert voigt.mean_stress(sigma) > 0
    assert voigt.mean_stress(np.array([-3.0, -6.0, -9.0, 1, 2, 3])) == pytest.approx(-6.0)
