"""Zenoh transport: one session per process, apps served under key expressions, proxies that call them.

Keys, all under one namespace ``ns`` (default ``mupif``)::

    {ns}/app/{name}/rpc     queryable: one request -> one reply (codec messages)
    {ns}/app/{name}/alive   liveliness token of a serving app

Topology (DESIGN.md): multicast scouting is off and endpoints are explicit. Locally, the workflow
process (or ``mupif-lite router``) opens a *router* session on 127.0.0.1 and apps connect to it as
*clients*. Across hosts, apps and workflows connect to a router reachable by all
(``MUPIF_LITE_CONNECT=tcp/host:port``).

Requests are ``{"method", "args", "kwargs", "meshes"}`` (``meshes``: hashes the caller holds, so a
reply refers to them instead of resending); replies are ``{"ok": value}`` or ``{"error": {"type",
"message", "traceback"}}``. Calls without arguments or with plain JSON arguments, and replies whose
value is None, a bool, an int or a float, travel as frames (:mod:`mupif_lite.frames`), calls and replies
with arrays, Fields, time steps and batches as call frames (:mod:`mupif_lite.call_frames`), instead of codec
messages. A get with zero replies means the app is gone: :class:`AppDied`.
"""
from __future__ import annotations

import atexit
import builtins
import math
import os
import threading
import time
import traceback
import weakref
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

import numpy as np
import zenoh

from . import errors as _errors
from .codec import CodecError, decode, encode
from .errors import AppDied, AppNotFound, CallTimeout, RemoteError
from .call_frames import OK_MAGIC, call_frame, parse_reply
from .frames import CALL_METHODS, VALUE_MAGIC, args_request_frame, decode_value, request_frame
from .mesh import Mesh
from .proxy_api import ApplicationCalls, batch_entries, batch_results, unsendable_argument
from .shm import SHM_TOKEN, ShmArena, ShmMaps, ShmSenderDied, ShmUnavailable, remove_own_segments
from .transport_config import (DEFAULT_NAMESPACE, LOCAL_ZENOH_RUNTIME, SHM_PAYLOAD_MIN, SHM_POOL_BYTES,  # noqa: F401
                               SHM_REPLY_MIN, TransportConfig, alive_key, config_from_env, free_tcp_port,
                               namespace_from_env, rpc_key, zenoh_overrides)

DEFAULT_TIMEOUT_S = 3600.0          # a solveStep may legitimately take long
QUICK_TIMEOUT_S = 60.0              # metadata, properties: fail fast when something hangs
QUICK_METHODS = ("getMetadata", "getCriticalTimeStep", "ping")
_BLOCK = zenoh.CongestionControl.BLOCK
_NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE
MAX_QUERIERS = 8  # per proxy: one per distinct call timeout
REPLY_PICKUP_S = 60.0  # a reply chunk not picked up by then is taken back: its caller stopped waiting
CLOSE_JOIN_S = 2.0     # how long Node.close waits for each serving thread (a call still running is not waited for)


