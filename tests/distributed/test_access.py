"""Access control through a router on its own test host (network namespaces): user/password, TLS, mutual TLS.

Hosts: ``router`` (mupif-lite router on 10.77.N.1), ``app`` (an echo app serving through it, with valid
credentials) and ``client`` (ps and calls with and without credentials). A client that cannot prove
who it is gets no session: it can neither list the apps nor call them.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from netns import Hosts, netns_hosts  # noqa: F401 (netns_hosts is a fixture)

REPO = str(Path(__file__).resolve().parents[2])
CLI = [sys.executable, "-m", "mupif_lite.cli"]
PORT = 7447
CALL = """
import sys
from mupif_lite.transport import connect
try:
    print("dt", connect(sys.argv[1], wait=15).getCriticalTimeStep())
except Exception as exc:
    print("refused", type(exc).__name__, exc)
    sys.exit(3)
"""


def _env(hosts: Hosts, scheme: str = "tcp", **extra: str) -> dict[str, str]:
    env = {"PYTHONPATH": os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")]),
           "MUPIF_LITE_CONNECT": f"{scheme}/{hosts.addr('router')}:{PORT}", "MUPIF_LITE_NAMESPACE": "acl"}
    for var in ("MUPIF_LITE_USER", "MUPIF_LITE_PASSWORD_FILE", "MUPIF_LITE_USERS_FILE", "MUPIF_LITE_TLS_CA",
                "MUPIF_LITE_TLS_CERT", "MUPIF_LITE_TLS_KEY", "MUPIF_LITE_MTLS"):
        env[var] = ""  # nothing inherited from the test's own environment
    env.update(extra)
    return env


def _start_router_and_app(hosts: Hosts, tmp_path: Path, router_args: list[str], app_env: dict[str, str]) -> None:
    router = hosts.popen("router", CLI + ["router", *router_args], env=_env(hosts), log=tmp_path / "router.log")
    hosts.wait_tcp("client", hosts.addr("router"), PORT, alive=lambda: router.poll() is None)
    hosts.popen("app", CLI + ["serve", "echo", "--name", "echo1"], env=app_env, log=tmp_path / "app.log")
    ps = _ps(hosts, app_env, "echo1")
    assert "echo1" in ps.stdout, (ps.stdout, ps.stderr, (tmp_path / "app.log").read_text())


def _ps(hosts: Hosts, env: dict[str, str], expect: str | None = None, tries: int = 60) -> subprocess.CompletedProcess:
    for _ in range(tries):
        out = hosts.run("client", CLI + ["ps"], env=env, timeout=60)
        if expect is None or expect in out.stdout or out.returncode != 0:
            return out
    return out


def _call(hosts: Hosts, env: dict[str, str]) -> subprocess.CompletedProcess:
    return hosts.run("client", [sys.executable, "-c", CALL, "echo1"], env=env, timeout=60)


def _secrets(tmp_path: Path) -> tuple[Path, Path, Path]:
    users = tmp_path / "users.txt"
    users.write_text("alice:correct-horse\nworker:battery-staple\n")
    good, bad = tmp_path / "alice.pw", tmp_path / "wrong.pw"
    good.write_text("correct-horse\n")
    bad.write_text("staple\n")
    for p in (users, good, bad):
        p.chmod(0o600)
    return users, good, bad


def test_router_off_loopback_refuses_to_start_without_authentication(netns_hosts):
    hosts = netns_hosts(["router"])
    listen = f"tcp/{hosts.addr('router')}:{PORT}"
    out = hosts.run("router", CLI + ["router", "--listen", listen], env=_env(hosts), timeout=60)
    assert out.returncode == 2
    assert f"--listen {listen}: off loopback a router must authenticate its clients" in out.stderr
    assert "--users" in out.stderr and "--mtls" in out.stderr and "--insecure" in out.stderr
    half = hosts.run("router", CLI + ["router", "--listen", listen, "--user", "alice"], env=_env(hosts), timeout=60)
    assert half.returncode == 2 and "MUPIF_LITE_PASSWORD_FILE (--password-file) is not" in half.stderr


def test_user_password_router_admits_only_clients_with_the_password(netns_hosts, tmp_path):
    hosts = netns_hosts(["router", "app", "client"])
    users, good, bad = _secrets(tmp_path)
    alice = {"MUPIF_LITE_USER": "alice", "MUPIF_LITE_PASSWORD_FILE": str(good)}
    _start_router_and_app(hosts, tmp_path, ["--listen", f"tcp/{hosts.addr('router')}:{PORT}", "--users", str(users)],
                          _env(hosts, **alice))

    nobody = _env(hosts)
    ps = _ps(hosts, nobody)
    assert ps.returncode == 1 and "echo1" not in ps.stdout
    assert "if the router requires authentication, give MUPIF_LITE_USER + MUPIF_LITE_PASSWORD_FILE" in ps.stderr
    call = _call(hosts, nobody)
    assert call.returncode == 3 and "refused AppNotFound" in call.stdout, call.stdout + call.stderr
    wrong = _env(hosts, MUPIF_LITE_USER="alice", MUPIF_LITE_PASSWORD_FILE=str(bad))
    assert _ps(hosts, wrong).returncode == 1 and _call(hosts, wrong).returncode == 3

    intruder = hosts.popen("app", CLI + ["serve", "echo", "--name", "intruder"], env=wrong, log=tmp_path / "intruder.log")
    assert intruder.wait(60) == 1                            # an app cannot serve without the password either
    assert "echo app 'intruder': cannot open a Zenoh client session" in (tmp_path / "intruder.log").read_text()
    ok = _ps(hosts, _env(hosts, **alice), "echo1")
    assert ok.returncode == 0 and ok.stdout.split() == ["echo1"], ok.stderr
    by_option = hosts.run("client", CLI + ["ps", "--user", "alice", "--password-file", str(good)], env=nobody)
    assert by_option.stdout.split() == ["echo1"], by_option.stderr   # the options instead of the environment
    call = _call(hosts, _env(hosts, **alice))
    assert call.returncode == 0 and call.stdout.split() == ["dt", "0.5"], call.stdout + call.stderr


@pytest.fixture
def pki(tmp_path):
    from certs import make_ca, make_cert
    return {"ca": make_ca(tmp_path / "ca"), "make": make_cert, "dir": tmp_path / "ca",
            "rogue": make_ca(tmp_path / "rogue")}


def test_tls_with_passwords_and_mutual_tls_refuse_clients_without_the_right_certificate(netns_hosts, tmp_path, pki):
    hosts = netns_hosts(["router", "app", "client"])
    users, good, _ = _secrets(tmp_path)
    router_pem = pki["make"](pki["ca"], pki["dir"], "router", ips=[hosts.addr("router")])
    listen = f"tls/{hosts.addr('router')}:{PORT}"
    tls_server = ["--listen", listen, "--tls-cert", router_pem.cert, "--tls-key", router_pem.key]

    # server-side TLS alone admits anyone who trusts the CA, so off loopback it is refused without --users
    alone = hosts.run("router", CLI + ["router", *tls_server], env=_env(hosts), timeout=60)
    assert alone.returncode == 2 and "TLS without --mtls encrypts the link but admits any client" in alone.stderr

    alice = {"MUPIF_LITE_USER": "alice", "MUPIF_LITE_PASSWORD_FILE": str(good), "MUPIF_LITE_TLS_CA": pki["ca"].cert}
    _start_router_and_app(hosts, tmp_path, tls_server + ["--users", str(users)], _env(hosts, "tls", **alice))
    no_password = _env(hosts, "tls", MUPIF_LITE_TLS_CA=pki["ca"].cert)
    assert _ps(hosts, no_password).returncode == 1 and _call(hosts, no_password).returncode == 3
    untrusted = _env(hosts, "tls", **dict(alice, MUPIF_LITE_TLS_CA=pki["rogue"].cert))  # router's cert not trusted
    assert _ps(hosts, untrusted).returncode == 1
    ok = _ps(hosts, _env(hosts, "tls", **alice), "echo1")
    assert ok.stdout.split() == ["echo1"], ok.stderr
    assert _call(hosts, _env(hosts, "tls", **alice)).stdout.split() == ["dt", "0.5"]


def test_mutual_tls_router_admits_only_clients_with_a_certificate_of_its_ca(netns_hosts, tmp_path, pki):
    hosts = netns_hosts(["router", "app", "client"])
    router_pem = pki["make"](pki["ca"], pki["dir"], "router", ips=[hosts.addr("router")])
    app_pem = pki["make"](pki["ca"], pki["dir"], "app")
    client_pem = pki["make"](pki["ca"], pki["dir"], "client")
    rogue_pem = pki["make"](pki["rogue"], tmp_path / "rogue", "client")   # right name, wrong CA
    mtls = ["--listen", f"tls/{hosts.addr('router')}:{PORT}", "--tls-ca", pki["ca"].cert, "--tls-cert",
            router_pem.cert, "--tls-key", router_pem.key, "--mtls"]

    def certs(pem):
        return {"MUPIF_LITE_TLS_CA": pki["ca"].cert, "MUPIF_LITE_TLS_CERT": pem.cert, "MUPIF_LITE_TLS_KEY": pem.key}
    _start_router_and_app(hosts, tmp_path, mtls, _env(hosts, "tls", **certs(app_pem)))

    ca_only = _env(hosts, "tls", MUPIF_LITE_TLS_CA=pki["ca"].cert)
    assert _ps(hosts, ca_only).returncode == 1 and _call(hosts, ca_only).returncode == 3
    rogue = _env(hosts, "tls", **certs(rogue_pem))
    assert _ps(hosts, rogue).returncode == 1 and _call(hosts, rogue).returncode == 3
    ok = _ps(hosts, _env(hosts, "tls", **certs(client_pem)), "echo1")
    assert ok.stdout.split() == ["echo1"], ok.stderr
    assert _call(hosts, _env(hosts, "tls", **certs(client_pem))).stdout.split() == ["dt", "0.5"]
