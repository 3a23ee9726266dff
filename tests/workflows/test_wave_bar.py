"""The FEM - DEM - FEM bar under explicit dynamics (workflows/scenes/wave_bar.py): reflection coefficients at the
two master/slave interfaces against (Z2 - Z1) / (Z2 + Z1), the pulse 80 spacings long (c T = 80 d).

The error is known too: the interface drops the slave particle's half cell of mass (m / 2), a point mass that
reflects pi d / (4 c T) = 0.0098 of a sin^2 velocity pulse (bipolar: the pulse's derivative); the lattice's and the
mesh's dispersion add ~(omega d / c)^2 / 24 ~ 3e-4."""
from __future__ import annotations

import numpy as np
import pytest

from workflows.scenes.wave_bar import run_case

PULSE = 80.0
MASS_ESTIMATE = np.pi / (4 * PULSE)


@pytest.mark.slow
def test_matched_impedance_reflects_only_the_missing_slave_mass():
    """Z_D = Z_F: analytic reflection 0; measured |R| 0.00976 (FEM -> DEM) and 0.00994 (DEM -> FEM), the missing
    mass's 0.00982 within 0.6 % and 1.3 %: tolerance 10 % of it (7.7x above), i.e. |R| < 0.011."""
    r = run_case(1.0, PULSE)
    for key in ("reflection_fem_dem", "reflection_dem_fem"):
        assert abs(abs(r[key]) / MASS_ESTIMATE - 1) < 0.10
    assert abs(r["transmitted_peak_ratio"] - 1) < 2e-3          # measured 6.1e-4


@pytest.mark.slow
def test_mismatched_impedance_reflection_coefficients():
    """Chain density x 4 (Z_D = 2 Z_F): analytic +1/3 (FEM -> DEM), -1/3 (DEM -> FEM), transmitted velocity 2/3;
    measured errors 1.1e-3 / 3.3e-4 / 9.3e-4 (0.33448, -0.33366, 0.66640): tolerance 5e-3 (4.4x above)."""
    r = run_case(4.0, PULSE)
    assert r["reflection_fem_dem"] == pytest.approx(1 / 3, abs=5e-3)
    assert r["reflection_dem_fem"] == pytest.approx(-1 / 3, abs=5e-3)
    assert r["transmitted_peak_ratio"] == pytest.approx(2 / 3, abs=5e-3)