class Node:
    """This process's Zenoh session (open once, shared by every server and proxy in the process)."""

    def __init__(self, config: TransportConfig, namespace: str | None = None):
        self.config = config
        self.namespace = namespace or namespace_from_env()
        try:
            self.session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as exc:
            where = ", ".join(config.connect or config.listen) or "(no endpoint)"
            hint = ("; if the router requires authentication, give MUPIF_LITE_USER + MUPIF_LITE_PASSWORD_FILE "
                    "and/or MUPIF_LITE_TLS_CA (+ _CERT/_KEY for mutual TLS), or the matching options"
                    if config.connect and config.mode == "client" else "")
            raise AppNotFound(f"cannot open a Zenoh {config.mode} session on {where}: {exc}{hint}") from None
        self._closed = False
        self.serving_threads: list[threading.Thread] = []  # of the servers on this node (server.Server)
        _open_nodes.add(self)
        self._arena: ShmArena | None = None
        self._arena_lock = threading.Lock()
        # Zenoh 1.10.2 gives a key expression one id per session: a querier declared while another thread's
        # declaration of the same key is under way can send its first query with that id before the session's
        # router knows it ("Route query with unknown scope", the query ends with no reply: AppDied), so queriers
        # are declared one at a time (AppProxy._send; bench/reply_loss.py)
        self.querier_lock = threading.Lock()
        self.shm_maps = ShmMaps()
        self.shm_enabled = bool(config.shm_pool_bytes) and bool(SHM_TOKEN)
        self.shm_fallbacks = 0  # large payloads sent inline because the arena was full
        self.shm_payload_min = SHM_PAYLOAD_MIN  # smaller request buffers travel inline
        self.shm_reply_min = SHM_REPLY_MIN      # smaller reply buffers travel inline

    @property
    def shm_sent(self) -> int:
        """Messages whose buffers this process sent through shared memory."""
        return self._arena.sent if self._arena is not None else 0

    @property
    def shm_received(self) -> int:
        """Messages whose buffers this process received through shared memory (decoded without a copy)."""
        return self.shm_maps.received

    def shm_in_use(self) -> int:
        """Bytes of this process's arena still held by receivers."""
        return self._arena.in_use() if self._arena is not None else 0

    def shm_alloc(self, expires_s: float | None = None, refs: list | None = None, deferred: bool = False,
                  min_bytes: int | None = None):
        """The ``shm`` argument of :func:`codec.encode`: a chunk of this process's arena for payloads of
        at least ``min_bytes`` (default ``shm_payload_min``) bytes (smaller ones are cheaper inline); ``refs`` collects the chunks
        handed out, so a caller can take them back when the receiver never picks them up; ``deferred``:
        for :func:`codec.encode_deferred` (the message goes out before the payload is copied)."""
        if not self.shm_enabled:
            return None

        def alloc(nbytes: int):
            if nbytes < (self.shm_payload_min if min_bytes is None else min_bytes):
                return None
            chunk = self.shm_arena().alloc(nbytes, expires_s, deferred)
            if chunk is None:
                self.shm_fallbacks += 1
            elif refs is not None:
                refs.append(chunk[0])
            return chunk
        return alloc

    def shm_arena(self) -> ShmArena | None:
        """This process's arena (made on first use), None without shared memory."""
        if not self.shm_enabled:
            return None
        with self._arena_lock:
            if self._arena is None:
                self._arena = ShmArena(self.config.shm_pool_bytes)
            return self._arena

    def shm_lend(self, expires_s: float | None = None, refs: list | None = None) -> Callable[[Any], dict | None] | None:
        """The ``lend`` argument of :func:`codec.encode_deferred`: published output arrays of at least
        ``shm_reply_min`` bytes go by reference (smaller ones travel inline in the reply frame anyway); ``refs``
        collects the tickets handed out, as in :meth:`shm_alloc` (:meth:`shm_abandon` takes them back)."""
        if not self.shm_enabled:
            return None

        def lend(a: Any) -> dict | None:
            arena = self._arena
            if arena is None or a.nbytes < self.shm_reply_min:
                return None
            ref = arena.lend(a, expires_s)
            if ref is not None and refs is not None:
                refs.append(ref)
            return ref
        return lend

    def output_array(self, shape: Any, dtype: Any) -> Any:
        """An array in this process's arena (:meth:`ShmArena.output_array`); None without one, when it is full,
        or for arrays under ``shm_reply_min`` bytes (replies inline anyway: they would only take arena space)."""
        dtype = np.dtype(dtype)
        nbytes = math.prod((shape,) if isinstance(shape, (int, np.integer)) else shape) * dtype.itemsize
        arena = self.shm_arena() if nbytes >= self.shm_reply_min else None
        return arena.output_array(shape, dtype) if arena is not None else None

    def publish(self, a: Any) -> Any:
        """Read-only for good, and lendable if it is an output array (:meth:`ShmArena.publish`)."""
        if self._arena is None:
            a.flags.writeable = False
            return a
        return self._arena.publish(a)

    def shm_abandon(self, refs: list) -> None:
        """Take back the chunks and tickets ``refs`` names that no receiver picked up (their message was not sent,
        or its receiver is gone); those picked up stay with their holders."""
        if self._arena is not None:
            for ref in refs:
                self._arena.abandon(ref)

    @property
    def endpoints(self) -> list[str]:
        return list(self.config.listen or self.config.connect)

    def alive_apps(self, timeout: float = 1.0) -> list[str]:
        """Names of the apps whose liveliness token is visible in the namespace."""
        names = []
        for reply in self.session.liveliness().get(f"{self.namespace}/app/*/alive", timeout=timeout):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).split("/")[-2])
        return sorted(set(names))

    def all_apps(self, timeout: float = 1.0) -> list[str]:
        """``namespace/name`` of every live app the router knows, in any namespace."""
        found = []
        for reply in self.session.liveliness().get("**/app/*/alive", timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                found.append(f"{'/'.join(parts[:-3])}/{parts[-2]}")
        return sorted(set(found))

    def wait_for_app(self, name: str, timeout: float, is_alive: Callable[[], bool] | None = None) -> None:
        """Block until ``name``'s liveliness token appears; ``is_alive`` lets a launcher stop early."""
        seen = threading.Event()
        key = alive_key(self.namespace, name)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.set()
        sub = self.session.liveliness().declare_subscriber(key, on_sample, history=True)
        try:
            deadline = time.monotonic() + timeout
            while not seen.wait(0.05):
                if is_alive is not None and not is_alive():
                    raise AppDied(f"app {name!r} exited before it started serving")
                if time.monotonic() > deadline:
                    raise AppNotFound(f"app {name!r} did not appear in namespace {self.namespace!r} within {timeout:.1f} s")
        finally:
            sub.undeclare()

    def close(self) -> None:
        """Close the session, then wait for the serving threads of this node's servers (closing the session ends
        their wait for a query). A process must not exit with a serving thread inside Zenoh: at interpreter exit a
        daemon thread coming back from Zenoh is ended by a forced unwind through Zenoh's frames, which aborts the
        process with glibc's "FATAL: exception not rethrown" (SIGABRT); nodes still open at exit are closed first."""
        if not self._closed:
            self._closed = True
            try:
                self.session.close()
                me = threading.current_thread()
                for thread in self.serving_threads:
                    if thread is not me:
                        thread.join(CLOSE_JOIN_S)
            finally:
                if self._arena is not None:
                    self._arena.close()
                remove_own_segments()


_open_nodes: "weakref.WeakSet[Node]" = weakref.WeakSet()


@atexit.register
def _close_open_nodes() -> None:
    """At exit (daemon threads still run then), close the nodes nobody closed: their serving threads end first."""
    for node in list(_open_nodes):
        try:
            node.close()
        except Exception:  # exiting anyway
            pass


_pool: ThreadPoolExecutor | None = None


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _node_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=int(os.environ.get("MUPIF_LITE_CALL_THREADS", 64)),
                                       thread_name_prefix="mupif-call")
        return _pool


