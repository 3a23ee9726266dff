"""The soil-tire scene (seed §4.1) in its --quick form: the command through processes, the interface
balances, the interface work, the global equilibrium at peak load, the soft tire, YADE beside builtin.

Known answers: Newton's third law across the interface (the FEM loads carry the DEM facet forces and
moments), energy passed through the interface (work on the DEM side = minus the work on the FEM side),
the equilibrium of the whole soil at rest (hub reaction = forces on the blocked particles minus the
weight of the free ones), and YADE on the same packing.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from apps.dem_app.yade_backend.env import yade_missing_reason
from mupif_lite import TimeStep
from mupif_lite.workflow import AppSet
from workflows.base import CouplingDiverged
from workflows.scenes import soil_tire
from workflows.scenes import soil_tire_setup as setup


@pytest.fixture(scope="module")
def quick_cli(tmp_path_factory):
    """`mupif-lite run soil-tire --quick` as a user runs it: apps as processes (the default)."""
    out = tmp_path_factory.mktemp("soil_tire_quick")
    done = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "run", "soil-tire", "--quick", "--out", str(out),
                           "--json", str(out / "cli.json")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return out, json.loads((out / "cli.json").read_text())


def test_quick_run_writes_both_codes_and_balances_every_step(quick_cli):
    out, summary = quick_cli
    m = summary["metrics"]
    for key in ("wall_s", "fem_s", "dem_s", "overhead_fraction", "hub_force_peak", "force_balance_rel",
                "moment_balance_rel", "interface_energy_rel", "coupling_steps", "dem_steps", "particles"):
        assert key in m, key
    # max over every step, relative to the sum of facet force magnitudes: measured 1.4e-15 / 3.9e-16
    assert m["force_balance_rel"] < 1e-10 and m["moment_balance_rel"] < 1e-10
    assert all(r["force_balance_rel"] < 1e-10 for r in summary["rows"])
    assert m["hub_force_peak"] > 0 and m["coupling_steps"] == soil_tire.QUICK_STEPS
    # work of the interface forces over the loading, DEM side against FEM side: measured 3.1e-5
    assert m["interface_energy_rel"] < 1e-4
    # the FEM's hub reaction balances the interface loads (static FEM), where checked: measured 6.7e-11
    assert m["hub_reaction_vs_interface_rel"] < 1e-9
    assert (out / "fem.pvd").exists() and (out / "dem_0.pvd").exists() and (out / "summary.json").exists()
    import meshio
    fem_vtu = sorted(out.glob("fem*.vtu"))[-1]
    assert "stress" in meshio.read(fem_vtu).point_data
    assert "displacement" in meshio.read(sorted(out.glob("dem_0_*.vtu"))[-1]).point_data
    pytest.importorskip("matplotlib")
    assert (out / "figure.png").stat().st_size > 10_000


def test_inprocess_gives_the_numbers_of_the_processes(quick_cli):
    _, processes = quick_cli
    inprocess = soil_tire.run(quick=True, mode="inprocess")
    keys = ("force_x", "force_y", "force_z", "interface_residual", "unbalanced_force", "work_dem")
    assert [[r[k] for k in keys] for r in inprocess["rows"]] == [[r[k] for k in keys] for r in processes["rows"]]


def test_implicit_passes_the_interface_work_and_agrees_with_staggered(quick_cli):
    _, staggered = quick_cli
    implicit = soil_tire.run(quick=True, mode="inprocess", scheme="implicit")["metrics"]
    # over the loading: measured 5.6e-4 (rtol 1e-3)
    assert implicit["interface_energy_rel"] < 0.01
    # a stiff tire: both schemes work; peak hub force measured 2e-5 apart with the one-chunk DEM step (1 thread,
    # 40 267 N) and 1.4e-3 apart with the chunked 2-thread step (40 260 / 40 318 N): the soil's relaxation
    # amplifies the round-off of the other summation order to ~1e-3, which bounds how well two schemes can agree
    # (before the soil was relaxed each step, the staggered scheme's one-step lag gave 0.3 %)
    assert abs(implicit["hub_force_peak"] / staggered["metrics"]["hub_force_peak"] - 1) < 5e-3


@pytest.mark.slow
def test_soft_tire_staggered_stops_and_implicit_converges():
    soft = 1e7   # the FEM interface compliance ~10x the contact compliance
    with pytest.raises(CouplingDiverged, match="--scheme implicit"):
        soil_tire.run(quick=True, mode="inprocess", scheme="staggered", young=soft)
    # rtol 2e-3: on some CPUs' packings (fastmath code differs by CPU, the deposition is chaotic) Aitken at rtol 1e-3
    # stalls at coupling step 17 on a residual floor (6.5e-6 m against the limit 5.1e-6 m after 200 iterations:
    # contacts opening and closing make the DEM response non-smooth); at 2e-3 it converges there
    m = soil_tire.run(quick=True, mode="inprocess", scheme="implicit", young=soft, rtol=2e-3)["metrics"]
    assert m["iterations_mean"] > 1.5          # measured 4.6 mean, 12 max (Aitken, rtol 2e-3; 8.3 / 32 at 1e-3 elsewhere)
    assert m["interface_energy_rel"] < 0.01    # measured 2.8e-4 (7e-4 at 1e-3 elsewhere)


def test_global_equilibrium_after_settling_at_peak_load():
    with AppSet("inprocess") as apps:
        wf = soil_tire.build(apps, quick=True, progress=False)
        wf.probe_every = 1
        half = wf.steps // 2
        wf.run(half)
        dem = apps.local[1]
        peak = wf.fem_time_step(half)
        wf.fem_time_step = lambda n: TimeStep(n, peak.time, peak.dt, peak.targetTime)   # hold the hub
        wf.steps += 2
        wf.step()   # the staggered DEM follows the FEM one step later: the facets reach the peak now
        # settle the soil under the held tire with the DEM alone (its facets stay where they are), then one
        # more coupled step at the same load, so that the FEM reaction is that of the settled forces
        dt = float(dem.getProperty("time_step", 0.0).value)
        t_settle = wf.dem_time_step(half + 1).time + SETTLE_STEPS * dt
        dem.solveStep(TimeStep(half + 1, t_settle, SETTLE_STEPS * dt))
        wf.dem_time_step = lambda n: TimeStep(n, t_settle + (n - half - 1) * wf.sub.dt, wf.sub.dt)
        row = wf.step()
        contact = dem.getField("particle_force", 0.0).values
        radius = dem.getField("particle_radius", 0.0).values
    weight = setup.SOIL_MATERIAL["density"] * 4 / 3 * np.pi * radius ** 3
    free = ~wf.blocked
    on_blocked = contact[wf.blocked].sum(0) - (weight[free, None] * np.asarray(setup.GRAVITY)).sum(0)
    hub = np.array([row["hub_reaction_x"], row["hub_reaction_y"], row["hub_reaction_z"]])
    assert row["unbalanced_force"] < SETTLED
    # measured 1.4e-4 (unbalanced force 1.2e-4 after 10 000 DEM steps, rotations blocked)
    assert np.linalg.norm(on_blocked - hub) < 1e-3 * np.linalg.norm(hub)


SETTLE_STEPS = 10_000
SETTLED = 1.5e-3


@pytest.mark.slow
@pytest.mark.skipif(yade_missing_reason() is not None, reason=f"YADE not installed: {yade_missing_reason()}")
def test_yade_backend_peak_hub_force_within_5_percent(quick_cli):
    _, builtin = quick_cli
    from workflows.scenes.cli import run_scene
    yade = run_scene(backend="yade")
    # measured 0.44 % (40.45 vs 40.27 kN): same packing and contact laws, YADE's rigid facets per step
    assert abs(yade["hub_force_peak"] / builtin["metrics"]["hub_force_peak"] - 1) < 0.05
