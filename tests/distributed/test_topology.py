"""Topology across test hosts (network namespaces): routers joined to each other, one namespace per run.

Every router here authenticates (off loopback it must); the workflows and their apps get the password
file through MUPIF_LITE_USER / MUPIF_LITE_PASSWORD_FILE.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from netns import Hosts, netns_hosts  # noqa: F401 (netns_hosts is a fixture)

REPO = str(Path(__file__).resolve().parents[2])
CLI = [sys.executable, "-m", "mupif_lite.cli"]
PORT = 7447
PROBE_WORKFLOW = '''
"""Two of these run at once on one router, each with an app named "echo" holding its own tag."""
import sys, time
from pathlib import Path
import numpy as np
from mupif_lite import Field
from mupif_lite.transport import default_node
from mupif_lite.workflow import AppSet

sync, tag = Path(sys.argv[1]), sys.argv[2]


def wait_for(*names):
    deadline = time.monotonic() + 120
    while not all((sync / n).exists() for n in names):
        if time.monotonic() > deadline:
            raise SystemExit(f"run {tag}: gave up waiting for {names}")
        time.sleep(0.05)


with AppSet("process", run_dir=sync / f"run-{tag}") as apps:
    echo = apps.get("echo", name="echo")
    echo.setField(Field("displacement", np.full((4, 3), float(tag))))
    (sync / f"ready-{tag}").touch()
    wait_for("release")                       # both runs' apps are alive now; the test listed them
    seen = sorted({float(echo.getField("displacement", 0.0).values[0, 0]) for _ in range(50)})
    print("namespace", default_node().namespace)
    print("apps", *default_node().alive_apps())
    print("values", *seen, flush=True)
    (sync / f"done-{tag}").touch()
    wait_for("done-1", "done-2")              # neither app leaves before the other run made its calls
'''


def _auth(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "users.txt").write_text("wf:run-secret\nrouter-b:link-secret\n")
    (tmp_path / "wf.pw").write_text("run-secret\n")
    (tmp_path / "b.pw").write_text("link-secret\n")
    return {"PYTHONPATH": os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")]), "MUPIF_LITE_USER": "wf",
            "MUPIF_LITE_PASSWORD_FILE": str(tmp_path / "wf.pw"), "MUPIF_LITE_NAMESPACE": "", "MUPIF_LITE_CONNECT": ""}


def _router(hosts: Hosts, host: str, tmp_path: Path, env: dict[str, str], *extra: str):
    proc = hosts.popen(host, CLI + ["router", "--listen", f"tcp/{hosts.addr(host)}:{PORT}", "--users",
                                    str(tmp_path / "users.txt"), *extra], env=env, log=tmp_path / f"router-{host}.log")
    hosts.wait_tcp(host, hosts.addr(host), PORT, alive=lambda: proc.poll() is None)
    return proc


def _ps(hosts: Hosts, host: str, env: dict[str, str], *args: str, expect: str = "", tries: int = 60) -> str:
    out = ""
    for _ in range(tries):
        out = hosts.run(host, CLI + ["ps", *args], env=env, timeout=60).stdout
        if expect in out:
            break
    return out


def test_routers_joined_to_each_other_carry_liveliness_and_calls(netns_hosts, tmp_path):
    hosts = netns_hosts(["a", "b", "c"])
    env = _auth(tmp_path)
    _router(hosts, "a", tmp_path, env)
    # router B joins A as user router-b and admits its own clients with the same dictionary
    _router(hosts, "b", tmp_path, dict(env, MUPIF_LITE_USER="router-b", MUPIF_LITE_PASSWORD_FILE=str(tmp_path / "b.pw")),
            "--connect", f"tcp/{hosts.addr('a')}:{PORT}")
    hosts.popen("c", CLI + ["serve", "echo", "--name", "far-echo", "--namespace", "joined"],
                env=dict(env, MUPIF_LITE_CONNECT=f"tcp/{hosts.addr('b')}:{PORT}"), log=tmp_path / "app.log")
    via_a = f"tcp/{hosts.addr('a')}:{PORT}"
    # --connect as an option on the client host, and MUPIF_LITE_CONNECT from the environment: both reach A
    listed = _ps(hosts, "a", env, "--namespace", "joined", "--connect", via_a, expect="far-echo")
    assert listed.split() == ["far-echo"], (tmp_path / "app.log").read_text()
    assert _ps(hosts, "a", dict(env, MUPIF_LITE_CONNECT=via_a, MUPIF_LITE_NAMESPACE="joined")).split() == ["far-echo"]
    call = hosts.run("a", [sys.executable, "-c", "from mupif_lite.transport import connect; "
                           "print(connect('far-echo', wait=15).getCriticalTimeStep())"],
                     env=dict(env, MUPIF_LITE_CONNECT=via_a, MUPIF_LITE_NAMESPACE="joined"), timeout=60)
    assert call.stdout.strip() == "0.5", call.stderr


def test_two_concurrent_runs_on_one_router_each_see_only_their_own_apps(netns_hosts, tmp_path):
    hosts = netns_hosts(["router", "w1", "w2"])
    env = _auth(tmp_path)
    _router(hosts, "router", tmp_path, env)
    script = tmp_path / "probe.py"
    script.write_text(PROBE_WORKFLOW)
    run_env = dict(env, MUPIF_LITE_CONNECT=f"tcp/{hosts.addr('router')}:{PORT}")
    runs = {tag: hosts.popen(host, CLI + ["run", str(script), str(tmp_path), tag], env=run_env,
                             stdout=open(tmp_path / f"out-{tag}.txt", "w"), stderr=open(tmp_path / f"err-{tag}.txt", "w"))
            for tag, host in (("1", "w1"), ("2", "w2"))}
    deadline = time.monotonic() + 180
    while not ((tmp_path / "ready-1").exists() and (tmp_path / "ready-2").exists()):
        failed = {t: p.returncode for t, p in runs.items() if p.poll() is not None}
        assert not failed and time.monotonic() < deadline, (failed, [(tmp_path / f"err-{t}.txt").read_text() for t in runs])
        time.sleep(0.1)
    everything = _ps(hosts, "router", run_env, "--all").split()
    (tmp_path / "release").touch()
    for tag, proc in runs.items():
        assert proc.wait(120) == 0, (tmp_path / f"err-{tag}.txt").read_text()
    outputs = {tag: dict(line.split(" ", 1) for line in (tmp_path / f"out-{tag}.txt").read_text().splitlines())
               for tag in runs}
    namespaces = {outputs[t]["namespace"] for t in runs}
    assert len(namespaces) == 2 and all(ns.startswith("mupif/probe-") for ns in namespaces), namespaces
    for tag in runs:
        assert outputs[tag]["apps"] == "echo"              # its own app only, though both are named "echo"
        assert outputs[tag]["values"] == f"{float(tag)}"   # 50 calls, every one answered by its own app
        ns = outputs[tag]["namespace"]
        assert f"mupif-lite run {script}: namespace {ns} on" in (tmp_path / f"err-{tag}.txt").read_text()
    assert sorted(everything) == sorted(f"{ns}/echo" for ns in namespaces)   # ps --all: both runs, one app each
