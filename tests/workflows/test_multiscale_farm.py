"""The RVE farm as processes: the same numbers as in-process, a killed worker's RVEs finish on the other
(the loss reported with its log), and the YADE backend on the same packing (modulus, rollback)."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from apps.dem_app.yade_backend.env import yade_missing_reason
from mupif_lite.workflow import AppSet
from workflows.multiscale import FE2
from workflows.rve_farm import RveFarm, start_workers
from workflows.scenes.uniaxial_strain import material_of_gauss_points, material_rves, oedometer_problem, rve_points

RELAX_TOL = 1e-9


@pytest.fixture(scope="module")
def rves(tmp_path_factory):
    return material_rves(cell=0.008, cache_dir=tmp_path_factory.mktemp("rve_cache"))


def _run(mode: str, workers: int, rves, tmp_path, steps: int = 2, dedup: bool = False, on_row=None, hold=None,
         layout: str = "layered"):
    with AppSet(mode, run_dir=tmp_path / mode) as apps:
        farm = RveFarm(start_workers(apps, workers), tangent="analytical", dedup=dedup, relax_tol=RELAX_TOL)
        fe2 = FE2({"fem": apps.get("fem")}, farm, progress=False)
        fe2.initialize(steps=steps, problem=oedometer_problem(-3e-3, steps, 1e-6, layout), points=rve_points(rves),
                       materials=material_of_gauss_points(), tangent="analytic")
        if hold is not None:
            hold.update(apps=apps, farm=farm)
        return fe2.run(on_row=on_row), farm.placement()


@pytest.mark.slow
def test_processes_and_in_process_give_identical_numbers(rves, tmp_path):
    """Layered oedometer (2 steps), 16 RVEs (dedup off) on 2 worker processes + a FEM process against 1 in-process
    worker: every row (strains, stresses, Newton iterations, residuals) identical (measured: bit for bit);
    the 16 RVEs are placed 8 + 8 (equal cost)."""
    procs, placed = _run("process", 2, rves, tmp_path)
    local, _ = _run("inprocess", 1, rves, tmp_path)
    assert sorted(placed.values()) == [8, 8]
    for a, b in zip(procs["rows"], local["rows"]):
        assert a == b
    assert procs["metrics"]["workers"] == 2 and procs["metrics"]["rve_runs"] == 16


def test_killed_worker_process_its_rves_finish_on_the_other_with_the_same_rows(rves, tmp_path):
    """SIGKILL to worker 2 of 2 after the first load step: the farm reports the loss (the worker and the path
    of its log), moves the worker's RVEs to worker 1, replays them from their committed history, and ends with
    every row identical to an uninterrupted one-worker run (measured: bit for bit)."""
    hold: dict = {}

    def kill_after_first_step(row):
        if row["step"] == 1:
            victim = hold["farm"].workers[1]
            os.kill(hold["apps"].launcher.process(victim).proc.pid, signal.SIGKILL)

    killed, _ = _run("process", 2, rves, tmp_path, steps=3, on_row=kill_after_first_step, hold=hold, layout="seed")
    reference, _ = _run("inprocess", 1, rves, tmp_path, steps=3, layout="seed")
    losses = hold["farm"].losses
    name = hold["farm"].worker_name(1)
    assert [x["worker"] for x in losses] == [name]
    assert str(tmp_path / "process" / f"{name}.log") in losses[0]["report"]
    assert killed["rows"] == reference["rows"]


YADE_MISSING = yade_missing_reason()


@pytest.mark.skipif(YADE_MISSING is not None, reason=f"YADE not installed: {YADE_MISSING}")
def test_yade_and_builtin_same_packing_modulus_within_2_percent_and_rollback(rves, tmp_path):
    """The soft RVE (77 spheres) on both backends through the farm: uniaxial strain -1e-3 from the
    relaxed state, sigma_zz / eps_zz within 0.5 % (the issue asks 2 %; measured 0.08 %, the prestress
    at zero strain agrees to 1e-8); on YADE an overshoot (gamma_zx 2e-2) then
    the target after a rollback equals the straight path to 1e-10 (measured 0)."""
    from apps.dem_app.yade_backend.env import ensure_yade_python
    from workflows.rve_farm import RvePoint
    point = RvePoint(rves["soft"].key, rves["soft"].scene)
    eps = np.array([[0, 0, -1e-3, 0, 0, 0]])
    moduli = {}
    with AppSet("process", run_dir=tmp_path) as apps:
        for backend in ("builtin", "yade"):
            opts = {"python": ensure_yade_python()} if backend == "yade" else {}
            worker = apps.get("dem", name=f"rve-{backend}-{os.getpid()}", args=["--backend", backend], **opts)
            farm = RveFarm([worker], tangent="none", relax_tol=1e-6, strain_steps=20)
            farm.add_points([point])
            s, _ = farm.evaluate(eps)
            moduli[backend] = s[0, 2] / eps[0, 2]
            if backend == "yade":
                shear, over = np.array([0, 0, 0, 0, 4e-3, 0]), np.array([0, 0, 0, 0, 2e-2, 0])
                straight, _ = farm.evaluate(shear.reshape(1, 6))
                farm.evaluate(over.reshape(1, 6))
                back, _ = farm.evaluate(shear.reshape(1, 6))
                assert np.abs(back - straight).max() <= 1e-10 * abs(straight[0, 4])
    assert moduli["yade"] == pytest.approx(moduli["builtin"], rel=5e-3)
