"""Cohesive (CohFrictMat) bonds of the builtin engine against the analysis and against YADE.

The bond law is YADE's CohFrictPhys (apps/dem_app/bond_kernels.py): Fn = kN un of either sign up to the
tensile strength normal_cohesion * r**2, shear elastic up to shear_cohesion * r**2 + Fn tan(phi), then a
plain frictional contact for good. The pulls are in apps/dem_app/bond_checks.py (shared with the YADE run).
"""
from __future__ import annotations


import numpy as np
import pytest

from apps.dem_app import bond_checks as bc
from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.scene import Engines, Material, Scene, Spheres
from apps.dem_app.yade_backend.env import yade_missing_reason
from mupif_lite.errors import InvalidInput

G = 9.81


def rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def coh_mat(cohesion: float, bond: bool = True, **kw) -> Material:
    return Material(type="CohFrictMat", young=1e7, poisson=0.3, normal_cohesion=cohesion, shear_cohesion=cohesion,
                    bond_at_start=bond, **kw)


# --- (1) tension ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("skin", [0.5, 0.001])
def test_tensile_bond_linear_up_to_strength_then_gone(skin):
    """skin 0.001 r: the bond opens 10x wider than the Verlet skin and outlives ~25 neighbour-list rebuilds."""
    r = bc.run_bond_pull(BuiltinBackend, "tension", verlet_skin=skin)
    at, fn = np.array(r["at"]), np.array(r["normal_force"])
    pre = slice(0, r["peak_at"] + 1)
    # Fn = -kN * (distance - 2 r) for every increment up to the peak (`at` counts from the initial overlap)
    opening = at - 2 * bc.R * bc.OVERLAP
    assert np.allclose(fn[pre], -r["analytic_slope"] * opening[pre], rtol=1e-9, atol=1e-9 * r["analytic_strength"])
    assert rel(r["slope"], r["analytic_slope"]) < 1e-9
    # the pull grows by `resolution` per increment: the peak is within one increment below the strength
    assert r["analytic_strength"] - r["resolution"] <= r["peak"] <= r["analytic_strength"]
    assert r["broken_at"] == r["peak_at"] + 1
    assert np.all(fn[r["broken_at"]:] == 0.0) and np.all(np.array(r["contacts"][r["broken_at"]:]) == 0)
    if skin < 0.01:
        assert r["rebuilds"] > 10


def test_broken_bond_never_reforms():
    """After the break: pushed back into contact it pushes (frictional contact), pulled again it carries no tension."""
    scene = bc.bonded_pair_scene()
    b = BuiltinBackend(scene)
    kn, strength = bc.YOUNG * bc.R, 1e5 * bc.R ** 2
    path = np.concatenate([np.linspace(0, 1.2, 120), np.linspace(1.2, -0.5, 170), np.linspace(-0.5, 1.2, 170)])
    fx, gap = [], []
    for u in path * strength / kn:
        gap.append(b.positions()[1, 0] - 2 * bc.R)       # the force of a step is that of its start position
        b.prescribe_displacements(np.array([1]), np.array([[u, 0, 0]]))
        b.step(1)
        fx.append(b.forces()[1, 0])
    fx, gap = np.array(fx), np.array(gap)
    assert b.bond_count() == 0
    after = np.arange(len(path)) >= 120
    # once broken: force = kN * overlap where they overlap, zero wherever they are apart (never tension)
    assert np.allclose(fx[after], kn * np.maximum(-gap[after], 0.0), rtol=1e-9, atol=1e-12)
    assert fx[after].max() > 0.4 * strength and fx[after].min() == 0.0


