"""The worker side of Dask placement: ``mupif-lite dask-worker`` and the task that keeps one app process.

    mupif-lite dask-worker --scheduler tcp://HOST:8786 --offer fem,dem [--resources dem=4]
                           [--connect tcp/ROUTER:7447] [--nthreads 4] [--log-dir DIR] [--lease-ms 2000]

A plain ``distributed.Worker`` runs in this process with an :class:`AppHost` plugin (which kinds this host
offers, the router its apps connect to, where their logs go, the children it started) and the offered kinds
as a heartbeat metric ``mupif_offer`` (how a workflow learns where to ask for a kind).

One app = one long-running Dask task, :func:`serve_app`: it starts ``python -m <kind module> --name N
--namespace NS --connect ROUTER [args]`` (what the local Launcher runs), supervises it and returns when
the app exits, or stops it when the task is cancelled (the workflow closed its AppSet, or its Dask client
went away and the scheduler released the task). A long task rather than a plugin holding children, because
the task holds a worker thread and its resource slot for the app's whole life: ``--resources dem=4`` then
means at most four DEM apps on this host, enforced by Dask's own resource accounting.

Only data crosses from the workflow: a kind name, a name, a namespace, a list of str arguments and a few
thread-count variables. A kind not offered here is refused with an error naming it and the offer.
"""
from __future__ import annotations

import argparse
import asyncio
import ctypes
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from .errors import InvalidInput
from .registry import module_for

PLUGIN_NAME = "mupif-app-host"
OFFER_METRIC = "mupif_offer"
LOG_TOPIC = "mupif-log:{name}"              # Dask event topic: the latest log tail of app {name}
LOG_POST_S = 1.0                            # how often a changed log tail goes to the scheduler
LOG_TAIL_LINES = 40
STOP_GRACE_S = 3.0
DEFAULT_LEASE_MS = 2000                     # multi-host runs: a frozen or cut-off app is seen after 2 s
ALLOWED_ENV = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,128}")
_NAMESPACE = re.compile(r"[A-Za-z0-9_.\-]{1,64}(/[A-Za-z0-9_.\-]{1,64}){0,7}")     # mupif/<run>: no wildcards
_REPO_ROOT = Path(__file__).resolve().parent.parent


def _die_with_parent() -> None:  # in the child between fork and exec: SIGTERM when the supervising thread ends
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def tail_of(path: Path, n: int = LOG_TAIL_LINES) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 256 * n))
            return "".join(f.read().decode("utf-8", "replace").splitlines(keepends=True)[-n:])
    except OSError:
        return ""


