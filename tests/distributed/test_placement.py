"""AppSet("dask") on a local cluster (router, dask scheduler, two mupif-lite dask-workers on loopback):
kinds only where offered, refusals that name the kind and the offer, pinning, slots, logs through Dask,
apps stopped when the AppSet closes or when the workflow (its Dask client) dies."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is not installed")

from dask_cluster import DaskCluster  # noqa: E402
from mupif_lite.errors import AppDied, AppNotFound, InvalidInput  # noqa: E402
from mupif_lite.transport import Node, TransportConfig, free_tcp_port  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cluster")
    c = DaskCluster(DaskCluster.local_spawn, "local", "127.0.0.1", tmp, ports=(free_tcp_port(), free_tcp_port()))
    try:
        c.start({"wa": ("echo", "127.0.0.1"), "wb": ("echo,dem", "127.0.0.1")}, dem_slots=1)
        yield c
    finally:
        c.close()


@pytest.fixture
def node(cluster):
    n = Node(TransportConfig(mode="client", connect=[cluster.router]))
    yield n
    n.close()


def _app_set(cluster, node):
    from mupif_lite.workflow import AppSet
    return AppSet("dask", scheduler=cluster.scheduler, node=node)


def test_kinds_go_where_offered_refused_elsewhere_pinned_and_logged(cluster, node):
    with _app_set(cluster, node) as apps:
        offers = apps.placement.offers()
        by_name = {w["name"]: a for a, w in apps.placement.workers().items()}
        assert offers[by_name["wa"]] == ("echo",) and offers[by_name["wb"]] == ("echo", "dem")
        with pytest.raises(AppNotFound, match=r"no Dask worker offers app kind 'fem'; the workers offer: .*echo,dem"):
            apps.get("fem")
        with pytest.raises(AppNotFound, match=r"does not offer app kind 'dem'; it offers: echo"):
            apps.get("dem", worker=by_name["wa"])
        echo = apps.get("echo", worker=by_name["wa"])
        assert echo.worker == by_name["wa"]
        echo.initialize(rows=2)
        assert echo.getField("displacement", 0.0).values.shape == (2, 3)
        assert "serving" in apps.log(echo.name, tail=5)
        # the worker refuses on its own too: a request sent straight to it, past the AppSet's check
        from mupif_lite.dask_worker import serve_app
        client = apps.placement.client
        for kind, args, env, msg in (("dem", [], {}, "does not offer app kind 'dem'; it offers: echo"),
                                     ("echo", ["--x", 3], {}, "serve_app.args: expected a list of str"),
                                     ("echo", [], {"LD_PRELOAD": "/x.so"}, "serve_app.env: only NUMBA_NUM_THREADS")):
            fut = client.submit(serve_app, kind, "refused-1", node.namespace, args, [cluster.router], env,
                                workers=[by_name["wa"]], pure=False)
            with pytest.raises(InvalidInput, match=msg):
                fut.result(timeout=30)
        echo_b = apps.get("echo", worker=by_name["wb"])
        assert echo_b.ping() > 0                         # wa's refusals left it and wb serving
        names = {echo.name, echo_b.name}
    assert not names & set(node.alive_apps(timeout=0.5))     # closing the AppSet stopped both


def test_slots_spread_apps_one_per_dem_slot(cluster, node):
    with _app_set(cluster, node) as apps:
        assert apps.capacity("dem") == 1 and apps.capacity("echo", "dem") == 2
        a = apps.get("echo", resources={"dem": 1})
        b = apps.get("echo", resources={"dem": 1})
        assert a.worker != b.worker                       # each took its worker's only dem slot
        with pytest.raises(AppDied, match=r"never started it on .*every \{'dem': 1\} slot may be taken"):
            apps.get("echo", resources={"dem": 1}, start_timeout=3.0)   # both slots are held by a and b


WORKFLOW_THAT_DIES = """
import os, signal, sys
from mupif_lite.workflow import AppSet
apps = AppSet("dask", scheduler=sys.argv[1])
echo = apps.get("echo", name=sys.argv[2])
print("started", flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_workflow_that_dies_takes_its_apps_with_it(cluster, node):
    name = f"orphan-{os.getpid()}"
    env = dict(os.environ, MUPIF_LITE_CONNECT=cluster.router)
    done = subprocess.run([sys.executable, "-c", WORKFLOW_THAT_DIES, cluster.scheduler, name], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "started" and done.returncode == -9, done.stderr[-2000:]
    t0 = time.monotonic()

    def process() -> list[str]:
        return subprocess.run(["pgrep", "-f", "--", f"name {name}"], capture_output=True, text=True).stdout.split()
    while (name in node.alive_apps(timeout=0.5) or process()) and time.monotonic() - t0 < 30:
        time.sleep(0.2)      # measured 0.5 s (the scheduler sees the client's connection close at once)
    assert name not in node.alive_apps(timeout=0.5), "the app outlived its workflow"
    assert not process(), f"app process left 30 s after its workflow died: {process()}"
    print(f"the orphan was gone {time.monotonic() - t0:.1f} s after its workflow died")


def test_a_frozen_app_is_reported_after_the_lease_with_where_and_its_log(cluster, node):
    """SIGSTOP: no FIN, no exit; only the 2 s Zenoh lease (dask-worker's default) can tell."""
    import signal
    with _app_set(cluster, node) as apps:
        echo = apps.get("echo")
        pid = int(subprocess.run(["pgrep", "-f", "--", f"name {echo.name}"], capture_output=True, text=True).stdout.split()[0])
        frozen_at = time.time()
        os.kill(pid, signal.SIGSTOP)
        try:
            report = echo.wait_lost(10.0)
            detected = min(echo.placed.signals.values()) - frozen_at
        finally:
            os.kill(pid, signal.SIGCONT)
        assert report is not None, "a frozen app was not reported"
        print(f"frozen app detected after {detected:.2f} s; report:\n{report}")
        assert 1.5 < detected <= 2.5, detected            # measured 2.0 s: the lease, not an exit
        assert echo.name in report and echo.worker in report and "liveliness" in report, report
        assert "Dask heartbeat: worker last seen" in report and "serving" in report, report   # 2nd signal, log tail


def test_worker_options_are_checked():
    from mupif_lite.dask_worker import parse_offer, parse_resources
    assert parse_offer("fem, dem") == ("fem", "dem") and parse_resources("dem=4,gpu=1") == {"dem": 4.0, "gpu": 1.0}
    with pytest.raises(InvalidInput, match="unknown app kind 'fe'"):
        parse_offer("fe,dem")
    with pytest.raises(InvalidInput, match=r"--resources: expected NAME=NUMBER items \(dem=4\), got 'dem'"):
        parse_resources("dem")
    with pytest.raises(InvalidInput, match="got 'dem=four'"):
        parse_resources("dem=four")


def test_a_frozen_dask_worker_is_the_second_signal(cluster, node):
    """The worker process stopped, its app still serving: the heartbeat signal alone reports the app
    (its supervisor can neither stop it nor read its log any more)."""
    import signal
    with _app_set(cluster, node) as apps:
        by_name = {w["name"]: a for a, w in apps.placement.workers().items()}
        echo = apps.get("echo", worker=by_name["wa"])
        time.sleep(1.5)                                   # the worker posts the app's log tail (every 1 s)
        frozen_at = time.time()
        os.kill(cluster.procs["wa"].pid, signal.SIGSTOP)
        try:
            report = echo.wait_lost(15.0)
            detected = echo.placed.signals.get("heartbeat", float("inf")) - frozen_at
        finally:
            os.kill(cluster.procs["wa"].pid, signal.SIGCONT)
        assert report is not None and "missed heartbeats" in report, report
        assert detected <= 2.5 + 1.0, detected            # last beat up to 0.5 s before + the 2.5 s limit + a poll
        assert "worker unreachable" in report and "serving" in report, report   # the tail: the scheduler's copy
        print(f"frozen worker reported after {detected:.2f} s:\n{report}")
