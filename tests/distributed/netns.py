"""Test "hosts" on one machine: network namespaces joined by veth pairs to a bridge in its own namespace.

API (stable: other test modules build on it)::

    from netns import Hosts, netns_hosts, netns_unavailable_reason   # tests/distributed is on sys.path

    with Hosts(["a", "b"]) as hosts:             # or Hosts(3) -> hosts "h0", "h1", "h2"
        hosts.addr("a")                           # "10.77.N.1": the host's address (N unique per run)
        p = hosts.popen("a", [sys.executable, "-m", "mupif_lite.cli", "router", "--listen",
                              f"tcp/{hosts.addr('a')}:7447"], env={"X": "1"}, log=tmp_path / "router.log")
        hosts.run("b", ["python3", "-c", "..."])  # subprocess.run inside host b (text output captured)
        hosts.wait_tcp("b", hosts.addr("a"), 7447)   # until a TCP connect from b to a:7447 succeeds
        hosts.cut_link("b")                       # partition: b's frames are dropped at the bridge, no FIN/RST
        hosts.restore_link("b")
        hosts.kill_host("b")                      # SIGKILL every process inside b (a host that dies)
        hosts.netns("b")                          # the namespace's name, for ``ip netns exec NAME ...``
        hosts.write_etc_hosts({"router": "a"})    # host names (and aliases) resolve inside every host, as on
                                                  # a compose network (processes started after this call)
    # on exit (also when the test failed): every process started in any host is killed, then the
    # namespaces (and with them the veth pairs and the bridge) are deleted; /dev/shm segments of the
    # killed processes are removed.

    def test_x(netns_hosts):                      # the pytest fixture: a factory, cleaned up after the test
        hosts = netns_hosts(["router", "w1"])     # skips with the reason when namespaces are not allowed

Layout: host ``k`` is namespace ``mlnet-<pid>-<rand>-<name>`` with ``lo`` up and ``eth0`` =
``10.77.N.(k+1)/24``; the other end of its veth, ``p<k>``, is a port of bridge ``br0`` in namespace
``mlnet-<pid>-<rand>-br``. No address, link or route is added to the root namespace, so parallel runs
never collide (their bridges are separate L2 segments; ``N`` differs by pid as well). Namespaces left
by a run that was killed (its pid gone) are deleted by the next one.

``cut_link`` detaches the host's port from the bridge: the host's own link stays up (a switch or cable
failing further away), so it sees silence, no carrier change and no FIN or RST: the partition case.
``popen`` runs ``ip netns exec NS argv`` (which execs argv: the Popen's pid is the process itself) in a
new session, with PR_SET_PDEATHSIG so that it dies with the test process; ``env`` is added to this
process's environment (PYTHONPATH and the like carry over).

>>> reason = netns_unavailable_reason()
>>> if reason is None:
...     with Hosts(2) as hosts:
...         out = hosts.run("h1", ["ip", "-4", "-o", "addr", "show", "eth0"]).stdout
...         ok = hosts.addr("h1") in out and hosts.addr("h1").endswith(".2")
... else:
...     ok = True
>>> ok
True
"""
from __future__ import annotations

import atexit
import ctypes
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, Sequence

import pytest

from mupif_lite.shm import pid_alive

PREFIX = "mlnet"
ETC_NETNS = Path("/etc/netns")
_NS_NAME = re.compile(rf"{PREFIX}-(\d+)-[0-9a-f]+-\S+")
STOP_GRACE_S = 3.0
_open_hosts: list["Hosts"] = []


