"""Periodic RVEs of the builtin engine: simple cubic lattice (E = kN/d), a random isotropic packing
(eq. 15 vs boundary stress, numerical tangent vs eq. 17), energy conservation in a dense packing.

The independent checks use a frictionless random packing copied with every DOF blocked, so a cell
deformation F moves every centre affinely (x -> F x, exactly: positions and cell take the same update) and
nothing relaxes: the stress after F is then a closed-form function of the initial geometry, and the
forces are a function of the current geometry (kN (r1 + r2 - d), no history), computed here without the
engine's contact list."""
from __future__ import annotations

import math

import numpy as np
import pytest

from apps.dem_app import periodic as P
from apps.dem_app.affine_reference import (affine_packing, nearest_contact_change, pair_forces_from_geometry,
                                           prestress_tangent, stress_after_affine)
from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.packing import periodic_packing, simple_cubic
from apps.dem_app.scene import Engines, Material, Scene, Spheres
from mupif_lite.voigt import voigt_to_strain, voigt_to_stress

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


def _energy_drift(rve, dt_fraction: float, steps: int) -> tuple[float, dict]:
    """Damping off, small random velocities (2 mm/s: the packing vibrates, it does not collapse), the given
    fraction of the critical step: the largest |E / E0 - 1| of kinetic (at the step) + elastic contact
    energy + friction dissipation, checked every 100 steps; the state is restored afterwards."""
    snap = rve.snapshot()
    dt0 = rve.dt
    try:
        rve.set_damping(0.0)
        rve.track_energy(True)
        rve.vel += np.random.default_rng(3).normal(size=rve.vel.shape) * 0.002
        rve.set_dt(dt_fraction * rve.critical_time_step())
        rve.step(1)
        e = rve.energies()
        e0 = e["kinetic"] + e["contact"] + e["dissipated"]
        worst = 0.0
        for _ in range(steps // 100):
            rve.step(100)
            e = rve.energies()
            worst = max(worst, abs((e["kinetic"] + e["contact"] + e["dissipated"]) / e0 - 1))
        return worst, e
    finally:
        rve.restore(snap)
        rve.track_energy(False)
        rve.set_damping(0.4)
        rve.set_dt(dt0)


@pytest.fixture(scope="module")
def dense_rve():
    """The rve recipe compressed frictionless (porosity 0.352, coordination 6.4: jammed without friction),
    then copied into a 30 deg frictional scene. The frictional compression of ``rve`` stops at porosity 0.434,
    coordination 4.3, the frictional isostatic limit: with damping off and 2 mm/s noise it may unjam as a
    whole (AMD EPYC here: contact energy 2.19 J -> 1e-5 J within 1000 steps, a 1.4e-2 drift), or only slip
    locally (the earlier CI machine: a 2 % avalanche, 3.9e-4), as the last bits of its history fall."""
    pk = periodic_packing(400, R, 0.2, Material(young=E, poisson=0.3, friction_angle=0.0), pressure=1e5, tol=1e-3,
                          seed=2)
    mat = Material(young=E, poisson=0.3, friction_angle=math.radians(30))
    b = BuiltinBackend(Scene(materials=[mat], spheres=Spheres(pk.positions(), pk.radii()), cell=pk.cell(),
                             engines=Engines(damping=0.4, dt=pk.dt)))
    b.step(1)
    return b


def test_energy_conserved_without_damping_in_dense_packing(dense_rve):
    """10^4 steps at 0.5 x critical, and the same simulated time at 0.25 x critical (2 x 10^4 steps): kinetic +
    elastic + friction dissipation stay constant while the packing vibrates and some contacts slide."""
    worst, e = _energy_drift(dense_rve, 0.5, 10_000)
    assert e["kinetic"] > 0 and e["contact"] > 0
    assert e["friction"] > 0                      # some contacts slide: their dissipation is counted
    assert worst <= 5e-6                          # measured 1.2e-6 (4.2x; 7.3e-7 with NUMBA_CPU_NAME=generic)
    worst_quarter_dt, _ = _energy_drift(dense_rve, 0.25, 20_000)
    assert worst_quarter_dt <= 3e-6              # measured 7.3e-7 (4.1x; 4.8e-7 generic)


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


# --- independent checks on an affinely deformed frictionless random packing -----------------------------------
@pytest.fixture(scope="module")
def affine_rve():
    """300 spheres, ks = 0 and no friction (linear normal springs only), compressed to 100 kPa and relaxed
    to unbalanced force < 1e-4, then copied into a scene whose spheres have every DOF blocked."""
    return affine_packing(300, seed=2)


def test_affine_tangent_is_the_exact_stress_increment_and_eq17_plus_prestress(affine_rve):
    """Relaxation off and affine motion: the numerical tangent (one-sided, delta 1e-5) is the closed-form
    stress increment of the geometry under F, pairs that start touching included (measured 7.5e-12 of max |D17|;
    one pair closes at a shear of 1e-5). Its derivative (central difference with a step below the strain at
    which any pair starts or stops touching, at most 1e-6) is eq. 17 plus the prestress terms to round-off.
    eq. 17 alone misses by those terms, 3.1e-3 of max |D17| at 100 kPa: it linearises about a stress-free
    packing (no bug: the difference is the prestress term above, proportional to the contact forces)."""
    b = affine_rve
    c = b.contacts()
    vol = abs(np.linalg.det(b.cell()))
    sigma0 = b.stress()
    d17 = P.analytical_stiffness(c, vol)
    scale = np.abs(d17).max()
    assert np.abs(stress_after_affine(b, np.eye(3)) - sigma0).max() < 1e-15 * scale   # same state
    delta = 1e-5
    d_num = P.numerical_tangent(b, delta=delta, nsteps=10, relax_each=False)
    d_exact = np.stack([(stress_after_affine(b, np.eye(3) + voigt_to_strain(np.eye(6)[j] * delta)) - sigma0)
                        / delta for j in range(6)], axis=1)
    assert np.abs(d_num - d_exact).max() < 5e-11 * scale          # measured 7.5e-12 (6.7x)
    h = min(1e-6, 0.5 * nearest_contact_change(b))                # no pair starts or stops touching within +-h
    d_central = 0.5 * (P.numerical_tangent(b, delta=h, nsteps=10, relax_each=False)
                       + P.numerical_tangent(b, delta=-h, nsteps=10, relax_each=False))
    d_geo = prestress_tangent(c, vol, sigma0)
    # round-off of the overlaps grows as 1/h: 5.5e-11 at h = 1e-6 on an earlier packing; here h = 1.6e-7 (a pair
    # 3.2e-7 from touching), measured 3.6e-10 against 1.9e-9 (5.1x)
    assert np.abs(d_central - d17 - d_geo).max() < 3e-10 * (1e-6 / h) * scale
    assert 2e-3 < np.abs(d_geo).max() / scale < 5e-3              # measured 3.15e-3: why eq. 17 alone is off
    assert np.array_equal(b.stress(), sigma0)                      # the state is restored afterwards


def test_stress_from_forces_crossing_cut_planes(affine_rve):
    """sigma . e_a on a plane x_a = c is the force the spheres beyond the plane exert, through the contacts
    whose branch crosses it, on those before it, per area. From the geometry alone, on 4 planes per axis,
    against the engine's eq. 15 stress: they differ by the net force on the slab between planes, bounded
    by sum |resultant| / A (5.6e-4 p here); measured 1.4e-5 p."""
    b = affine_rve
    cell = b.cell()
    assert np.count_nonzero(cell - np.diag(np.diag(cell))) == 0     # isotropic compression keeps it a box
    x = (np.linalg.solve(cell, b.positions().T).T % 1.0) @ cell.T
    i, j, d, f = pair_forces_from_geometry(x, b.radii(), cell, E)
    assert len(i) == len(b.contacts()["force"])                     # the same contacts found
    resultant = np.zeros_like(x)
    np.add.at(resultant, j, f)
    np.add.at(resultant, i, -f)
    sigma = voigt_to_stress(b.stress())
    pressure = -np.trace(sigma) / 3
    for axis in range(3):
        length = cell[axis, axis]
        area = abs(np.linalg.det(cell)) / length
        bound = np.linalg.norm(resultant, axis=1).sum() / area
        xa, xb = x[i, axis], x[i, axis] + d[:, axis]
        lo, hi = np.minimum(xa, xb), np.maximum(xa, xb)
        for c in np.linspace(0.05, 0.95, 4) * length:
            plane = c + np.floor((hi - c) / length) * length        # the image of the plane below hi
            crossing = (plane >= lo) & (plane < hi)
            before_is_i = np.sign(xb - xa)[crossing, None]          # +1: sphere i lies before the plane
            traction = -(before_is_i * f[crossing]).sum(axis=0) / area
            diff = np.abs(traction - sigma[axis]).max()
            assert diff <= bound
            assert diff < 5e-5 * pressure                            # measured 1.4e-5 p (3.5x)
