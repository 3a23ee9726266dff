"""RVE farm recovery, deterministic: a DEM worker that dies at its k-th farm call (initialize, prestress
solve, first snapshot, an evaluation, a commit...) and the FE² run that carries on on the other worker.
The answer is compared with the same run without a fault: bitwise, because the lost RVE is replayed from
its committed strain history by the same code (measured difference: 0 in every row)."""
from __future__ import annotations

from concurrent.futures import Future

import pytest

from mupif_lite.errors import AppDied
from mupif_lite.workflow import AppSet
from workflows.multiscale import FE2
from workflows.rve_farm import RveFarm
from workflows.scenes.uniaxial_strain import material_of_gauss_points, material_rves, oedometer_problem, rve_points

STEPS = 3


class DyingWorker:
    """A worker proxy whose app is gone from its ``die_at``-th call on (every call after fails too)."""

    def __init__(self, proxy, die_at: int):
        self.proxy, self.die_at, self.calls, self.name = proxy, die_at, 0, proxy.name

    def call_async(self, method: str, *args, **kwargs) -> Future:
        self.calls += 1
        if self.calls < self.die_at:
            return self.proxy.call_async(method, *args, **kwargs)
        future: Future = Future()
        future.set_exception(AppDied(f"{self.name}.{method}: the app is gone (killed by the test at call {self.calls})"))
        return future


def run(die_at: int | None, rves) -> tuple[list[dict], RveFarm]:
    with AppSet("inprocess") as apps:
        second = apps.get("dem", name="dem-b")
        farm = RveFarm([apps.get("dem", name="dem-a"), DyingWorker(second, die_at) if die_at else second],
                       tangent="analytical", relax_tol=1e-9)
        fe2 = FE2({"fem": apps.get("fem")}, farm, progress=False)
        fe2.initialize(steps=STEPS, problem=oedometer_problem(-1.5e-3, STEPS), points=rve_points(rves),
                       materials=material_of_gauss_points(), tangent="analytic")
        return fe2.run()["rows"], farm


@pytest.fixture(scope="module")
def rves():
    return material_rves(cell=0.008)          # the --quick RVEs: 77 spheres, soft and stiff (2 distinct runs)


@pytest.fixture(scope="module")
def reference(rves):
    rows, farm = run(None, rves)
    assert sorted(farm.placement().values()) == [1, 1]        # one RVE per worker
    return rows


# calls of the dying worker: 1 initialize, 2 prestress solve, 3 first snapshot, 4 the step-0 evaluation,
# 5 step 1's evaluation, 6 its commit (snapshot), 7 step 2's evaluation
@pytest.mark.parametrize("die_at", [1, 2, 3, 4, 5, 6, 7])
def test_a_worker_lost_at_any_farm_call_gives_the_same_answer(die_at, rves, reference):
    rows, farm = run(die_at, rves)
    assert len(farm.losses) == 1 and farm.losses[0]["worker"] == "dem-b" and farm.losses[0]["moved"] == 1, farm.losses
    assert "killed by the test" in farm.losses[0]["report"]
    assert farm.placement()["dem-a"] >= 2 and not farm.alive[1]
    for got, want in zip(rows, reference, strict=True):
        for material in ("soft", "stiff"):
            assert got[material] == want[material], (die_at, got["step"], material)


def test_the_last_worker_lost_ends_the_run_with_every_report(rves):
    with AppSet("inprocess") as apps:
        farm = RveFarm([DyingWorker(apps.get("dem", name="dem-a"), 4), DyingWorker(apps.get("dem", name="dem-b"), 4)],
                       tangent="analytical", relax_tol=1e-9)
        fe2 = FE2({"fem": apps.get("fem")}, farm, progress=False)
        with pytest.raises(AppDied, match=r"RVE farm: no worker left; losses:\n- dem-a: .*killed.*\n- dem-b: .*killed"):
            fe2.initialize(steps=STEPS, problem=oedometer_problem(-1.5e-3, STEPS), points=rve_points(rves),
                           materials=material_of_gauss_points(), tangent="analytic")
