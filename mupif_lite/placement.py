"""Apps placed on a Dask cluster: the client side of ``AppSet("dask", scheduler=ADDR)``.

    with AppSet("dask", scheduler="tcp://10.0.1.1:8786") as apps:     # MUPIF_LITE_CONNECT: the router
        fem = apps.get("fem")                                           # any worker offering fem
        dems = [apps.get("dem", resources={"dem": 1}) for _ in range(apps.capacity("dem"))]
        dem = apps.get("dem", host="10.0.2.2")                          # pinned to a host (or worker=ADDR)
        print(apps.log(dems[0].name, tail=20))

Each app is one long-running Dask task (:func:`mupif_lite.dask_worker.serve_app`) on a worker started
with ``mupif-lite dask-worker`` that offers the kind; the app connects to the run's Zenoh router and is
called through an ordinary :class:`~mupif_lite.transport.AppProxy`, as a local one is. Closing the AppSet
asks every app to terminate and cancels its task; a workflow that dies takes its Dask client with it and
the scheduler releases (cancels) its tasks, which stop their apps.

Faults: a :class:`PlacementMonitor` watches two signals, the app's Zenoh liveliness token (deleted when the
process dies at once, or after the Zenoh lease, 2 s, when it freezes or its host is cut off) and the Dask
heartbeat of its worker (``last_seen`` older than ``HEARTBEAT_LOST_S``, or the worker gone). The first
signal marks the proxy ``lost`` with a report: which app, its kind, the worker and host, both signals and
the app's log tail (fetched from the worker, or, when the worker is unreachable, the last tail the worker
posted to the scheduler as a Dask event). The lost app's task is cancelled, so a rescheduled copy of it
never serves.
"""
from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

from .dask_worker import LOG_TOPIC, OFFER_METRIC, read_log, serve_app
from .errors import AppDied, AppNotFound, InvalidInput
from .registry import module_for
from .transport import AppProxy, Node, default_node

log = logging.getLogger("mupif_lite.placement")
HEARTBEAT_LOST_S = 2.5          # Dask workers beat every 0.5 s: five missed beats
MONITOR_PERIOD_S = 0.25
LOG_FETCH_TIMEOUT_S = 1.0
WAIT_WORKERS_S = 60.0


@dataclass
class Placed:
    """One placed app: its task, where it runs, and (once lost) the report of what happened."""

    kind: str
    name: str
    future: Any
    worker: str = ""
    host: str = ""
    worker_name: str = ""
    lost: str | None = None
    lost_at: float | None = None
    stopping: bool = False
    signals: dict[str, float] = field(default_factory=dict)
    reported: threading.Event = field(default_factory=threading.Event)


class PlacedAppProxy(AppProxy):
    """An AppProxy that knows where its app runs; ``lost`` holds the report once the monitor saw it go."""

    placed: Placed

    @property
    def lost(self) -> str | None:
        return self.placed.lost

    @property
    def worker(self) -> str:
        return self.placed.worker

    def terminate(self) -> None:
        self.placed.stopping = True          # an app ended on purpose is not reported as lost
        super().terminate()

    def wait_lost(self, timeout: float) -> str | None:
        """The loss report, waiting up to ``timeout`` for the monitor to write it (after an AppDied)."""
        self.placed.reported.wait(timeout)
        return self.placed.lost


def _client(scheduler: str | Any, security: Any = None) -> Any:
    """A Dask client (TLS from MUPIF_LITE_TLS_CA/_CERT/_KEY when ``security`` is not given)."""
    from distributed import Client
    if not isinstance(scheduler, str):
        return scheduler
    if security is None:
        from .security import dask_security_from_env
        security = dask_security_from_env()
    return Client(scheduler, security=security, timeout="10s", set_as_default=False)


