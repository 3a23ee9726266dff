"""The FEM - DEM - FEM bar with an overlap zone at each interface (workflows/scenes/wave_zone.py), matched
impedances, a pulse c T = 10 d: the reflected energy at each interface against the known answer, the exact
reflection r(w) of the same discrete equations solved in the frequency domain (workflows/scenes/wave_zone_theory.py)
on the measured incident spectrum; the whole bar's energy; force balance of the transfer; the refusals."""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite.errors import InvalidInput
from workflows.scenes import wave_zone_theory as theory
from workflows.scenes.wave_zone import WaveZone, run_case

_RUNS: dict[tuple, dict] = {}


def _run(method: str, width: int, mode: str = "inprocess") -> dict:
    key = (method, width, mode)
    if key not in _RUNS:
        _RUNS[key] = run_case(method, width, mode=mode)
    return _RUNS[key]


def _energy_error(r: dict, side: str) -> float:
    return abs(r[f"energy_{side}"] / r[f"expected_energy_{side}"] - 1)


def test_theory_limits():
    """The frequency-domain reference against closed forms: a point mass m / 2 missing reflects tau omega =
    omega d / (4 c) = s / 2 at long waves (continuum point mass, M / (2 Z) = m / (4 Z)); an Arlequin zone whose
    tie is rigid is the uniform bar, r = 0; the penalty's reflection falls as 1 / kappa at long waves."""
    s = np.array([1e-3])
    assert abs(theory.mass_defect_reflection(s, -0.5)[0] / (s[0] / 2) - 1) < 1e-6
    for width in (1, 4, 16):
        assert theory.arlequin_reflection(np.array([0.05, 0.3]), width, 1e9).max() < 1e-6   # measured <= 4e-7
    r1, r10 = (theory.arlequin_reflection(np.array([0.05]), 4, p)[0] for p in (10.0, 100.0))
    assert 9.0 < r1 / r10 < 11.0                       # measured 9.97
    w = theory.zone_weights(4)                          # the two lumped masses add up to the bar's, ends included
    assert np.allclose(w["fem_mass"] + w["dem_mass"], 1.0, atol=1e-15)
    assert np.allclose(w["fem_element"] + w["bond"], 1.0, atol=1e-15)


@pytest.mark.parametrize("width", [0.5, 2.5])
def test_zone_not_a_whole_number_of_spacings_is_refused(width):
    with pytest.raises(InvalidInput, match="wave-zone: .*(thinner than one particle spacing|not a whole number)"):
        WaveZone(None, None, method="master-slave", width=width)


def test_arlequin_without_a_zone_and_a_pulse_too_long_are_refused():
    with pytest.raises(InvalidInput, match="Arlequin needs a bridging zone.*method 'master-slave'"):
        WaveZone(None, None, method="arlequin", width=0)
    with pytest.raises(InvalidInput, match="pulse .* must be in \\(0, 20"):
        WaveZone(None, None, method="arlequin", width=4, pulse=40)


@pytest.mark.slow
@pytest.mark.parametrize("width", [0, 8])
def test_master_slave_reflects_the_missing_half_cell_at_any_width(width):
    """Width 0 is the sharp interface of wave_bar.py: its known answer, the point mass m / 2 the slave drops, here
    in the discrete bar's exact form. The zone is FEM (slave-slave bonds weight 0), so the width cannot change it.
    Measured energy errors (FEM -> DEM, DEM -> FEM): W = 0: 1.3 %, 2.9 %; W = 8: 0.8 %, 3.1 %: tolerance 10 %
    (3.2x). R(W = 8) / R(W = 0): 0.998 / 1.0001 (energy 0.37 % / 0.2 %): tolerance 2 % of energy."""
    r = _run("master-slave", width)
    for side in ("fem_dem", "dem_fem"):
        assert _energy_error(r, side) < 0.10
    if width:
        r0 = _run("master-slave", 0)
        for side in ("fem_dem", "dem_fem"):
            assert abs(r[f"energy_{side}"] / r0[f"energy_{side}"] - 1) < 0.02


@pytest.mark.slow
def test_arlequin_spurious_reflection_against_the_exact_discrete_bar_and_falling_with_width():
    """Penalty 1 (kappa = kN in the zone's middle). Measured energy errors W = 4: 1.5 % / 1.3 %, W = 16: 1.7 % /
    0.8 %: tolerance 8 % (4.7x). The reflection falls with the width: expected R(4) / R(16) = 3.47 (measured 3.48)."""
    r4, r16 = _run("arlequin", 4), _run("arlequin", 16)
    for r in (r4, r16):
        for side in ("fem_dem", "dem_fem"):
            assert _energy_error(r, side) < 0.08
    assert r4["R_fem_dem"] / r16["R_fem_dem"] > 3.0


@pytest.mark.slow
def test_energy_is_conserved_and_the_transfer_balances():
    """After the pulse has entered (t > 1.2 T, the left end fixed from then on) the whole bar's energy (FEM kinetic +
    strain, DEM kinetic + bonds, + ties, - the slave-slave bonds the FEM also counts) stays constant up to central
    differences' oscillation at omega dt ~ 0.3: measured drift <= 3.7e-3 over the bench's rows (2.5e-3 / 1.9e-3 /
    2.9e-3 / 1.9e-3 here): tolerance 1.5e-2 (4x). Forces through P^T: total force balance 1e-15 (tolerance 1e-12)."""
    for key in (("master-slave", 0), ("master-slave", 8), ("arlequin", 4), ("arlequin", 16)):
        r = _run(*key)
        assert r["energy_drift_rel"] < 1.5e-2, key
        assert r["force_balance_rel_max"] < 1e-12, key


@pytest.mark.slow
def test_processes_and_in_process_give_identical_numbers():
    a, b = _run("arlequin", 4), _run("arlequin", 4, "process")
    for key in ("energy_fem_dem", "energy_dem_fem", "energy_drift_rel", "dt"):
        assert a[key] == b[key], key


def test_arlequin_lumped_masses_add_up_to_the_bar_in_the_apps():
    """The FEM app's lumped masses of the zone stations (its per-element weighted densities) plus the DEM's weighted
    sphere masses are the bar's station mass m at every zone station, the zone's ends included (to round-off,
    measured 1.8e-15 relative: tolerance 1e-13), and the FEM's follow the lumped rule of the theory module."""
    from mupif_lite.workflow import AppSet
    from workflows.scenes.wave_zone import SPACING, ZONE_SET
    width = 4
    with AppSet("inprocess") as apps:
        wf = WaveZone(apps.get("fem"), apps.get("dem"), method="arlequin", width=width, progress=False)
        wf.initialize()
        lumped = wf.apps["fem"].getField("lumped_mass", 0.0, ZONE_SET)
        x_nodes = wf.points[np.asarray(lumped.indices), 0] / SPACING
        fem_station = {}
        for x, m in zip(np.round(x_nodes, 9), np.asarray(lumped.values, float).reshape(len(x_nodes), -1)[:, 0]):
            fem_station[x] = fem_station.get(x, 0.0) + m
        zone1 = np.arange(wf.z0, wf.z1 + 1)
        fem = np.array([fem_station[float(x)] for x in zone1]) / wf.mass
        dem = np.array([wf.weights["mass"][np.argmin(np.abs(wf.xs - x))] for x in zone1])
        assert np.abs(fem + dem - 1).max() < 1e-13
        assert np.abs(fem - theory.zone_weights(width)["fem_mass"]).max() < 1e-13