def parse_offer(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    if not kinds:
        raise InvalidInput("dask-worker --offer: give at least one app kind (e.g. fem,dem)")
    for k in kinds:
        module_for(k)                       # an unknown kind is refused here, with the known ones
    return kinds


class AppHost:
    """Worker plugin: what this host offers and the app processes it runs (stopped at worker teardown).

    >>> host = AppHost(offer=("dem",), connect=["tcp/127.0.0.1:7447"], log_dir=tempfile.mkdtemp())
    >>> host.check_request("fem", "fem-1", "mupif", [], {})
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: this worker does not offer app kind 'fem'; it offers: dem
    """

    def __init__(self, offer: tuple[str, ...], connect: list[str], log_dir: str | os.PathLike,
                 lease_ms: int = DEFAULT_LEASE_MS):
        self.offer, self.connect, self.lease_ms = tuple(offer), list(connect), int(lease_ms)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, subprocess.Popen] = {}
        self._lock = threading.Lock()

    def teardown(self) -> None:
        with self._lock:
            children = list(self.children.values())
        for proc in children:
            stop_process(proc)

    def check_request(self, kind: str, name: str, namespace: str, args: list, env: dict) -> None:
        if kind not in self.offer:
            raise InvalidInput(f"this worker does not offer app kind {kind!r}; it offers: {', '.join(self.offer)}")
        for what, value, rule in (("name", name, _NAME), ("namespace", namespace, _NAMESPACE)):
            if not isinstance(value, str) or not rule.fullmatch(value):
                raise InvalidInput(f"serve_app.{what}: expected letters, digits, '_', '.', '-'"
                                   f"{' and / between parts' if rule is _NAMESPACE else ''}, got {value!r}")
        if not isinstance(args, (list, tuple)) or not all(isinstance(a, str) for a in args):
            raise InvalidInput(f"serve_app.args: expected a list of str, got {args!r}")
        for key, value in env.items():
            if key not in ALLOWED_ENV or not isinstance(value, str) or not value.isdigit():
                raise InvalidInput(f"serve_app.env: only {', '.join(ALLOWED_ENV)} with a digit string, got {key}={value!r}")
        with self._lock:
            if name in self.children and self.children[name].poll() is None:
                raise InvalidInput(f"serve_app.name: an app {name!r} already runs on this worker")

    def start(self, kind: str, name: str, namespace: str, args: list[str], connect: list[str],
              env: dict[str, str]) -> tuple[subprocess.Popen, Path]:
        self.check_request(kind, name, namespace, args, env)
        endpoints = self.connect or [str(e) for e in connect]
        if not endpoints:
            raise InvalidInput("serve_app: no router endpoint (start the worker with --connect tcp/ROUTER:PORT)")
        cmd = [sys.executable, "-m", module_for(kind), "--name", name, "--namespace", namespace,
               "--lease-ms", str(self.lease_ms)]
        for e in endpoints:
            cmd += ["--connect", e]
        child_env = dict(os.environ)
        child_env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT)] + [p for p in child_env.get("PYTHONPATH", "").split(os.pathsep) if p])
        child_env.pop("MUPIF_LITE_LISTEN", None)
        child_env.update(env)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "ab") as logf:
            proc = subprocess.Popen(cmd + list(args), stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=child_env, preexec_fn=_die_with_parent)
        with self._lock:
            self.children[name] = proc
        return proc, log_path

    def forget(self, name: str) -> None:
        with self._lock:
            self.children.pop(name, None)


def stop_process(proc: subprocess.Popen) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _host() -> AppHost:
    from distributed import get_worker
    worker = get_worker()
    plugin = worker.plugins.get(PLUGIN_NAME)
    if plugin is None:
        raise InvalidInput(f"worker {worker.address} is not a mupif-lite worker (start it with `mupif-lite dask-worker`)")
    return plugin.host


def _as_plugin(host: AppHost) -> Any:
    """``host`` as a distributed WorkerPlugin (its children are stopped at the worker's teardown)."""
    from distributed import WorkerPlugin

    class AppHostPlugin(WorkerPlugin):
        name = PLUGIN_NAME

        def __init__(self, host: AppHost):
            self.host = host

        def teardown(self, worker: Any) -> None:
            self.host.teardown()
    return AppHostPlugin(host)


def _task_released(worker: Any, key: Any) -> bool:
    ts = worker.state.tasks.get(key)
    return ts is None or ts.state in ("cancelled", "released", "forgotten")


def serve_app(kind: str, name: str, namespace: str, args: list[str], connect: list[str],
              env: dict[str, str]) -> dict[str, Any]:
    """The Dask task of one app (see the module docstring); returns how the app ended."""
    from distributed import get_worker
    host = _host()
    worker = get_worker()
    key = worker.get_current_task()
    proc, log_path = host.start(kind, name, namespace, args, connect, env)
    topic, posted, next_post = LOG_TOPIC.format(name=name), None, 0.0
    stopped = False
    try:
        while proc.poll() is None:
            if _task_released(worker, key):
                stopped = True
                break
            now = time.monotonic()
            if now >= next_post:
                tail = tail_of(log_path)
                if tail and tail != posted:     # the scheduler keeps the last tail: readable when this host is cut off
                    worker.log_event(topic, {"tail": tail, "worker": worker.address})
                    posted = tail
                next_post = now + LOG_POST_S
            time.sleep(0.1)
    finally:
        code = stop_process(proc)
        host.forget(name)
        from .shm import remove_orphan_segments
        remove_orphan_segments(min_age_s=0.0)
    tail = tail_of(log_path)
    worker.log_event(topic, {"tail": tail, "worker": worker.address})
    return {"name": name, "exit_code": code, "stopped": stopped, "worker": worker.address, "log_tail": tail}