_node: Node | None = None
_node_lock = threading.Lock()


def default_node() -> Node:
    """The process's node. With ``MUPIF_LITE_CONNECT`` set it is a client of that router; otherwise this
    process becomes the local router on 127.0.0.1 (the default for a workflow on one machine)."""
    global _node
    with _node_lock:
        if _node is None:
            cfg = config_from_env(default_mode="client")
            if not cfg.connect and not cfg.listen:
                cfg = TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"])
                os.environ.setdefault("ZENOH_RUNTIME", LOCAL_ZENOH_RUNTIME)  # before the first session starts them
            _node = Node(cfg)
        return _node


def set_default_node(node: Node | None) -> None:
    global _node
    with _node_lock:
        _node = node


def close_default_node() -> None:
    global _node
    with _node_lock:
        if _node is not None:
            _node.close()
            _node = None


# --- errors across the wire ----------------------------------------------------------------------------
def error_payload(exc: BaseException) -> dict[str, Any]:
    return {"type": type(exc).__name__, "message": str(exc),
            "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))}


_KNOWN_ERRORS: dict[str, type[BaseException]] = {
    name: obj for name, obj in vars(_errors).items() if isinstance(obj, type) and issubclass(obj, Exception)}
_UNBUILDABLE = ("UnicodeDecodeError", "UnicodeEncodeError", "UnicodeTranslateError")  # need more than a message
_BUILTIN_ERRORS = {name: obj for name, obj in vars(builtins).items()
                   if isinstance(obj, type) and issubclass(obj, Exception) and name not in _UNBUILDABLE}


def rebuild_error(err: dict[str, Any]) -> BaseException:
    """The caller-side exception for a remote one: same class when it is ours or a builtin."""
    type_name = str(err.get("type", "RemoteError"))
    message = str(err.get("message", ""))
    tb = str(err.get("traceback", ""))
    cls = _KNOWN_ERRORS.get(type_name) or _BUILTIN_ERRORS.get(type_name)
    exc: BaseException
    if cls is None or cls is RemoteError:
        exc = RemoteError(type_name, message, tb)
    else:
        try:
            exc = cls(message)
        except Exception:
            exc = RemoteError(type_name, message, tb)
    exc.remote_traceback = tb  # type: ignore[attr-defined]
    return exc


# --- proxy -------------------------------------------------------------------------------------------
def _ok_value(reply: dict[str, Any]) -> Any:
    """The value of a decoded reply, or its error raised as the caller-side exception."""
    if "error" in reply:
        raise rebuild_error(reply["error"])
    return reply["ok"]


class AppProxy(ApplicationCalls):
    """A remote Application with exactly the Application API.

    ``timeout`` is the default per call; ``timeouts`` overrides it per method; :meth:`with_timeout`
    returns a view whose every call uses another one.
    """

    def __init__(self, name: str, node: Node | None = None, timeout: float = DEFAULT_TIMEOUT_S,
                 timeouts: dict[str, float] | None = None, log_path: str | None = None):
        self.name = name
        self.node = node or default_node()
        self.key = rpc_key(self.node.namespace, name)
        self.timeout = timeout
        self.timeouts = {m: min(QUICK_TIMEOUT_S, timeout) for m in QUICK_METHODS}
        self.timeouts.update(timeouts or {})
        self.log_path = log_path
        self._mesh_cache: dict[str, Mesh] = {}     # meshes received from the app
        self._app_has: set[str] = set()            # mesh hashes the app is known to hold
        self._shm_ok = True                        # False once the app said it cannot open our segments
        self._frames: dict[str, bytes] = {}        # request frames of argument-free calls, by method
        self._token = SHM_TOKEN if self.node.shm_enabled else ""
        self._queriers: dict[float, zenoh.Querier] = {}  # by timeout

    def _invoke(self, method: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        if args or kwargs:
            return self.call(method, *args, kwargs=kwargs)
        # the tiny call without call()'s argument handling (one Python frame fewer)
        frame = self._frames.get(method) or self._argument_free_frame(method)
        return self._reply_value(self._get(frame, method, self.timeouts.get(method, self.timeout)), method)

    def ping(self) -> float:
        return self.call("ping")

    def _run_batch(self, entries: list[list]) -> list[Any]:
        return self.call("batch", entries)

    def call_async(self, method: str, *args: Any, **kwargs: Any) -> Future:
        """Start a call and return a Future: how a workflow drives many apps (an RVE farm) at once."""
        return _executor().submit(self._bound(method), *args, **kwargs)

    # plumbing ---------------------------------------------------------------------------------------
    def with_timeout(self, seconds: float) -> "AppProxy":
        view = object.__new__(AppProxy)
        view.__dict__.update(self.__dict__)
        view.timeout = seconds
        view.timeouts = {}
        return view

    def call(self, method: str, *args: Any, kwargs: dict[str, Any] | None = None, timeout: float | None = None) -> Any:
        timeout = timeout if timeout is not None else self.timeouts.get(method, self.timeout)
        if not args and not kwargs:
            frame = self._frames.get(method) or self._argument_free_frame(method)
        else:  # plain arguments (names, times, numbers): a frame with their JSON, no codec walk
            frame = args_request_frame(method, self._token, list(args), kwargs or {}, list(self._mesh_cache))
        if frame is not None:
            return self._reply_value(self._get(frame, method, timeout), method)
        return self._call_with_objects(method, args, kwargs or {}, timeout)

    def _argument_free_frame(self, method: str) -> bytes | None:
        """The request frame of ``method()``, built once; None for a name the API does not have (its codec
        request gets the app's error)."""
        if method not in CALL_METHODS:
            return None
        frame = self._frames[method] = request_frame(method, self._token)
        return frame

    def start(self, method: str, *args: Any) -> "PendingCall":
        """Send ``method(*args)`` (an API method or ``batch``) now, packed and sent on this thread, and return at
        once; its ``result()`` waits for the reply and gives the call's result or raises its error, as the call
        would. Unlike :meth:`call_async` no worker thread takes the GIL, so the caller's own work runs while the
        app computes."""
        if method == "batch":
            entries = batch_entries(args[0])
            return PendingCall(self, "batch", (entries,), {}, self.timeouts.get("batch", self.timeout),
                               lambda results: batch_results(entries, results))
        self._bound(method)
        return PendingCall(self, method, args, {}, self.timeouts.get(method, self.timeout))

    def _call_with_objects(self, method: str, args: tuple, kwargs: dict[str, Any], timeout: float) -> Any:
        """A request with arrays or objects (fields, time steps, batches of them): a call frame
        (:mod:`mupif_lite.call_frames`), or the codec for what a frame does not carry (a mesh the app does not
        hold yet); shared memory for large arrays, and a resend when the app cannot open our segments or has
        lost a mesh (:class:`PendingCall`)."""
        return PendingCall(self, method, args, kwargs, timeout).result()

    def _reply_value(self, got: bytes, method: str) -> Any:
        magic = got[:4]
        if magic == VALUE_MAGIC:  # None, bool, int, float: no codec
            return decode_value(got)
        if magic == OK_MAGIC:  # arrays, fields, lists of them inline: no codec
            try:
                return parse_reply(got, self._mesh_cache)
            except CodecError as exc:
                raise CodecError(f"{self.name}.{method}: malformed reply: {exc}") from None
        return _ok_value(self._decode_reply(got, method))

    def _get(self, payload: bytes, method: str, timeout: float) -> bytes:
        return self._receive(self._send(payload, timeout), method, timeout)

    def _send(self, payload: bytes, timeout: float) -> Any:
        """Send a request; returns the handler its reply arrives on (:meth:`_receive`)."""
        querier = self._queriers.get(timeout)
        if querier is None and len(self._queriers) < MAX_QUERIERS:
            with self.node.querier_lock:  # one per timeout, none dropped mid-query; one declaration at a time
                querier = self._queriers.get(timeout) or self.node.session.declare_querier(
                    self.key, timeout=timeout, congestion_control=_BLOCK, consolidation=_NO_CONSOLIDATION)
                self._queriers[timeout] = querier
        if querier is not None:  # key and options resolved once (~3k fewer instructions per get, callgrind)
            return querier.get(payload=payload)
        # a caller passing ever new timeouts. No lock: a get of a string key sends the whole key (wire scope 0), never
        # a declared id, so the race above cannot lose its reply (bench.reply_loss --first-calls 200 with every call
        # here: 0 of 24 000 lost at load 2-3.7; queriers without the lock in the same minutes: 9 of 24 000)
        return self.node.session.get(self.key, payload=payload, timeout=timeout, congestion_control=_BLOCK,
                                     consolidation=_NO_CONSOLIDATION)

    def _receive(self, replies: Any, method: str, timeout: float) -> bytes:
        try:
            first = replies.recv()  # one app answers: no need to wait for the query's final message
        except zenoh.ZError:  # the query ended with no reply
            raise AppDied(f"{self.name}.{method}: the app is gone (no reply from {self.key}){self._log_hint()}") from None
        ok = first.ok
        if ok is None:
            text = first.err.payload.to_bytes().decode("utf-8", "replace")
            if "timeout" in text.lower():
                raise CallTimeout(f"{self.name}.{method}: no reply within {timeout:g} s (the app may still be computing)")
            raise AppDied(f"{self.name}.{method}: transport error: {text}{self._log_hint()}")
        return ok.payload.to_bytes()

    def _decode_reply(self, got: bytes, method: str) -> dict[str, Any]:
        try:
            reply = decode(got, mesh_cache=self._mesh_cache, shm=self.node.shm_maps.resolve)
        except ShmSenderDied as exc:  # it replied, then died while copying the reply's payload
            raise AppDied(f"{self.name}.{method}: the app died while sending its reply ({exc}){self._log_hint()}") from None
        except CodecError as exc:
            raise CodecError(f"{self.name}.{method}: malformed reply: {exc}") from None
        if type(reply) is not dict or len(reply) != 1 or not ("ok" in reply or "error" in reply):
            raise CodecError(f"{self.name}.{method}: reply must be {{ok}} or {{error}}")
        return reply

    def _log_hint(self) -> str:
        return f"; see its log {self.log_path}" if self.log_path else ""

    def __repr__(self) -> str:
        return f"AppProxy({self.name!r} at {self.key})"


class PendingCall:
    """A request with objects sent to an app and not yet answered (:meth:`AppProxy.start`, and every such call of
    :meth:`AppProxy.call`): ``result()`` receives and decodes the reply, resending (at most twice) when the app
    cannot open our shared-memory segments or has lost a mesh.

    >>> from mupif_lite.echo_app import EchoApp
    >>> from mupif_lite.server import serve
    >>> node = Node(TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    >>> app = EchoApp(); app.initialize(rows=2)
    >>> server = serve(app, "echo-doc", node)
    >>> proxy = connect("echo-doc", node)
    >>> pending = proxy.start("batch", [("getProperty", "kinetic_energy", 0.0), ("getField", "displacement", 0.0)])
    >>> energy, field = pending.result()         # the caller's own work would run before this line
    >>> energy.value, field.values.shape
    (55.0, (2, 3))
    >>> server.close(); node.close()
    """

    def __init__(self, proxy: AppProxy, method: str, args: tuple, kwargs: dict[str, Any], timeout: float,
                 finish: Callable[[Any], Any] | None = None):
        self.proxy, self.method, self.timeout, self.finish = proxy, method, timeout, finish
        self.meshes = list(proxy._mesh_cache)
        self.request = {"method": method, "args": list(args), "kwargs": kwargs, "meshes": self.meshes}
        if proxy._token:
            self.request["shm"] = proxy._token  # the app may reply through shared memory when it has the same token
        self.sent: set[str] = set()
        self._send()

    def _send(self) -> None:
        p, request = self.proxy, self.request
        self.refs: list = []
        shm = p.node.shm_alloc(refs=self.refs) if p._shm_ok else None  # arrays travel only in arguments
        payload = call_frame(self.method, p._token, request["args"], request["kwargs"], self.meshes, p._app_has, shm)
        if payload is None:
            try:
                payload = encode(request, known_meshes=p._app_has, shm=shm, sent_meshes=self.sent)
            except CodecError as exc:  # nothing was sent
                p.node.shm_abandon(self.refs)
                where = unsendable_argument(self.method, request["args"], request["kwargs"])
                where = f"{where}: " if where else ""
                raise CodecError(f"{p.name}.{self.method}: {where}cannot be sent: {exc}") from None
        try:
            self.replies = p._send(payload, self.timeout)
        except BaseException:  # not sent: its chunk (which has no pick-up deadline) would be held for good
            p.node.shm_abandon(self.refs)
            raise

    def result(self) -> Any:
        p, method = self.proxy, self.method
        for attempt in range(3):
            if attempt:
                self._send()
            try:
                got = p._receive(self.replies, method, self.timeout)
            except AppDied:
                p.node.shm_abandon(self.refs)
                raise
            if got[:4] == VALUE_MAGIC or got[:4] == OK_MAGIC:
                break
            reply = p._decode_reply(got, method)
            error_type = reply["error"].get("type") if "error" in reply else None
            if error_type == ShmUnavailable.__name__ and p._shm_ok:
                p.node.shm_abandon(self.refs)
                p._shm_ok = False  # the app cannot open our segments (another host or container)
                continue
            if error_type == "MeshMissing" and p._app_has:
                p._app_has.clear()  # the app lost its cache (restarted): resend meshes in full
                continue
            break
        p._app_has.update(self.sent)  # meshes travel only in arguments (those sent by reference it has already)
        # the reply is decoded once: a second decode of a shared-memory reply would claim its chunk again
        value = _ok_value(reply) if got[:4] != VALUE_MAGIC and got[:4] != OK_MAGIC else p._reply_value(got, method)
        return value if self.finish is None else self.finish(value)


def connect(name: str, node: Node | None = None, wait: float = 10.0, **proxy_options: Any) -> AppProxy:
    """A proxy to the app ``name``; waits up to ``wait`` seconds for it to appear."""
    node = node or default_node()
    node.wait_for_app(name, timeout=wait)
    return AppProxy(name, node, **proxy_options)
