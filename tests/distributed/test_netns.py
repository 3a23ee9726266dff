"""The network-namespace test hosts (netns.py): addresses, loopback, TCP between hosts, a cut link, cleanup."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest
from netns import Hosts, netns_hosts, netns_unavailable_reason  # noqa: F401 (netns_hosts is a fixture)

ECHO_SERVER = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((sys.argv[1], int(sys.argv[2]))); s.listen(8)
print("listening", flush=True)
while True:
    c, _ = s.accept()
    c.sendall(c.recv(100)); c.close()
"""
ECHO_CLIENT = """
import socket, sys
c = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=float(sys.argv[3]))
c.sendall(b"ping"); print(c.recv(100).decode())
"""


def _client(hosts: Hosts, host: str, addr: str, port: int, timeout: float = 2.0) -> subprocess.CompletedProcess:
    return hosts.run(host, [sys.executable, "-c", ECHO_CLIENT, addr, str(port), str(timeout)], timeout=30)


def test_two_hosts_reach_each_other_over_tcp_and_a_cut_link_partitions(netns_hosts, tmp_path):
    hosts = netns_hosts(["a", "b"])
    assert hosts.addr("a") != hosts.addr("b")
    root_addrs = subprocess.run(["ip", "-4", "-o", "addr"], capture_output=True, text=True).stdout
    assert f"10.77.{hosts.subnet_id}." not in root_addrs           # addresses live only inside the namespaces
    server = hosts.popen("b", [sys.executable, "-u", "-c", ECHO_SERVER, "0.0.0.0", "7001"], stdout=subprocess.PIPE)
    assert server.stdout.readline().strip() == b"listening"
    hosts.wait_tcp("a", hosts.addr("b"), 7001)

    out = _client(hosts, "a", hosts.addr("b"), 7001)
    assert out.returncode == 0 and out.stdout.strip() == "ping", out.stderr
    loop = _client(hosts, "b", "127.0.0.1", 7001)                  # loopback is up inside each host
    assert loop.returncode == 0 and loop.stdout.strip() == "ping", loop.stderr
    assert _client(hosts, "a", "127.0.0.1", 7001).returncode != 0  # ... and it is the host's own loopback

    hosts.cut_link("b")
    t0 = time.monotonic()
    cut = _client(hosts, "a", hosts.addr("b"), 7001, timeout=1.5)
    waited = time.monotonic() - t0
    assert cut.returncode != 0
    assert "timed out" in cut.stderr, cut.stderr                   # silence (a partition), not a refusal
    assert waited >= 1.4
    hosts.restore_link("b")
    back = _client(hosts, "a", hosts.addr("b"), 7001, timeout=5)
    assert back.returncode == 0 and back.stdout.strip() == "ping", back.stderr


def test_cleanup_kills_processes_and_deletes_namespaces_even_after_a_failure(tmp_path):
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    with pytest.raises(RuntimeError, match="test body failed"):
        with Hosts(2) as hosts:
            names = [hosts.netns(h) for h in hosts.names] + [hosts.bridge_ns]
            sleeper = hosts.popen("h0", ["sleep", "300"], log=tmp_path / "sleep.log")
            # a grandchild in its own session: found through `ip netns pids`, not through our Popen
            hosts.run("h1", ["sh", "-c", "setsid sleep 300 >/dev/null 2>&1 < /dev/null &"])
            orphan = [int(p) for p in subprocess.run(["ip", "netns", "pids", hosts.netns("h1")], capture_output=True,
                                                     text=True).stdout.split()]
            assert orphan
            raise RuntimeError("test body failed")
    assert sleeper.poll() is not None
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not [n for n in names if n in listed]
    for pid in orphan:
        try:
            with open(f"/proc/{pid}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
            assert state == "Z", f"process {pid} still running after close"  # killed, not yet reaped by init
        except FileNotFoundError:
            pass


def test_host_names_resolve_inside_the_hosts_and_the_files_go_at_close(netns_hosts):
    hosts = netns_hosts(["router", "w1"])
    hosts.write_etc_hosts({"scheduler": "router"})
    resolve = "import socket, sys; print(*[socket.gethostbyname(n) for n in sys.argv[1:]])"
    out = hosts.run("w1", [sys.executable, "-c", resolve, "router", "scheduler", "w1", "localhost"])
    assert out.stdout.split() == [hosts.addr("router"), hosts.addr("router"), hosts.addr("w1"), "127.0.0.1"], out.stderr
    etc = [d for d in hosts._etc_dirs]
    assert all((d / "hosts").exists() for d in etc)
    hosts.close()
    assert not any(d.exists() for d in etc)


def test_kill_host_stops_every_process_inside(netns_hosts):
    hosts = netns_hosts(1)
    procs = [hosts.popen("h0", ["sleep", "300"]) for _ in range(3)]
    assert len(hosts.kill_host("h0")) == 3
    for p in procs:
        assert p.wait(5) == -9


def test_bad_host_names_are_refused():
    with pytest.raises(ValueError, match="distinct host names"):
        Hosts(["a", "a"])
    with pytest.raises(ValueError, match="letters, digits"):
        Hosts(["a b"])
