"""Explicit central differences: stable step, energy, refusal, damping, OOFEM's update formula."""
from __future__ import annotations

import numpy as np
import pytest

from apps.fem_app.app import FemApp
from apps.fem_app.meshes import box_mesh
from apps.fem_app.solvers import CentralDifference, stable_time_step
from mupif_lite import InstabilityError, InvalidInput, TimeStep


def bar(divisions=(10, 2, 2), **extra):
    pts, conn = box_mesh("hexahedron", (10.0, 1.0, 1.0), divisions)
    desc = {"mesh": {"points": pts, "cells": [("hexahedron", conn)]},
            "materials": {"m": {"young": 1e5, "poisson": 0.3, "density": 1.0}},
            "sets": {"clamp": {"box": [[-1, -1, -1], [0, 2, 2]]}, "tip": {"box": [[10, -1, -1], [11, 2, 2]]}},
            "bcs": [{"set": "clamp"}]}
    desc.update(extra)
    return desc


def static_tip_solution():
    app = FemApp()
    app.initialize(problem=bar(loads=[{"type": "surface", "set": "tip", "traction": [0, 0, 1.0]}]))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    return app.getField("displacement", 1.0).values


def total_energy(app):
    return app.getProperty("kinetic_energy", app.time).value + app.getProperty("strain_energy", app.time).value


def test_stable_step_is_the_exact_eigenvalue_bound():
    app = FemApp()
    app.initialize(problem=bar((10, 2, 2), analysis={"type": "explicit", "dt": 1.0}))  # 270 free DOFs: Lanczos
    m = app.model
    free = np.setdiff1d(np.arange(m.n_dofs), m.fixed_dofs)
    k = m.stiffness[free][:, free].toarray()
    minv_sqrt = 1 / np.sqrt(m.lumped_mass[free])
    lam = np.linalg.eigvalsh(minv_sqrt[:, None] * k * minv_sqrt[None, :])[-1]
    # the Lanczos estimate (eigsh, tol 1e-8, taken at its upper end) against dense eigenvalues:
    # never below lambda_max, and within 2e-8 of it
    dt, lam_est, method = stable_time_step(m.stiffness, m.lumped_mass, m.fixed_dofs)
    assert "Lanczos" in method
    assert lam <= lam_est <= lam * (1 + 2e-8) and dt <= 2 / np.sqrt(lam)
    assert np.isclose(app.getCriticalTimeStep(), dt, rtol=1e-12)
    assert np.isclose(app.getProperty("critical_time_step", 0.0).value, dt, rtol=1e-12)
    # OOFEM's 2/sqrt(max Kjj/Mjj) is not a bound: it is larger than the exact stable step here
    oofem = 2 / np.sqrt(np.max(np.diag(k) / m.lumped_mass[free]))
    assert oofem > dt


def test_undamped_bar_conserves_energy_and_refuses_an_unstable_step():
    u0 = static_tip_solution()  # release of a statically deflected cantilever: free vibration
    app = FemApp()
    app.initialize(problem=bar(analysis={"type": "explicit", "dt": 1.0}, initial={"displacement": u0}))
    dt_crit = app.getCriticalTimeStep()
    e0 = total_energy(app)
    # 1.05x the stable step is refused before anything moves, with the stable value in the message
    with pytest.raises(InstabilityError, match=f"stable time step {dt_crit:.6g}"):
        app.solveStep(TimeStep(1, 1.05 * dt_crit, 1.05 * dt_crit))
    assert np.array_equal(app.getField("displacement", 0.0).values, u0)
    dt = 0.9 * dt_crit
    worst, moved = 0.0, 0.0
    for n in range(1, 10_001):
        app.solveStep(TimeStep(n, n * dt, dt))
        if n % 50 == 0:
            worst = max(worst, abs(total_energy(app) / e0 - 1))
            moved = max(moved, app.getProperty("kinetic_energy", app.time).value / e0)
    # central differences conserve a modified energy exactly; the physical one oscillates by
    # O((omega dt)^2) per mode: the smooth release keeps it small; measured 2.07e-5 every 50 steps
    # (2.29e-5 checked at every step): 1e-4 is 4.8x above
    assert worst < 1e-4
    assert moved > 0.5  # the energy really went back and forth between strain and kinetic


