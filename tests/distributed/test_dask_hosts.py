"""The uniaxial-strain FE² scene with its apps placed by Dask on hosts that are network namespaces.

Host ``head``: the Zenoh router, ``dask scheduler`` and the workflow; hosts ``w1`` (offers fem,dem) and
``w2`` (offers dem), one ``dem`` slot each, so the farm's two DEM apps (and its two distinct RVEs, soft
and stiff) sit one per host. The answer is compared with the same scene on one host (two local DEM
processes, no Dask): bitwise, because both RVEs run the same compiled code from the same committed
states, and a replay after a loss is deterministic (measured difference: 0 in every row).
"""
from __future__ import annotations

import os
import signal
import time

import pytest
from dask_cluster import DaskCluster, pids_of, reference_run
from netns import _netns_pids, netns_hosts, netns_unavailable_reason  # noqa: F401 (netns_hosts is a fixture)

pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is not installed")
pytestmark = pytest.mark.slow

STEPS = 20
RUN_TIMEOUT_S = 240.0
DETECT_LIMIT_S = 2.5           # the bound: Zenoh lease 2 s (+ up to one 0.5 s keep-alive interval)


@pytest.fixture(scope="module")
def one_host(tmp_path_factory):
    return reference_run(tmp_path_factory.mktemp("ref"), STEPS)


@pytest.fixture
def cluster(netns_hosts, tmp_path):
    hosts = netns_hosts(["head", "w1", "w2"])

    def spawn(host, argv, log, **kw):
        return hosts.popen(host, argv, log=log, **kw)

    c = DaskCluster(spawn, "head", hosts.addr("head"), tmp_path,
                    run_on_head=lambda argv, timeout: hosts.run("head", argv, timeout=timeout))
    c.start({"w1": ("fem,dem", hosts.addr("w1")), "w2": ("dem", hosts.addr("w2"))})
    c.hosts = hosts
    yield c
    c.close()


def _rows_equal(run: dict, ref: dict) -> None:
    assert len(run["rows"]) == len(ref["rows"]) == STEPS
    for got, want in zip(run["rows"], ref["rows"]):
        for material in ("soft", "stiff"):
            assert got[material] == want[material], (got["step"], material, got[material], want[material])


def _locations(run: dict, hosts) -> dict[str, str]:
    """DEM app name -> the test host its Dask worker is on."""
    by_addr = {hosts.addr(h): h for h in ("head", "w1", "w2")}
    return {name: by_addr[addr.split("://")[1].rsplit(":", 1)[0]] for name, addr in run["metrics"]["worker_locations"].items()}


def test_rves_on_two_hosts_give_the_one_host_answer(cluster, one_host, tmp_path):
    run = cluster.start_scene(STEPS, str(tmp_path / "run")).finish(RUN_TIMEOUT_S)
    where = _locations(run, cluster.hosts)
    assert sorted(where.values()) == ["w1", "w2"], where
    assert all(n == 1 for n in run["metrics"]["placement"].values()), run["metrics"]["placement"]   # one RVE each
    assert run["metrics"]["rve_runs"] == 2 and not run["metrics"]["worker_losses"]
    _rows_equal(run, one_host)


def _dem_app_on(cluster, host: str) -> int:
    pids = pids_of(_netns_pids(cluster.hosts.netns(host)), "apps.dem_app")
    assert len(pids) == 1, pids
    return pids[0]


def test_killed_app_mid_run_its_rves_finish_on_the_other_host(cluster, one_host, tmp_path):
    scene = cluster.start_scene(STEPS, str(tmp_path / "run"))
    scene.wait_line("step   4", timeout=RUN_TIMEOUT_S)
    os.kill(_dem_app_on(cluster, "w2"), signal.SIGKILL)
    run = scene.finish(RUN_TIMEOUT_S)
    losses = run["metrics"]["worker_losses"]
    assert len(losses) == 1 and losses[0]["moved"] == 1, losses
    assert _locations(run, cluster.hosts)[losses[0]["worker"]] == "w2"
    assert "lost" in losses[0]["report"] and "exit code -9" in losses[0]["report"], losses[0]["report"]
    assert sorted(run["metrics"]["placement"].values()) == [0, 2]
    _rows_equal(run, one_host)


def test_cut_link_detected_reported_and_the_run_goes_on(cluster, one_host, tmp_path):
    scene = cluster.start_scene(STEPS, str(tmp_path / "run"))
    scene.wait_line("step   4", timeout=RUN_TIMEOUT_S)
    cut_at = time.time()
    cluster.hosts.cut_link("w2")
    run = scene.finish(RUN_TIMEOUT_S)
    losses = run["metrics"]["worker_losses"]
    assert len(losses) == 1, losses
    loss = losses[0]
    detected = loss["detected_at"] - cut_at
    assert 0 < detected <= DETECT_LIMIT_S, (detected, loss)      # measured 2.00 s (README, "Across hosts with Dask")
    report = loss["report"]
    assert cluster.hosts.addr("w2") in report and loss["worker"] in report, report   # which app, where
    assert "liveliness" in report and "log tail" in report and "serving" in report, report   # its log tail
    assert _locations(run, cluster.hosts)[loss["worker"]] == "w2"
    _rows_equal(run, one_host)
    print(f"cut link detected after {detected:.2f} s; report:\n{report}")
    # the host comes back: its worker hears that the app's task was released and stops the orphan
    cluster.hosts.restore_link("w2")
    t0 = time.monotonic()
    while pids_of(_netns_pids(cluster.hosts.netns("w2")), "apps.dem_app") and time.monotonic() - t0 < 60:
        time.sleep(0.5)
    assert not pids_of(_netns_pids(cluster.hosts.netns("w2")), "apps.dem_app"), "the cut-off app outlived its run"
    print(f"orphan stopped {time.monotonic() - t0:.1f} s after the link came back")