def read_log(name: str, tail: int = LOG_TAIL_LINES) -> str:
    """The last ``tail`` lines of app ``name``'s log on this worker (a Dask task)."""
    if not _NAME.fullmatch(str(name)):
        raise InvalidInput(f"read_log.name: invalid app name {name!r}")
    return tail_of(_host().log_dir / f"{name}.log", int(tail))


# --- `mupif-lite dask-worker` ----------------------------------------------------------------------------
def parse_resources(text: str | None) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in (text or "").replace(",", " ").split():
        key, sep, value = item.partition("=")
        try:
            out[key] = float(value)
        except ValueError:
            sep = ""
        if not sep or not key:
            raise InvalidInput(f"dask-worker --resources: expected NAME=NUMBER items (dem=4), got {item!r}")
    return out


def worker_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mupif-lite dask-worker", description=__doc__.split("\n\n")[0])
    p.add_argument("--scheduler", required=True, help="Dask scheduler address, tcp://HOST:8786")
    p.add_argument("--offer", required=True, help="app kinds this host starts, comma separated (fem,dem)")
    p.add_argument("--resources", default=None, help="worker resources, e.g. dem=4 (one per app asking for dem=1)")
    p.add_argument("--connect", action="append", default=None,
                   help="router endpoint the apps connect to (default: $MUPIF_LITE_CONNECT, else the workflow's)")
    p.add_argument("--nthreads", type=int, default=None, help="worker threads (default: the resource total, at least 4)")
    p.add_argument("--name", default=None, help="worker name (default: host-pid)")
    p.add_argument("--host", default=None, help="address to listen on (default: Dask's choice)")
    p.add_argument("--log-dir", default=None, help="folder of the app logs (default: a new temporary one)")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="Zenoh lease of the apps (default %(default)s)")
    p.add_argument("--tls-ca", default=None, help="Dask TLS (mutual): CA file; with --tls-cert, --tls-key "
                   "(default $MUPIF_LITE_TLS_CA/_CERT/_KEY; the apps take their Zenoh credentials from this "
                   "process's environment: MUPIF_LITE_USER, MUPIF_LITE_PASSWORD_FILE, ...)")
    p.add_argument("--tls-cert", default=None)
    p.add_argument("--tls-key", default=None)
    return p


async def _run_worker(a: argparse.Namespace, host: AppHost, resources: dict[str, float]) -> None:
    from distributed import Worker
    from distributed.worker import DEFAULT_METRICS
    from .security import dask_security, dask_security_from_env
    security = (dask_security(a.tls_ca, a.tls_cert, a.tls_key) if a.tls_ca or a.tls_cert or a.tls_key
                else dask_security_from_env())
    nthreads = a.nthreads or max(4, int(sum(resources.values())) + 2)
    offer = ",".join(host.offer)
    name = a.name or f"{socket.gethostname()}-{os.getpid()}"        # the host's name in every loss report
    worker = Worker(a.scheduler, nthreads=nthreads, resources=resources or None, name=name, host=a.host,
                    plugins=(_as_plugin(host),), heartbeat_interval="0.5s", security=security,
                    metrics={**DEFAULT_METRICS, OFFER_METRIC: lambda w: offer})
    await worker
    print(f"mupif-lite dask-worker {worker.address} -> {a.scheduler}: offers {offer}, resources {resources or {}}, "
          f"{nthreads} threads, app logs in {host.log_dir}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    finished = asyncio.ensure_future(worker.finished())
    waiter = asyncio.ensure_future(stop.wait())
    await asyncio.wait([finished, waiter], return_when=asyncio.FIRST_COMPLETED)
    if not finished.done():
        await worker.close(reason="mupif-lite dask-worker stopped")
    waiter.cancel()


def main(argv: list[str] | None = None) -> int:
    a = worker_parser().parse_args(argv)
    try:
        offer = parse_offer(a.offer)
        resources = parse_resources(a.resources)
    except InvalidInput as exc:
        print(f"mupif-lite dask-worker: {exc}", file=sys.stderr)
        return 2
    connect = a.connect or [e for e in os.environ.get("MUPIF_LITE_CONNECT", "").split(",") if e]
    host = AppHost(offer, connect, a.log_dir or tempfile.mkdtemp(prefix="mupif-dask-apps-"), a.lease_ms)
    try:
        asyncio.run(_run_worker(a, host, resources))
    finally:
        host.teardown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
