"""Periodic RVEs of the builtin engine: simple cubic lattice (E = kN/d), a random isotropic packing
(eq. 15 vs boundary stress, numerical tangent vs eq. 17), energy conservation in a dense packing."""
from __future__ import annotations

import math

import numpy as np
import pytest

from apps.dem_app import periodic as P
from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.packing import periodic_packing, simple_cubic
from apps.dem_app.scene import Engines, Material, Scene

R, E = 0.01, 1e8


def test_simple_cubic_lattice_young_modulus_is_kn_over_d():
    """Normal springs only (ks/kn = 0), spheres touching: a uniaxial strain of -1e-6 reached exactly by
    the cell gives sigma_xx / eps_xx = kN / d with kN = E r, d = 2 r; exact up to rounding.
    eq. 17 gives the same C11 for this lattice (times 1 + eps_xx: l^2 / V shrinks with the cell) and no
    lateral stress appears."""
    sp, cell = simple_cubic(4, R)
    scene = Scene(materials=[Material(young=E, poisson=0.0)], spheres=sp, cell=cell, engines=Engines(damping=0.0))
    b = BuiltinBackend(scene)
    eps = P.apply_strain_increment(b, np.array([-1e-6, 0, 0, 0, 0, 0]), nsteps=10)
    sigma = b.stress()
    kn_over_d = E * R / (2 * R)
    assert abs(sigma[0] / eps[0, 0] / kn_over_d - 1) < 1e-10       # measured 2.3e-11 (4.4x)
    assert np.abs(sigma[1:]).max() < 5e-10 * abs(sigma[0])          # measured 8.7e-11 (5.7x): touching y/z pairs
    d17 = P.analytical_stiffness(b.contacts(), np.linalg.det(b.cell()))
    assert d17[0, 0] == pytest.approx(kn_over_d * (1 + eps[0, 0]), rel=5e-15)   # measured 5.6e-16 (9x)


@pytest.fixture(scope="module")
def rve():
    """400 spheres (r 8-12 mm, E 1e8, ks/kn 0.3, 30 deg) compressed isotropically to 100 kPa and
    relaxed to unbalanced force < 1e-3 (the YADE anchor's RVE recipe, smaller)."""
    mat = Material(young=E, poisson=0.3, friction_angle=math.radians(30))
    return periodic_packing(400, R, 0.2, mat, pressure=1e5, tol=1e-3, seed=2)


def test_random_rve_love_weber_equals_boundary_stress(rve):
    """In equilibrium eq. 15 equals the stress carried across the periodic boundary. Their difference
    is -(1/V) sum_p F_p (x) x_p, bounded by the unbalanced force: |diff| <= N unb <|f_c|> max|x| / V."""
    c = rve.contacts()
    vol = np.linalg.det(rve.cell())
    lw = P.love_weber_stress(c, vol)
    bd = P.boundary_stress(c, rve.cell())
    assert -np.mean(lw[:3]) == pytest.approx(1e5, rel=0.011)
    fmean = np.hypot(np.linalg.norm(c["force"], axis=1), 0).mean()
    bound = len(rve.radii()) * rve.unbalanced_force() * fmean * np.abs(rve.positions()).max() / vol
    assert np.abs(lw - bd).max() <= bound
    assert np.abs(lw - bd).max() < 0.01 * abs(lw[:3]).mean()


def test_random_rve_measured_tangent_below_eq17(rve):
    """The relaxed tangent (strain perturbation 1e-5, relaxation to 1e-3) does not exceed the Voigt
    bound of eq. 17: on the diagonal and for the energy eps.D.eps of random strain directions."""
    d_num = P.numerical_tangent(rve, delta=1e-5, nsteps=10, tol=1e-3)
    d17 = P.analytical_stiffness(rve.contacts(), np.linalg.det(rve.cell()))
    assert (np.diag(d_num) > 0).all()
    assert (np.diag(d_num) <= np.diag(d17)).all()
    rng = np.random.default_rng(0)
    for e in rng.normal(size=(20, 6)):
        assert e @ d_num @ e <= e @ d17 @ e
    # the state is restored afterwards
    assert -np.mean(rve.stress()[:3]) == pytest.approx(1e5, rel=0.011)


def test_energy_conserved_without_damping_in_dense_packing(rve):
    """Damping off, small random velocities (2 mm/s: the packing vibrates, it does not collapse),
    dt = 0.5 x critical, 10^4 steps: kinetic (at the step) + elastic contact energy + friction
    dissipation stays within 1e-3 of its start."""
    snap = rve.snapshot()
    dt0 = rve.dt
    try:
        rve.set_damping(0.0)
        rve.track_energy(True)
        rve.vel += np.random.default_rng(3).normal(size=rve.vel.shape) * 0.002
        rve.set_dt(0.5 * rve.critical_time_step())
        rve.step(1)
        e = rve.energies()
        e0 = e["kinetic"] + e["contact"] + e["dissipated"]
        drift = []
        for _ in range(100):
            rve.step(100)
            e = rve.energies()
            drift.append((e["kinetic"] + e["contact"] + e["dissipated"]) / e0 - 1)
        assert e["kinetic"] > 0 and e["contact"] > 0
        assert e["friction"] > 0                      # some contacts slide: their dissipation is counted
        assert np.abs(drift).max() <= 1e-3
    finally:
        rve.restore(snap)
        rve.track_energy(False)
        rve.set_damping(0.4)
        rve.set_dt(dt0)


def test_periodic_packing_at_target_porosity():
    mat = Material(young=E, poisson=0.3, friction_angle=math.radians(30))
    b = periodic_packing(300, R, 0.2, mat, porosity=0.42, tol=1e-3, seed=4)
    assert b.porosity() == pytest.approx(0.42, abs=1e-4)
    assert b.unbalanced_force() < 1e-3
    assert (b.stress()[:3] < 0).all()          # denser than loose: compressed


def test_gravity_deposition_gives_a_dense_packing_at_rest():
    from apps.dem_app.packing import gravity_deposition
    sp, side = gravity_deposition(300, tol=0.05)
    x, r = sp.center, sp.radius
    slack = 0.02 * r.min()                                    # elastic overlaps of a soft (E = 1e7) pile
    assert (x[:, 2] - r > -slack).all()                       # on or above the floor
    assert ((x[:, :2] - r[:, None] > -slack) & (x[:, :2] + r[:, None] < side + slack)).all()
    # solid fraction up to the highest sphere top: a lower bound (the pile is only ~3 layers thick)
    solid = (4 / 3 * np.pi * r ** 3).sum() / (side * side * (x[:, 2] + r).max())
    assert 0.4 < solid < 0.66                                 # far denser than the 0.30 cloud