# --- (2) shear --------------------------------------------------------------------------------------------
def test_shear_bond_strength_then_friction():
    """Slave moved on a circle around the fixed sphere (constant overlap, Fn = kN * 2e-6 m = 0.2 N): the shear
    force grows linearly up to shear_cohesion r**2 + Fn tan(phi) (YADE with cohesionDisablesFriction=False),
    then the bond is gone and the contact slides at Fn tan(phi)."""
    r = bc.run_bond_pull(BuiltinBackend, "shear")
    fn0 = bc.YOUNG * bc.R * 2 * bc.R * bc.OVERLAP
    assert rel(r["peak_normal_force"], fn0) < 1e-6
    limit = r["analytic_strength"] + r["peak_normal_force"] * r["tan_phi"]
    assert limit - r["resolution"] <= r["peak"] <= limit
    # slope: kT scaled by YADE's (r1 + r2) / distance; the force rotates with the normal (first-order
    # ScGeom rotation over 0.02 rad), a 1e-6 effect
    assert rel(r["slope"], r["analytic_slope"]) < 1e-5
    fs, cnt = np.array(r["shear_force"]), np.array(r["contacts"])
    after = slice(r["peak_at"] + 1, None)
    assert np.allclose(fs[after], fn0 * r["tan_phi"], rtol=1e-6)      # Coulomb sliding, handed to the contact list
    assert np.all(cnt[after] == 1)


# --- (3) structures under gravity -------------------------------------------------------------------------
def hanging_chain(cohesion: float, n: int = 8, r: float = 0.01) -> BuiltinBackend:
    z = -np.arange(n) * 2 * r * (1 - 1e-4)
    scene = Scene(materials=[coh_mat(cohesion)],
                  spheres=Spheres(np.c_[np.zeros(n), np.zeros(n), z], np.full(n, r), blocked=["xyzXYZ"] + [""] * (n - 1)),
                  engines=Engines(gravity=(0, 0, -G), damping=0.5))
    b = BuiltinBackend(scene)
    assert b.bond_count() == n - 1
    b.step(4000)
    return b


def test_hanging_chain_holds_with_static_elongations():
    """Bond k from the top carries the weight below it, T_k = (n-1-k) m g, and stretches by T_k / kN: the
    settled chain (Cundall damping 0.5, 30 slowest periods) sits at those positions to round-off."""
    n, r = 8, 0.01
    b = hanging_chain(3e4, n, r)          # strength 3 N, top bond 0.75 N
    m, kn = float(b.mass[0]), 1e7 * r
    tension = np.arange(n - 1, 0, -1) * m * G
    z = -np.concatenate([[0.0], np.cumsum(2 * r + tension / kn)])
    assert b.bond_count() == n - 1
    assert np.abs(b.positions()[:, 2] - z).max() < 1e-6 * tension[0] / kn
    assert rel(b.energies()["contact"], 0.5 * np.sum(tension ** 2 / kn)) < 1e-9


def test_hanging_chain_breaks_above_strength():
    b = hanging_chain(3e3)                # strength 0.3 N < the 0.75 N the top bond has to carry
    assert b.bond_count() < 7
    assert b.positions()[-1, 2] < -0.2    # the lower part fell


def shear_bridge(cohesion: float, n: int = 9, r: float = 0.01) -> BuiltinBackend:
    """Spheres in a line between two fixed ones, rotations blocked (without a moment law free rotations
    make a straight chain a mechanism): a shear beam."""
    x = np.arange(n) * 2 * r * (1 - 1e-4)
    scene = Scene(materials=[coh_mat(cohesion)],
                  spheres=Spheres(np.c_[x, np.zeros(n), np.zeros(n)], np.full(n, r),
                                  blocked=["xyzXYZ"] + ["XYZ"] * (n - 2) + ["xyzXYZ"]),
                  engines=Engines(gravity=(0, 0, -G), damping=0.5))
    b = BuiltinBackend(scene)
    b.step(6000)
    return b


def test_shear_bridge_holds_its_shape():
    """7 free spheres: bond shear forces 3.5, 2.5, 1.5, 0.5 m g from the ends in, so the mid-span sags by
    8 m g / kT (2.8e-5 m); kT's (r1 + r2) / distance factor and the stretch make it 3e-4 off."""
    n, r = 9, 0.01
    b = shear_bridge(3e4, n, r)
    m, ks = float(b.mass[0]), 0.3e7 * r
    assert b.bond_count() == n - 1
    assert rel(-b.positions()[:, 2].min(), 8 * m * G / ks) < 2e-3
    assert rel(-(b.forces()[0, 2] + b.forces()[-1, 2]), (n - 2) * m * G) < 1e-9
    assert b.energies()["kinetic"] < 1e-20


