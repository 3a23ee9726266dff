"""Builtin DEM engine against closed-form answers: collision, sliding / sticking on an incline, a sphere
resting on a wall and on facets, slaves and blocked DOFs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.scene import Engines, Facets, Material, Scene, Spheres, Wall

R, E, RHO = 0.01, 1e7, 2600.0
MASS = RHO * 4 / 3 * math.pi * R ** 3


def test_head_on_collision_restitution_and_duration():
    """Linear spring, no damping: e = 1 and T = pi sqrt(m*/kN), kN = E r (equal spheres), m* = m/2.
    dt = T/2000 and the contact start / end are interpolated linearly in the gap: the duration error is
    O((dt/T)^2) (measured -1.03e-7), the restitution is 1 up to round-off of the symplectic integrator
    (measured 1 - 2.2e-10)."""
    v0 = 0.1
    gap0 = 1e-4
    sp = Spheres([[0, 0, 0], [2 * R + gap0, 0, 0]], [R, R], velocity=[[v0, 0, 0], [-v0, 0, 0]])
    kn = E * R
    t_analytic = math.pi * math.sqrt(0.5 * MASS / kn)
    scene = Scene(materials=[Material(young=E, poisson=0.3, density=RHO)], spheres=sp,
                  engines=Engines(dt=t_analytic / 2000))
    b = BuiltinBackend(scene)
    times, gaps = [], []
    v_before = None
    for _ in range(8000):
        x = b.positions()
        gaps.append(x[1, 0] - x[0, 0] - 2 * R)
        times.append(b.time)
        if v_before is None and gaps[-1] < 0:
            v_before = np.diff(b.velocities()[:, 0])[0]
        b.step(1)
        if v_before is not None and gaps[-1] > 2e-5:
            break
    gaps, times = np.array(gaps), np.array(times)
    inside = np.nonzero(gaps < 0)[0]
    a, z = inside[0], inside[-1]
    t_in = times[a - 1] + (times[a] - times[a - 1]) * gaps[a - 1] / (gaps[a - 1] - gaps[a])
    t_out = times[z] + (times[z + 1] - times[z]) * gaps[z] / (gaps[z] - gaps[z + 1])
    v_after = np.diff(b.velocities()[:, 0])[0]
    assert abs((t_out - t_in) / t_analytic - 1) < 5e-7      # measured 1.03e-7 (5x)
    assert abs(-v_after / v_before - 1) < 1e-9              # measured 2.2e-10 (4.5x)
    assert v_before == pytest.approx(-2 * v0, rel=1e-12)


def _incline(theta_deg: float, phi_deg: float) -> BuiltinBackend:
    """A sphere on the floor z=0 with gravity tilted by theta (the same as a plane inclined by theta).
    Rotations are blocked: g(sin - mu cos) is the law of a sliding body; a free sphere would roll.
    It starts at its static overlap m g cos(theta) / kN so no normal oscillation disturbs friction."""
    th = math.radians(theta_deg)
    g = 9.81
    kn = E * R
    pen = MASS * g * math.cos(th) / kn
    sp = Spheres([[0, 0, R - pen]], [R], blocked=["XYZ"])
    scene = Scene(materials=[Material(young=E, poisson=0.3, density=RHO, friction_angle=math.radians(phi_deg))],
                  spheres=sp, walls=[Wall(axis=2, position=0.0)],
                  engines=Engines(gravity=(g * math.sin(th), 0, -g * math.cos(th)), dt=None, dt_safety=0.2))
    return BuiltinBackend(scene)


def test_incline_above_friction_angle_slides_at_g_sin_minus_mu_cos():
    theta, phi = 40.0, 30.0
    b = _incline(theta, phi)
    b.step(2000)
    t1, v1 = b.time, b.velocities()[0, 0]
    b.step(20000)
    t2, v2 = b.time, b.velocities()[0, 0]
    a = (v2 - v1) / (t2 - t1)
    th, mu = math.radians(theta), math.tan(math.radians(phi))
    expected = 9.81 * (math.sin(th) - mu * math.cos(th))
    assert abs(a / expected - 1) < 0.01
    assert abs(b.velocities()[0, 2]) < 1e-6      # stays on the plane


def test_incline_below_friction_angle_sticks():
    """The suddenly loaded shear spring overshoots (peak 2 m g sin) and may slip a little at first;
    afterwards the sphere only oscillates on its shear spring: over 20000 more steps its position
    stays within the static deflection band 2 m g sin(theta) / kT and it does not accelerate."""
    b = _incline(25.0, 30.0)
    b.step(5000)
    kt = 0.3 * E * R
    band = 2 * MASS * 9.81 * math.sin(math.radians(25)) / kt
    xs = []
    for _ in range(200):
        b.step(100)
        xs.append(b.positions()[0, 0])
    assert max(xs) - min(xs) <= band
    assert abs(b.velocities()[0, 0]) < 1e-3


def _settle(scene: Scene, steps: int = 20000) -> BuiltinBackend:
    b = BuiltinBackend(scene)
    b.step(steps)
    return b


def test_sphere_resting_on_wall_and_on_facets():
    """Static overlap m g / kN with kN = E r on a wall and 4/3 E r on a facet (YADE's refR1 = 2 r);
    the facet force equals the weight, its node forces sum to it and its moment about the centroid is
    (contact point - centroid) x F."""
    g = 9.81
    mat = Material(young=E, poisson=0.3, density=RHO)
    eng = Engines(gravity=(0, 0, -g), damping=0.4, dt_safety=0.3)
    wall = _settle(Scene(materials=[mat], spheres=Spheres([[0, 0, R]], [R]), walls=[Wall(2, 0.0)], engines=eng))
    assert R - wall.positions()[0, 2] == pytest.approx(MASS * g / (E * R), rel=1e-6)
    nodes = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]])
    facets = Facets(nodes, [[0, 1, 2], [0, 2, 3]])
    x0, y0 = 0.02, -0.01                          # inside triangle 0
    fb = _settle(Scene(materials=[mat], spheres=Spheres([[x0, y0, R]], [R]), facets=facets, engines=eng))
    assert R - fb.positions()[0, 2] == pytest.approx(MASS * g / (4 / 3 * E * R), rel=1e-6)
    ff = fb.facet_forces()
    assert ff[0] == pytest.approx([0, 0, -MASS * g], abs=1e-9 * MASS * g)
    assert np.allclose(ff[1], 0)
    nf = fb.facet_node_forces()
    assert nf.sum(0) == pytest.approx(ff[0], abs=1e-12)
    pen = R - fb.positions()[0, 2]
    cp = np.array([x0, y0, fb.positions()[0, 2] - (R - pen / 2)])
    centroid = nodes[[0, 1, 2]].mean(0)
    assert fb.facet_moments()[0] == pytest.approx(np.cross(cp - centroid, ff[0]), abs=1e-12)


def test_moving_facet_pushes_sphere_and_slaves_follow():
    """A facet floor rising at v lifts a resting sphere at v; a slave sphere reaches its prescribed
    displacement exactly; blocked translations keep their velocity."""
    g = 9.81
    mat = Material(young=E, poisson=0.3, density=RHO)
    nodes = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.0, 0.05, 0]])
    sp = Spheres([[0, 0, R], [0.2, 0, 0], [0.4, 0, 0]], [R, R, R], velocity=[[0, 0, 0], [0, 0, 0], [0.5, 0, 0]],
                 blocked=["", "", "xyz"])
    b = BuiltinBackend(Scene(materials=[mat], spheres=sp, facets=Facets(nodes, [[0, 1, 2]]),
                             engines=Engines(gravity=(0, 0, -g), damping=0.4, dt_safety=0.3)))
    b.step(5000)
    v = 0.05
    b.set_facet_nodes(velocities=np.tile([0, 0, v], (3, 1)))
    b.prescribe_displacements(np.array([1]), np.array([[0.0, 0.0, 0.01]]))
    b.step(20000)
    z1, t1 = b.positions()[0, 2], b.time
    b.step(20000)
    # it may ride the facet with a small bounce (Cundall damping is not objective): mean speed = v
    assert (b.positions()[0, 2] - z1) / (b.time - t1) == pytest.approx(v, rel=1e-3)
    assert abs(b.positions()[0, 2] - b.nodes[0, 2] - R) < 0.05 * R   # rides on the facet
    assert b.positions()[1] == pytest.approx([0.2, 0, 0.01], abs=1e-15)
    assert b.velocities()[1] == pytest.approx([0, 0, 0])
    assert b.velocities()[2] == pytest.approx([0.5, 0, 0])   # blocked xyz: no gravity, velocity kept


def test_facet_node_positions_are_reached_at_the_end_of_the_next_step():
    nodes = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.0, 0.05, 0]])
    b = BuiltinBackend(Scene(materials=[Material(young=E, density=RHO)], spheres=Spheres([[0, 0, R]], [R]),
                             facets=Facets(nodes, [[0, 1, 2]]), engines=Engines(dt_safety=0.3)))
    target = nodes + [0, 0, 0.001]
    b.set_facet_nodes(positions=target)
    b.step(100)
    assert b.nodes == pytest.approx(target, abs=1e-15)
    assert np.allclose(b.node_vel, 0)                # the persistent node velocity is unchanged
    # the facet came up under the sphere by 1 mm: the sphere was pushed up (no gravity here)
    assert b.velocities()[0, 2] > 0
