"""The Dask side of access control: with certificates, scheduler, mupif-lite dask-worker and the workflow's
AppSet("dask") talk mutual TLS (security.dask_security), and a client without a certificate is refused."""
from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is not installed")
pytest.importorskip("cryptography", reason="the test certificates need the cryptography package")

from certs import make_ca, make_cert  # noqa: E402
from mupif_lite.security import dask_security  # noqa: E402
from mupif_lite.transport import Node, TransportConfig, free_tcp_port  # noqa: E402

pytestmark = pytest.mark.slow


def test_placement_over_dask_tls_and_a_client_without_certificate_is_refused(tmp_path):
    from distributed import Client
    ca = make_ca(tmp_path)
    pem = make_cert(ca, tmp_path, "host", ips=["127.0.0.1"])
    router_port, sched_port = free_tcp_port(), free_tcp_port()
    router, scheduler = f"tcp/127.0.0.1:{router_port}", f"tls://127.0.0.1:{sched_port}"
    tls = ["--tls-ca", pem.ca, "--tls-cert", pem.cert, "--tls-key", pem.key]
    procs = [subprocess.Popen([sys.executable, "-m", "mupif_lite.cli", "router", "--listen", router],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
             subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(sched_port),
                               "--protocol", "tls", "--no-dashboard", "--tls-ca-file", pem.ca, "--tls-cert", pem.cert,
                               "--tls-key", pem.key], stdout=subprocess.DEVNULL, stderr=open(tmp_path / "sched.log", "w"))]
    node = None
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "mupif_lite.cli", "dask-worker", "--scheduler", scheduler,
                                       "--offer", "echo", "--connect", router, *tls],
                                      stdout=subprocess.DEVNULL, stderr=open(tmp_path / "worker.log", "w")))
        security = dask_security(pem.ca, pem.cert, pem.key)
        with Client(scheduler, security=security, timeout="30s") as c:
            c.wait_for_workers(1, timeout=60)
        with pytest.raises(OSError, match="reset|closed"):      # plain TCP: the TLS scheduler drops it
            Client(scheduler.replace("tls://", "tcp://"), timeout="5s")
        (tmp_path / "other").mkdir()
        foreign = make_cert(make_ca(tmp_path / "other"), tmp_path / "other", "intruder", ips=["127.0.0.1"])
        with pytest.raises(OSError):                              # a certificate of another CA: refused
            Client(scheduler, security=dask_security(foreign.ca, foreign.cert, foreign.key), timeout="5s")
        from mupif_lite.workflow import AppSet
        node = Node(TransportConfig(mode="client", connect=[router]))
        with AppSet("dask", scheduler=scheduler, node=node, security=security) as apps:
            echo = apps.get("echo")
            assert echo.worker.startswith("tls://")
            assert echo.ping() > 0
    finally:
        if node is not None:
            node.close()
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