def test_matches_oofem_three_level_formula_with_damping_and_gravity():
    desc = bar((4, 1, 1), analysis={"type": "explicit", "dt": 1.0, "damping": 3.0},
               loads=[{"type": "body", "acceleration": [0, 0, -10.0]}])
    app = FemApp()
    app.initialize(problem=desc)
    dt = 0.8 * app.getCriticalTimeStep()
    m = app.model
    k, mass, f = m.stiffness.toarray(), m.lumped_mass, m.load(0.0)
    free = np.setdiff1d(np.arange(m.n_dofs), m.fixed_dofs)
    c = 3.0
    u_prev, u = np.zeros(m.n_dofs), np.zeros(m.n_dofs)  # u_{-1} = u_0 - dt v_0 with v_0 = 0
    for n in range(1, 40):
        app.solveStep(TimeStep(n, n * dt, dt))
        nxt = np.zeros(m.n_dofs)
        nxt[free] = ((dt * dt * (f - k @ u) + 2 * mass * u - mass * (1 - c * dt / 2) * u_prev)
                     / (mass * (1 + c * dt / 2)))[free]
        u_prev, u = u, nxt
    # same recurrence written in increments: equal up to round-off accumulation
    assert np.abs(app.u - u).max() < 1e-10 * np.abs(u).max()


def test_damped_dead_weight_settles_on_the_static_solution():
    loads = [{"type": "body", "acceleration": [0, 0, -1.0]}]
    static = FemApp()
    static.initialize(problem=bar((10, 1, 1), loads=loads))
    static.solveStep(TimeStep(1, 1.0, 1.0))
    dyn = FemApp()
    dyn.initialize(problem=bar((10, 1, 1), loads=loads, analysis={"type": "explicit", "dt": 1.0, "damping": 2.0}))
    dt = 0.9 * dyn.getCriticalTimeStep()
    for n in range(1, 6001):
        dyn.solveStep(TimeStep(n, n * dt, dt))
    ref = static.getField("displacement", 1.0).values
    # the lowest mode (omega ~ 3.2) decays like exp(-c t / 2) = exp(-t); t = 6000 dt ~ 12: ~1e-5 left
    assert np.abs(dyn.getField("displacement", 0).values - ref).max() < 1e-3 * np.abs(ref).max()
    assert dyn.getProperty("kinetic_energy", 0).value < 1e-5 * static.getProperty("strain_energy", 0).value


def test_zero_density_is_refused_for_explicit_dynamics():
    desc = bar((2, 1, 1), analysis={"type": "explicit", "dt": 1e-3})
    desc["materials"]["m"]["density"] = 0.0
    app = FemApp()
    app.initialize(problem=desc)
    with pytest.raises(InvalidInput, match="zero mass"):
        app.solveStep(TimeStep(1, 1e-3, 1e-3))


def test_central_difference_velocity_is_the_centred_difference():
    k = np.array([[2.0, -1.0], [-1.0, 2.0]])
    import scipy.sparse as sp
    cd = CentralDifference(sp.csr_matrix(k), np.ones(2), np.array([], np.int64), 0.1, 0.0,
                           np.array([1.0, 0.0]), np.zeros(2))
    u = [cd.u.copy()]
    for _ in range(3):
        cd.step()
        u.append(cd.u.copy())
    cd2 = CentralDifference(sp.csr_matrix(k), np.ones(2), np.array([], np.int64), 0.1, 0.0, np.array([1.0, 0.0]), np.zeros(2))
    for _ in range(2):
        cd2.step()
    # v_2 = (u_3 - u_1) / (2 dt)
    assert np.allclose(cd2.velocity(), (u[3] - u[1]) / 0.2, rtol=1e-13, atol=1e-15)
