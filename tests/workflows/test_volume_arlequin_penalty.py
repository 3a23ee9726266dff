"""Arlequin tied by a penalty (workflows/arlequin_penalty.py) on the Arlequin patch block (workflows/scenes/
volume_patch.py): the zone particles free, each tied to the FEM interpolation by kappa = penalty x kN, the
bonds weighted by alpha_DEM inside the DEM's own equilibrium.

Known answer: the uniform strain. Unlike the strong tie, the penalty tie is not exact for it: where alpha varies,
the weighted contact forces on a zone particle do not cancel, and its tie must carry the difference, so it sits
F / kappa off the FEM field (the ghost displacement the sweep `mupif-lite bench scene arlequin-penalty` tabulates
against kappa). The tolerance below is the stated Arlequin-penalty tolerance at the default kappa; the strain is
1e-4 (at 1e-6 the tie's kappa x position rounding is above the relaxation tolerance: see the bench's docstring).
"""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite.errors import InvalidInput
from workflows.arlequin_penalty import DEFAULT_PENALTY, ArlequinPenaltyCoupling
from workflows.scenes.arlequin_penalty_bench import patch_row
from workflows.volume import Box


@pytest.fixture(scope="module")
def tension():
    return patch_row(DEFAULT_PENALTY, "tension", 1e-4)


def test_penalty_tension_patch(tension):
    """kappa = 100 kN, e = 1e-4: measured 1.5e-4 (FEM nodes), 5.8e-5 (free particles), 2.9e-4 (tied particles)
    relative to the largest displacement: the stated Arlequin-penalty tolerances 5e-4 / 2e-4 / 1e-3 (3.4x, 3.4x,
    3.5x above). The strong tie on the same block: 1.1e-8 / 6.1e-8 / 1.2e-8."""
    r = tension
    assert r["fem_error"] < 5e-4 and r["free_error"] < 2e-4 and r["tied_error"] < 1e-3
    assert r["force_balance_rel"] < 1e-10 and r["moment_balance_rel"] < 1e-10


def test_penalty_shear_patch():
    """kappa = 100 kN, g = 1e-4: measured 2.1e-4 (FEM nodes), 5.3e-5 (free), 2.6e-4 (tied): tolerances 7e-4 /
    2e-4 / 1e-3 (3.4x, 3.8x, 3.8x above)."""
    r = patch_row(DEFAULT_PENALTY, "shear", 1e-4)
    assert r["fem_error"] < 7e-4 and r["free_error"] < 2e-4 and r["tied_error"] < 1e-3
    assert r["force_balance_rel"] < 1e-10 and r["moment_balance_rel"] < 1e-10


def test_ghost_displacement_scales_as_one_over_kappa(tension):
    """The penalty's ghost displacement is F / kappa: kappa ten times smaller, error ten times larger (measured
    FEM-node error 1.41e-3 at 10 kN against 1.47e-4 at 100 kN: ratio 9.6)."""
    soft = patch_row(10.0, "tension", 1e-4)
    assert 8 < soft["fem_error"] / tension["fem_error"] < 11
    assert 8 < soft["tied_error"] / tension["tied_error"] < 11


def test_penalty_shrinks_the_dem_step(tension):
    """Untied, the critical step is a free core particle's rotation (4 bonds of kT r^2 against 0.4 m r^2:
    sqrt(m / (10 kN)), below its translation's sqrt(m / (6 kN))). A tied particle (spins blocked) has on each axis
    at most 6 kN of weighted bonds plus kappa, at least kappa; the app rescales its dt_safety step with the
    critical step, so dt / dt_untied lies in [sqrt(10 / (6 + p)), sqrt(10 / p)] for kappa = p kN (measured 0.309
    at p = 100)."""
    p = DEFAULT_PENALTY
    ratio = tension["dem_time_step"] / tension["dem_time_step_untied"]
    assert np.sqrt(10 / (6 + p)) * (1 - 1e-12) <= ratio <= np.sqrt(10 / p) * (1 + 1e-12)


def test_penalty_must_be_positive():
    with pytest.raises(InvalidInput, match="penalty: kappa / kN must be > 0"):
        ArlequinPenaltyCoupling(None, None, region=Box((0, 0, 0), (1, 1, 1)), zone=0.1, penalty=-1.0)