class NetnsError(RuntimeError):
    """An ``ip`` command that set up or changed the test hosts failed."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and out.returncode != 0:
        raise NetnsError(f"`ip {' '.join(args)}` failed: {out.stderr.strip() or out.stdout.strip()}")
    return out


def _die_with_parent() -> None:  # in the child between fork and exec; kept across exec of `ip` and argv
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _list_netns() -> list[str]:
    out = _ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def remove_stale_namespaces() -> list[str]:
    """Delete namespaces of this helper whose creating process is gone (a run that was killed)."""
    removed = []
    for ns in _list_netns():
        m = _NS_NAME.fullmatch(ns)
        if m and not pid_alive(int(m.group(1))):
            _kill_netns_processes(ns)
            if _ip("netns", "del", ns, check=False).returncode == 0:
                removed.append(ns)
    for d in ETC_NETNS.glob(f"{PREFIX}-*") if ETC_NETNS.is_dir() else ():
        m = _NS_NAME.fullmatch(d.name)
        if m and not pid_alive(int(m.group(1))):
            shutil.rmtree(d, ignore_errors=True)
    return removed


def _netns_pids(ns: str) -> list[int]:
    out = _ip("netns", "pids", ns, check=False).stdout
    return [int(p) for p in out.split() if p.isdigit()]


def _kill_netns_processes(ns: str, sig: int = signal.SIGKILL) -> list[int]:
    pids = _netns_pids(ns)
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass
    return pids


_reason_cache: list[str | None] = []


def netns_unavailable_reason() -> str | None:
    """None when this process may create network namespaces and veth pairs, else why not (a skip reason)."""
    if _reason_cache:
        return _reason_cache[0]
    reason = None
    if os.geteuid() != 0:
        reason = "network-namespace test hosts need root (ip netns add); run the tests as root"
    elif subprocess.run(["sh", "-c", "command -v ip"], capture_output=True).returncode != 0:
        reason = "network-namespace test hosts need iproute2's `ip` command"
    else:
        probe_a, probe_b = f"{PREFIX}-{os.getpid()}-0-probea", f"{PREFIX}-{os.getpid()}-0-probeb"
        try:
            for ns in (probe_a, probe_b):
                _ip("netns", "add", ns)
            _ip("link", "add", "eth0", "netns", probe_a, "type", "veth", "peer", "name", "p0", "netns", probe_b)
        except NetnsError as exc:
            reason = f"network namespaces or veth pairs are not allowed here: {exc}"
        finally:
            for ns in (probe_a, probe_b):
                _ip("netns", "del", ns, check=False)
    _reason_cache.append(reason)
    return reason


class Hosts:
    """N test hosts (network namespaces) on one bridge; see the module docstring for the API.

    >>> if netns_unavailable_reason() is None:
    ...     with Hosts(["a", "b"]) as hosts:
    ...         reached = hosts.run("a", ["ip", "netns", "identify"]).stdout.strip() == hosts.netns("a")
    ... else:
    ...     reached = True
    >>> reached
    True
    """

    def __init__(self, names: int | Sequence[str] = 2, subnet_id: int | None = None):
        self.names = [f"h{k}" for k in range(names)] if isinstance(names, int) else [str(n) for n in names]
        if not self.names or len(set(self.names)) != len(self.names):
            raise ValueError(f"Hosts.names: expected distinct host names, got {self.names}")
        bad = [n for n in self.names if not re.fullmatch(r"[A-Za-z0-9_.]{1,32}", n)]
        if bad:
            raise ValueError(f"Hosts.names: letters, digits, '_' and '.' only (1-32 chars), got {bad}")
        if len(self.names) > 250:
            raise ValueError(f"Hosts.names: at most 250 hosts on one /24, got {len(self.names)}")
        reason = netns_unavailable_reason()
        if reason is not None:
            raise NetnsError(reason)
        self.tag = f"{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}"
        self.bridge_ns = f"{self.tag}-br"
        self.subnet_id = subnet_id if subnet_id is not None else 1 + (os.getpid() + secrets.randbelow(64)) % 254
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._etc_dirs: list[Path] = []
        remove_stale_namespaces()
        _open_hosts.append(self)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # --- topology ----------------------------------------------------------------------------------
    def _build(self) -> None:
        br = self.bridge_ns
        self._add_ns(br)
        _ip("-n", br, "link", "add", "br0", "type", "bridge")
        _ip("-n", br, "link", "set", "br0", "up")
        for k, name in enumerate(self.names):
            ns = self.netns(name)
            self._add_ns(ns)
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", f"p{k}", "netns", br)
            _ip("-n", br, "link", "set", f"p{k}", "master", "br0")
            _ip("-n", br, "link", "set", f"p{k}", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(name)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._made.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def _index(self, host: str | int) -> int:
        if isinstance(host, int) and 0 <= host < len(self.names):
            return host
        try:
            return self.names.index(str(host))
        except ValueError:
            raise KeyError(f"host {host!r}: not one of {self.names}") from None

    def netns(self, host: str | int) -> str:
        """The namespace name of ``host`` (a name or an index)."""
        return f"{self.tag}-{self.names[self._index(host)]}"

    def addr(self, host: str | int) -> str:
        """The IPv4 address of ``host`` on the bridge (no prefix length)."""
        return f"10.77.{self.subnet_id}.{self._index(host) + 1}"

    def write_etc_hosts(self, aliases: dict[str, str] | None = None) -> None:
        """Make every host's name, and each alias (name -> host), resolve to its address inside every host:
        ``/etc/netns/<ns>/hosts``, which ``ip netns exec`` mounts over /etc/hosts (so it applies to processes
        started after this call). Removed by :meth:`close`."""
        lines = ["127.0.0.1 localhost", "::1 localhost"]
        lines += [f"{self.addr(h)} {h}" for h in self.names]
        lines += [f"{self.addr(host)} {alias}" for alias, host in (aliases or {}).items()]
        for h in self.names:
            d = ETC_NETNS / self.netns(h)
            d.mkdir(parents=True, exist_ok=True)
            self._etc_dirs.append(d)
            (d / "hosts").write_text("\n".join(lines) + "\n")

    # --- processes ---------------------------------------------------------------------------------
    def popen(self, host: str | int, argv: Sequence[str], env: dict[str, str] | None = None,
              log: str | os.PathLike | None = None, **popen_kwargs) -> subprocess.Popen:
        """Start ``argv`` inside ``host``; ``env`` is added to this process's environment; with ``log`` its
        stdout and stderr are appended to that file. The process is killed by :meth:`close` at the latest."""
        full_env = dict(os.environ)
        full_env.update(env or {})
        popen_kwargs.setdefault("stdin", subprocess.DEVNULL)
        logf = None
        if log is not None:
            Path(log).parent.mkdir(parents=True, exist_ok=True)
            logf = open(log, "ab")
            popen_kwargs.setdefault("stdout", logf)
            popen_kwargs.setdefault("stderr", subprocess.STDOUT)
        try:
            proc = subprocess.Popen(["ip", "netns", "exec", self.netns(host), *map(str, argv)], env=full_env,
                                    start_new_session=True, preexec_fn=_die_with_parent, **popen_kwargs)
        finally:
            if logf is not None:
                logf.close()
        proc.host = self.names[self._index(host)]  # type: ignore[attr-defined]
        self.procs.append(proc)
        return proc

    def run(self, host: str | int, argv: Sequence[str], timeout: float = 60.0,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        """Run ``argv`` inside ``host`` to completion; stdout/stderr captured as text (not checked)."""
        full_env = dict(os.environ)
        full_env.update(env or {})
        return subprocess.run(["ip", "netns", "exec", self.netns(host), *map(str, argv)], capture_output=True,
                              text=True, timeout=timeout, env=full_env, stdin=subprocess.DEVNULL)

    def wait_tcp(self, host: str | int, addr: str, port: int, timeout: float = 30.0,
                 alive: Callable[[], bool] | None = None) -> None:
        """Block until a TCP connect from ``host`` to ``addr:port`` succeeds (``alive``: stop early when the
        server process has exited)."""
        probe = ("import socket,sys\ntry:\n socket.create_connection((sys.argv[1], int(sys.argv[2])), 1).close()\n"
                 "except OSError:\n sys.exit(1)")
        deadline = time.monotonic() + timeout
        while True:
            if self.run(host, [sys.executable, "-c", probe, addr, str(port)], timeout=10).returncode == 0:
                return
            if alive is not None and not alive():
                raise NetnsError(f"{addr}:{port} never listened: its process exited")
            if time.monotonic() > deadline:
                raise TimeoutError(f"no TCP connection from host {host!r} to {addr}:{port} within {timeout:g} s")
            time.sleep(0.2)

    def kill_host(self, host: str | int, sig: int = signal.SIGKILL) -> list[int]:
        """Send ``sig`` to every process inside ``host`` (a host that dies), including those :meth:`popen`
        started there that are still entering it; returns their pids."""
        name = self.names[self._index(host)]
        pids = set(_kill_netns_processes(self.netns(host), sig))
        for proc in self.procs:
            if getattr(proc, "host", None) == name and proc.poll() is None and proc.pid not in pids:
                try:
                    os.kill(proc.pid, sig)
                    pids.add(proc.pid)
                except ProcessLookupError:
                    pass
        return sorted(pids)

    # --- links -------------------------------------------------------------------------------------
    def cut_link(self, host: str | int) -> None:
        """Partition ``host``: its bridge port is detached, so its frames are dropped silently (its own link
        stays up, no FIN or RST is sent by anyone)."""
        _ip("-n", self.bridge_ns, "link", "set", f"p{self._index(host)}", "nomaster")

    def restore_link(self, host: str | int) -> None:
        _ip("-n", self.bridge_ns, "link", "set", f"p{self._index(host)}", "master", "br0")

    # --- cleanup -----------------------------------------------------------------------------------
    def close(self) -> None:
        """Kill every process started here (SIGTERM to its session, SIGKILL after a grace), then anything
        still inside a host, delete the namespaces, and remove /dev/shm segments of dead processes."""
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in self.procs:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
        for ns in reversed(self._made):
            for _ in range(50):  # processes that were not ours (or our children's children) in the namespace
                if not _kill_netns_processes(ns):
                    break
                time.sleep(0.05)
            _ip("netns", "del", ns, check=False)
        self._made.clear()
        for d in self._etc_dirs:
            shutil.rmtree(d, ignore_errors=True)
        self._etc_dirs.clear()
        if self in _open_hosts:
            _open_hosts.remove(self)
        try:
            from mupif_lite.shm import remove_orphan_segments
            remove_orphan_segments(min_age_s=0.0)
        except ImportError:
            pass

    def __enter__(self) -> "Hosts":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Hosts({self.names}, tag={self.tag!r}, subnet=10.77.{self.subnet_id}.0/24)"


@atexit.register
def _close_open_hosts() -> None:
    for hosts in list(_open_hosts):
        hosts.close()


@pytest.fixture
def netns_hosts() -> Iterator[Callable[..., Hosts]]:
    """A factory ``netns_hosts(names=2, **kw) -> Hosts``; every Hosts it made is closed after the test.
    Skips the test (with the reason) where network namespaces cannot be made."""
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    made: list[Hosts] = []

    def make(names: int | Sequence[str] = 2, **kwargs) -> Hosts:
        hosts = Hosts(names, **kwargs)
        made.append(hosts)
        return hosts
    yield make
    for hosts in made:
        hosts.close()