class DaskPlacement:
    """Starts apps as Dask tasks and supervises them (what ``AppSet("dask")`` delegates to); the example of
    the module docstring needs a cluster (tests/distributed/test_placement.py starts one). Without a
    scheduler address it says what it needs:

    >>> os.environ.pop("MUPIF_LITE_CLUSTER", None) and None
    >>> DaskPlacement()
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: AppSet('dask'): give scheduler='tcp://HOST:8786' (or set MUPIF_LITE_CLUSTER)
    """

    def __init__(self, scheduler: str | Any | None = None, node: Node | None = None, security: Any = None,
                 on_lost: Callable[[Placed], None] | None = None, min_workers: int | None = None,
                 wait_workers_s: float = WAIT_WORKERS_S):
        scheduler = scheduler or os.environ.get("MUPIF_LITE_CLUSTER")
        if not scheduler:
            raise InvalidInput("AppSet('dask'): give scheduler='tcp://HOST:8786' (or set MUPIF_LITE_CLUSTER)")
        self.client = _client(scheduler, security)
        # workers that come up with the workflow (a compose file) must have joined before slots are counted
        want = int(min_workers if min_workers is not None else os.environ.get("MUPIF_LITE_CLUSTER_WORKERS", 1))
        try:
            self.client.wait_for_workers(want, timeout=wait_workers_s)
        except TimeoutError:
            self.client.close()
            raise AppNotFound(f"AppSet('dask'): fewer than {want} Dask workers joined {scheduler} within "
                              f"{wait_workers_s:g} s (MUPIF_LITE_CLUSTER_WORKERS / min_workers)") from None
        self.node = node or default_node()
        self.apps: dict[str, Placed] = {}
        self.on_lost = on_lost
        self._lost_lock = threading.Lock()
        self.monitor = PlacementMonitor(self)
        self._run_id = uuid.uuid4().hex[:8]

    # --- what the cluster offers -------------------------------------------------------------------------
    def workers(self) -> dict[str, dict]:
        return self.client.scheduler_info(n_workers=-1)["workers"]

    def offers(self) -> dict[str, tuple[str, ...]]:
        """Worker address -> the app kinds it offers (its ``mupif_offer`` heartbeat metric)."""
        return {addr: tuple(k for k in str(w.get("metrics", {}).get(OFFER_METRIC, "")).split(",") if k)
                for addr, w in self.workers().items()}

    def capacity(self, kind: str, resource: str | None = None) -> int:
        """How many apps of ``kind`` asking for one ``resource`` (default: the kind's name) fit the cluster."""
        resource = resource or kind
        infos = self.workers()
        return int(sum(infos[a].get("resources", {}).get(resource, 0) for a, k in self.offers().items() if kind in k))

    def candidates(self, kind: str, worker: str | None = None, host: str | None = None) -> list[str]:
        module_for(kind)
        offers = self.offers()
        chosen = [a for a, kinds in offers.items() if kind in kinds]
        if not chosen:
            raise AppNotFound(f"no Dask worker offers app kind {kind!r}; the workers offer: "
                              + ("; ".join(f"{a}: {','.join(k) or '-'}" for a, k in offers.items()) or "(no workers)"))
        if worker is not None:
            if worker not in offers:
                raise AppNotFound(f"AppSet.get(worker={worker!r}): no such worker; workers: {', '.join(offers)}")
            if worker not in chosen:
                raise AppNotFound(f"worker {worker} does not offer app kind {kind!r}; it offers: {','.join(offers[worker])}")
            chosen = [worker]
        if host is not None:
            infos = self.workers()
            chosen = [a for a in chosen if infos[a].get("host") == host or infos[a].get("name") == host]
            if not chosen:
                raise AppNotFound(f"AppSet.get(host={host!r}): no worker on that host offers {kind!r}")
        return chosen

    # --- apps --------------------------------------------------------------------------------------------
    def start(self, kind: str, name: str | None = None, args: list[str] | tuple[str, ...] = (),
              worker: str | None = None, host: str | None = None, resources: dict[str, float] | None = None,
              env: dict[str, str] | None = None, start_timeout: float = 120.0, **proxy_options: Any) -> PlacedAppProxy:
        name = name or f"{kind}-{self._run_id}-{len(self.apps)}"
        if name in self.apps:
            raise InvalidInput(f"AppSet.get: an app named {name!r} was already placed")
        targets = self.candidates(kind, worker, host)
        future = self.client.submit(serve_app, kind, name, self.node.namespace, [str(a) for a in args],
                                    list(self.node.endpoints), dict(env or {}), key=f"mupif-app-{name}-{self._run_id}",
                                    workers=targets, allow_other_workers=False, resources=resources, pure=False)
        placed = Placed(kind, name, future)
        self.apps[name] = placed
        try:
            self.node.wait_for_app(name, timeout=start_timeout, is_alive=lambda: not future.done())
        except (AppDied, AppNotFound) as exc:
            detail = self._ended_detail(placed) or (
                f" (its Dask task never started it on {', '.join(targets)}: every {resources} slot may be taken)"
                if resources and not future.done() else "")
            self.stop(placed)
            raise AppDied(f"{exc}{detail}") from None
        except BaseException:
            self.stop(placed)
            raise
        self._locate(placed)
        proxy = PlacedAppProxy(name, self.node, **proxy_options)
        proxy.placed = placed
        proxy.log_path = f"{placed.worker}:{name}.log (apps.log({name!r}))"
        self.monitor.watch(placed)
        return proxy

    def _locate(self, placed: Placed) -> None:
        key = placed.future.key
        for addr, keys in self.client.processing().items():
            if key in keys:
                info = self.workers().get(addr, {})
                placed.worker, placed.host, placed.worker_name = addr, str(info.get("host", "")), str(info.get("name", ""))
                return

    def _ended_detail(self, placed: Placed) -> str:
        if not placed.future.done():
            return ""
        try:
            out = placed.future.result(timeout=1)
        except Exception as exc:  # noqa: BLE001 - the worker's refusal (or its failure) is the message
            return f": the worker refused or failed: {type(exc).__name__}: {exc}"
        return f" (exit code {out['exit_code']} on {out['worker']}); log tail:\n{out['log_tail']}"

    def log(self, name: str, tail: int = 40) -> str:
        """The last ``tail`` lines of app ``name``'s log, read on its worker through Dask; when the worker
        does not answer within a second, the last tail it posted to the scheduler (marked so)."""
        placed = self.apps.get(name)
        if placed is None:
            raise InvalidInput(f"AppSet.log: no placed app {name!r}; placed: {', '.join(self.apps) or '-'}")
        reason = "worker unknown"
        if placed.worker:
            fut = self.client.submit(read_log, name, tail, workers=[placed.worker], allow_other_workers=False,
                                     pure=False)
            try:
                return fut.result(timeout=LOG_FETCH_TIMEOUT_S)
            except Exception as exc:  # noqa: BLE001 - an unreachable worker: fall back to the posted tail
                self.client.cancel([fut])
                reason = f"{type(exc).__name__}: {exc}" if str(exc) else f"no answer within {LOG_FETCH_TIMEOUT_S:g} s"
        events = self.client.get_events(LOG_TOPIC.format(name=name))
        if not events:
            return f"(no log of {name}: worker unreachable ({reason}) and none posted)"
        at, msg = events[-1]
        lines = msg["tail"].splitlines(keepends=True)[-tail:]
        return f"(worker unreachable ({reason}): the tail it posted when the log last changed, {time.time() - at:.1f} s ago)\n" + "".join(lines)

    def stop(self, placed: Placed, graceful: bool = True) -> None:
        placed.stopping = True
        if graceful and placed.lost is None and not placed.future.done():
            try:
                AppProxy(placed.name, self.node).with_timeout(3.0).terminate()
            except Exception:  # noqa: BLE001 - the app may be gone already; the cancel below stops it
                pass
        self.client.cancel([placed.future], force=True)

    def close(self) -> None:
        self.monitor.stop()
        placed = list(self.apps.values())
        for p in placed:
            self.stop(p)
        deadline = time.monotonic() + 10.0             # the apps leave the namespace (tasks see their cancel)
        names = {p.name for p in placed if p.lost is None}
        while names and time.monotonic() < deadline:
            names &= set(self.node.alive_apps(timeout=0.5))
            if names:
                time.sleep(0.1)
        self.apps.clear()
        self.client.close()

    # --- faults --------------------------------------------------------------------------------------------
    def mark_lost(self, placed: Placed, cause: str) -> None:
        with self._lost_lock:
            if placed.lost_at is not None or placed.stopping:
                return
            placed.lost_at = time.time()
        info = self.workers().get(placed.worker)
        beat = (f"Dask heartbeat: worker last seen {time.time() - info['last_seen']:.1f} s ago" if info
                else "Dask heartbeat: worker no longer in the cluster")
        try:
            placed.future.result(timeout=0.5)          # a process that died: its task returns its exit code
        except Exception:  # noqa: BLE001 - still running (frozen, cut off) or failed: said by the signals
            pass
        ended = self._ended_detail(placed).split("; log tail")[0] if placed.future.done() else ""
        report = (f"app {placed.name} ({placed.kind}) on Dask worker {placed.worker} (host {placed.host}, "
                  f"worker name {placed.worker_name}) lost: {cause}{ended}; {beat}; log tail:\n")
        placed.lost = report + self.log(placed.name, tail=20)
        placed.reported.set()
        log.warning("%s", placed.lost)
        try:
            self.client.cancel([placed.future], force=True)   # a copy rescheduled elsewhere never serves
        except Exception:  # noqa: BLE001
            pass
        if self.on_lost is not None:
            self.on_lost(placed)


