"""docker/compose.yaml run as plain processes, one network-namespace host per service (no container engine
here): the services' own command lines and environment, with only the secret paths pointed at files made
by the test, service names resolving through each host's /etc/hosts as on a compose network, and the
workflow shortened (``--steps 2 --no-output``). The run must finish with its FE² rows, its DEM apps
placed by Dask on the two worker hosts, every process authenticated at the router. Nothing waits for the
workers to register before the workflow starts (as under compose, where depends_on only orders the starts):
the workflow's MUPIF_LITE_CLUSTER_WORKERS makes it wait for both."""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import yaml
from netns import Hosts, netns_hosts  # noqa: F401 (netns_hosts is a fixture)

pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is not installed")
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
SERVICES = ("router", "scheduler", "worker1", "worker2", "workflow")
RUN_TIMEOUT_S = 400.0


def _argv(cmd: list[str]) -> list[str]:
    if cmd[0] == "mupif-lite":
        return [sys.executable, "-u", "-m", "mupif_lite.cli", *cmd[1:]]
    assert cmd[0] == "dask" and shutil.which("dask"), cmd
    return [shutil.which("dask"), *cmd[1:]]


def _substitute(value: str, paths: dict[str, str]) -> str:
    for old, new in paths.items():
        value = value.replace(old, new)
    return value


def test_the_compose_services_run_as_processes_on_namespace_hosts(netns_hosts, tmp_path):
    spec = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    hosts: Hosts = netns_hosts(list(SERVICES))
    hosts.write_etc_hosts()
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    (secrets / "users.txt").write_text("mupif:compose-test-secret\n")
    (secrets / "password.txt").write_text("compose-test-secret\n")
    paths = {f"/run/secrets/{name}": str(secrets / Path(s["file"]).name) for name, s in spec["secrets"].items()}
    paths["/runs/"] = str(tmp_path) + "/"

    procs = {}
    for name in SERVICES:
        svc = spec["services"][name]
        env = {k: _substitute(str(v), paths) for k, v in svc.get("environment", {}).items()}
        env.update(PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
                   MUPIF_LITE_NAMESPACE="", MUPIF_LITE_CONNECT="", MUPIF_LITE_CLUSTER="")
        argv = _argv([_substitute(a, paths) for a in svc["command"]])
        if name == "workflow":
            argv += ["--steps", "2", "--no-output"]
        procs[name] = hosts.popen(name, argv, env=env, log=tmp_path / f"{name}.log", cwd=tmp_path)
        if name == "router":
            hosts.wait_tcp("workflow", "router", 7447, alive=lambda: procs["router"].poll() is None)
        if name == "scheduler":
            hosts.wait_tcp("workflow", "scheduler", 8786, timeout=60, alive=lambda: procs["scheduler"].poll() is None)

    wf = procs["workflow"]
    try:
        wf.wait(RUN_TIMEOUT_S)
    except Exception:
        pytest.fail(f"the workflow did not end within {RUN_TIMEOUT_S:g} s:\n{(tmp_path / 'workflow.log').read_text()[-4000:]}")
    log = (tmp_path / "workflow.log").read_text(errors="replace")
    assert wf.returncode == 0, log[-4000:]
    assert "namespace mupif/uniaxial-strain-" in log and "on tcp/router:7447" in log
    result = json.loads((tmp_path / "uniaxial-strain.json").read_text())
    assert len(result["rows"]) == 2
    worker_hosts = {addr.split("://")[1].rsplit(":", 1)[0] for addr in result["metrics"]["worker_locations"].values()}
    # one DEM app per dem slot: 4 + 4 on the two workers (Dask's resource accounting caps each at 4)
    assert worker_hosts == {hosts.addr("worker1"), hosts.addr("worker2")}, result["metrics"]["worker_locations"]
    assert len(result["metrics"]["worker_locations"]) == 8
    for name in ("router", "scheduler", "worker1", "worker2"):
        assert procs[name].poll() is None, f"{name} exited:\n{(tmp_path / f'{name}.log').read_text()[-2000:]}"