def test_shear_bridge_breaks_above_shear_strength():
    b = shear_bridge(3e3)                 # shear strength 0.3 N < 3.5 m g = 0.37 N at the supports
    assert b.bond_count() < 8
    assert b.positions()[:, 2].min() < -0.2


# --- bonds only where asked; refusals; snapshot --------------------------------------------------------------
def test_unbonded_cohfrictmat_is_frictmat():
    """bond_at_start=False (or a FrictMat partner) leaves a plain frictional contact: same numbers as FrictMat."""
    def run(mats, ids):
        c = np.array([[0.0, 0, 0], [0.0199, 0.002, 0]])
        scene = Scene(materials=mats, spheres=Spheres(c, np.array([0.01, 0.01]), material=np.array(ids),
                                                      velocity=np.array([[0.0, 0, 0], [0.05, -0.01, 0]])),
                      engines=Engines(dt=1e-6))
        b = BuiltinBackend(scene)
        b.step(3000)
        return b
    ref = run([Material(young=1e7, poisson=0.3)], [0, 0])
    for mats, ids in [([coh_mat(1e5, bond=False)], [0, 0]), ([coh_mat(1e5), Material(young=1e7, poisson=0.3)], [0, 1])]:
        b = run(mats, ids)
        assert b.bond_count() == 0
        assert np.array_equal(b.positions(), ref.positions()) and np.array_equal(b.velocities(), ref.velocities())


def test_refusals_name_the_problem():
    cpm = Material(type="CpmMat", young=1e7)
    with pytest.raises(InvalidInput, match=r"materials\[0\]: Material.type 'CpmMat' .* use backend yade"):
        BuiltinBackend(Scene(materials=[cpm], spheres=Spheres(np.zeros((1, 3)), np.array([0.01]))))
    with pytest.raises(InvalidInput, match="periodic"):
        BuiltinBackend(Scene(materials=[coh_mat(1e5)], spheres=Spheres(np.array([[0.01, 0.01, 0.01]]), np.array([0.01])),
                             cell=np.eye(3) * 0.1))


def test_snapshot_restores_bonds():
    scene = bc.bonded_pair_scene()
    b = BuiltinBackend(scene)
    snap = b.snapshot()
    b.prescribe_displacements(np.array([1]), np.array([[2e-4, 0, 0]]))
    b.step(5)
    assert b.bond_count() == 0
    b.restore(snap)
    assert b.bond_count() == 1
    b.prescribe_displacements(np.array([1]), np.array([[5e-5, 0, 0]]))
    b.step(2)
    assert b.bond_count() == 1 and b.forces()[1, 0] < 0        # holds tension again


# --- (4) the same pulls on YADE ---------------------------------------------------------------------------
MISSING = yade_missing_reason()


@pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")
def test_bond_pulls_same_as_yade():
    """Same law, same geometry and integrator, two bodies: the backends agree to round-off (the brief asks
    for 1e-3; 1e-6 leaves room for summation order only)."""
    y = bc.run_in_yade()
    for mode in ("tension", "shear"):
        b = bc.run_bond_pull(BuiltinBackend, mode)
        assert rel(b["peak"], y[mode]["peak"]) < 1e-6, mode
        assert rel(b["slope"], y[mode]["slope"]) < 1e-6, mode
        assert b["peak_at"] == y[mode]["peak_at"], mode
        assert np.allclose(b["normal_force"], y[mode]["normal_force"], rtol=1e-6, atol=1e-9), mode
        assert np.allclose(b["shear_force"], y[mode]["shear_force"], rtol=1e-6, atol=1e-9), mode