class PlacementMonitor:
    """Liveliness tokens (Zenoh) and worker heartbeats (Dask) of the placed apps; see the module docstring."""

    def __init__(self, placement: DaskPlacement):
        self.placement = placement
        self._watched: dict[str, Placed] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        node = placement.node
        self._sub = node.session.liveliness().declare_subscriber(f"{node.namespace}/app/*/alive", self._on_token)
        self._thread = threading.Thread(target=self._poll, name="mupif-placement-monitor", daemon=True)
        self._thread.start()

    def watch(self, placed: Placed) -> None:
        with self._lock:
            self._watched[placed.name] = placed

    def _on_token(self, sample: Any) -> None:
        import zenoh
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        name = str(sample.key_expr).split("/")[-2]
        with self._lock:
            placed = self._watched.get(name)
        if placed is not None and placed.lost_at is None and not placed.stopping:
            placed.signals.setdefault("liveliness", time.time())
            # the report asks the scheduler and the worker: not on Zenoh's callback thread
            threading.Thread(target=self.placement.mark_lost, daemon=True,
                             args=(placed, "its Zenoh liveliness token was deleted (the process died, froze "
                                           "or its host is unreachable: Zenoh lease)")).start()

    def _poll(self) -> None:
        while not self._stop.wait(MONITOR_PERIOD_S):
            with self._lock:
                watched = [p for p in self._watched.values() if p.lost_at is None and not p.stopping]
            if not watched:
                continue
            try:
                infos = self.placement.workers()
            except Exception:  # noqa: BLE001 - scheduler busy or closing: next round
                continue
            now = time.time()
            for p in watched:
                info = infos.get(p.worker)
                if info is None or now - info["last_seen"] > HEARTBEAT_LOST_S:
                    p.signals.setdefault("heartbeat", now)
                    cause = ("its Dask worker left the cluster" if info is None else
                             f"its Dask worker missed heartbeats for {now - info['last_seen']:.1f} s")
                    self.placement.mark_lost(p, cause)
                elif p.future.done():
                    p.signals.setdefault("exited", now)
                    self.placement.mark_lost(p, "its process exited")

    def stop(self) -> None:
        self._stop.set()
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001
            pass
        self._thread.join(timeout=2.0)
