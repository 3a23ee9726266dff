"""A mupif-lite Dask cluster for tests: a router and a ``dask scheduler`` on one host, ``mupif-lite
dask-worker``s on others, started either as local processes on loopback or inside netns test hosts.

    cluster = DaskCluster(spawn, head_addr, tmp_path)        # spawn(host, argv, log) -> Popen
    cluster.start(workers={"w1": ("fem,dem", w1_addr), "w2": ("dem", w2_addr)}, dem_slots=1)
    cluster.run_scene(...)                                   # the workflow, on the head host

Every wait is bounded; the caller's cleanup (Hosts.close, or :meth:`close` locally) kills every process.
"""
from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from procs import cmdline

ROUTER_PORT, SCHED_PORT = 7447, 8786
READY_TIMEOUT_S = 60.0
SCENE_ARGS = ["uniaxial-strain", "--quick", "--no-output"]   # 16 Gauss points, 2 distinct RVEs (soft, stiff)


def cli(*args: str) -> list[str]:
    return [sys.executable, "-u", "-m", "mupif_lite.cli", *args]


class DaskCluster:
    def __init__(self, spawn: Callable[..., subprocess.Popen], head: str, head_addr: str, tmp: Path,
                 run_on_head: Callable[..., subprocess.CompletedProcess] | None = None,
                 ports: tuple[int, int] = (ROUTER_PORT, SCHED_PORT)):
        self.spawn, self.head, self.head_addr, self.tmp = spawn, head, head_addr, Path(tmp)
        self.run_on_head = run_on_head or (lambda argv, timeout: subprocess.run(argv, capture_output=True, text=True,
                                                                                 timeout=timeout))
        self.router = f"tcp/{head_addr}:{ports[0]}"
        self.scheduler = f"tcp://{head_addr}:{ports[1]}"
        self.sched_port = ports[1]
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, workers: dict[str, tuple], dem_slots: int = 1) -> None:
        """Router + scheduler on the head, then ``workers`` {host: (offer, its address[, dem slots])};
        returns once the scheduler sees them all."""
        # the test hosts are a private bridge: no credentials (tests/distributed/test_access.py covers them)
        insecure = [] if self.head_addr.startswith("127.") else ["--insecure"]
        self.procs["router"] = self.spawn(self.head, cli("router", "--listen", self.router, *insecure),
                                          self.tmp / "router.log")
        self.procs["scheduler"] = self.spawn(
            self.head, [sys.executable, "-m", "dask", "scheduler", "--host", self.head_addr, "--port", str(self.sched_port),
                        "--no-dashboard"], self.tmp / "scheduler.log")
        for host, (offer, addr, *slots) in workers.items():
            self.procs[host] = self.spawn(host, cli("dask-worker", "--scheduler", self.scheduler, "--offer", offer,
                                                    "--resources", f"dem={slots[0] if slots else dem_slots}", "--connect", self.router,
                                                    "--host", addr, "--name", host, "--log-dir", str(self.tmp / f"apps-{host}")),
                                          self.tmp / f"worker-{host}.log")
        probe = ("import socket, sys, time; from distributed import Client\n"
                 "with Client(sys.argv[1], timeout='30s') as c: c.wait_for_workers(int(sys.argv[2]), timeout=50)\n"
                 "for _ in range(50):\n"
                 "    try:\n        socket.create_connection((sys.argv[3], int(sys.argv[4])), 1).close(); break\n"
                 "    except OSError:\n        time.sleep(0.2)\n"
                 "else:\n    sys.exit('the router does not listen')")
        host, port = self.router.split("/", 1)[1].rsplit(":", 1)
        done = self.run_on_head([sys.executable, "-c", probe, self.scheduler, str(len(workers)), host, port],
                                timeout=READY_TIMEOUT_S + 10)
        if done.returncode != 0:
            raise RuntimeError(f"the Dask cluster did not come up: {done.stderr[-2000:]}\n{self.logs()}")

    @staticmethod
    def local_spawn(host: str, argv: list[str], log: Path | None, **kw: Any) -> subprocess.Popen:
        """Local processes on loopback (``host`` only names the log); they die with the test process."""
        if log is not None:
            kw.setdefault("stdout", open(log, "ab"))
            kw.setdefault("stderr", subprocess.STDOUT)
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, **kw)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}:\n{p.read_text(errors='replace')[-1500:]}" for p in sorted(self.tmp.glob("*.log")))

    def start_scene(self, steps: int, out: str, extra: list[str] = ()) -> "SceneRun":
        argv = cli("run", *SCENE_ARGS, "--steps", str(steps), "--out", out, "--json", out + ".json",
                   "--cluster", self.scheduler, "--connect", self.router, *extra)
        return SceneRun(self.spawn(self.head, argv, None, stdout=subprocess.PIPE, stderr=subprocess.STDOUT), out + ".json")

    def close(self) -> None:
        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class SceneRun:
    """A workflow process whose output lines are read in a thread (so waits on them are bounded)."""

    def __init__(self, proc: subprocess.Popen, json_path: str):
        self.proc, self.json_path = proc, json_path
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            line = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def wait_line(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._q.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                line = ""
            if line is None or time.monotonic() > deadline:
                raise AssertionError(f"no line starting {prefix!r} within {timeout:g} s; output:\n{self.output()}")
            if line.startswith(prefix):
                return line

    def finish(self, timeout: float) -> dict[str, Any]:
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"the run did not end within {timeout:g} s; output:\n{self.output()}") from None
        time.sleep(0.2)
        assert self.proc.returncode == 0, f"the run failed ({self.proc.returncode}):\n{self.output()}"
        return json.loads(Path(self.json_path).read_text())

    def output(self) -> str:
        return "".join(self.lines)[-6000:]


def reference_run(tmp: Path, steps: int) -> dict[str, Any]:
    """The same scene on one host: two DEM processes started by the local launcher, no Dask."""
    out = str(tmp / "one-host")
    env = {k: v for k, v in os.environ.items() if k not in ("MUPIF_LITE_CONNECT", "MUPIF_LITE_CLUSTER")}
    done = subprocess.run(cli("run", *SCENE_ARGS, "--steps", str(steps), "--workers", "2", "--out", out,
                              "--json", out + ".json"), capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return json.loads(Path(out + ".json").read_text())


def pids_of(ns_pids: list[int], needle: str) -> list[int]:
    """The pids among ``ns_pids`` whose command line contains ``needle``."""
    found = []
    for pid in ns_pids:
        if needle in cmdline(pid):
            found.append(pid)
    return found
