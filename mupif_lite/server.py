"""Serving an Application over Zenoh, and the process entry every app kind uses (:func:`app_main`).

Queries wait in Zenoh's FIFO; one serving thread decodes, dispatches and replies one at a time, so an
app never sees two calls at once. After each reply the thread calls the app's ``work_ahead``: work the
next call will need (an explicit FEM step's product with K), done while the reply travels and the caller
works; the next query waits in the FIFO meanwhile.
A malformed request gets an error reply and the server keeps serving; only ``terminate`` (or SIGTERM /
SIGINT) stops it.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from typing import Any, Callable

import zenoh

from .api import Application, Metadata
from .call_frames import CALL_MAGIC, parse_call, reply_frame
from .codec import CodecError, MeshMissing, decode, encode, encode_deferred
from .errors import InvalidInput, MupifError
from .frames import (ARGS_MAGIC, CALL_METHODS, REQUEST_MAGIC, encode_value, parse_args_request, parse_request,
                     request_frame)
from .mesh import Mesh
from .proxy_api import API_METHODS, CONTROL_METHODS
from .security import Credentials
from .security import add_options as add_credential_options
from .shm import SHM_TOKEN
from .transport import (DEFAULT_NAMESPACE, REPLY_PICKUP_S, Node, TransportConfig, alive_key, config_from_env,
                        error_payload, rpc_key)

log = logging.getLogger("mupif_lite.server")
MESH_CACHE_SIZE = 32
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
_METHODS = frozenset(API_METHODS + CONTROL_METHODS)
_API = frozenset(API_METHODS)
_NO_MESHES: frozenset[str] = frozenset()
_REQUEST_KEYS = ({"method", "args", "kwargs", "meshes"}, {"method", "args", "kwargs", "meshes", "shm"})


class _MeshCache(OrderedDict):
    """Meshes received from callers, by content hash, oldest dropped first."""

    def __setitem__(self, key: str, value: Mesh) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > MESH_CACHE_SIZE:
            self.popitem(last=False)


class Server:
    def __init__(self, app: Application, name: str, node: Node):
        """Serve ``app`` at once: queries wait in Zenoh's own FIFO and one serving thread takes them in
        order, so no Python runs on Zenoh's threads and a long solveStep holds none of them; the main
        thread stays free for signals. Tiny-call latency is the same as answering from Zenoh's callback
        thread within noise (three interleaved runs: 354/355, 408/385, 316/326 us)."""
        self.app = app
        self.name = name
        self.node = node
        self.key = rpc_key(node.namespace, name)
        self.mesh_cache: _MeshCache = _MeshCache()
        self._stop = threading.Event()
        self.calls = 0
        # the request frames of every argument-free call, from callers with and without our shm token
        self._known_frames = {request_frame(m, token): (m, bool(token) and node.shm_enabled)
                              for m in CALL_METHODS for token in {"", SHM_TOKEN}}
        self._known_frame_max = max(map(len, self._known_frames))   # longer requests carry arguments
        if node.shm_enabled and hasattr(app, "use_output_arrays"):
            app.use_output_arrays(node)
        self._queryable = node.session.declare_queryable(self.key)
        self._token = node.session.liveliness().declare_token(alive_key(node.namespace, name))
        self._thread = threading.Thread(target=self._serve_queries, name=f"serve-{name}", daemon=True)
        node.serving_threads.append(self._thread)  # the node waits for it when it closes
        self._thread.start()
        log.info("serving %s on %s", type(app).__name__, self.key)

    def _serve_queries(self) -> None:
        recv, stopped, handle = self._queryable.recv, self._stop.is_set, self.handle
        while not stopped():
            try:
                query = recv()
            except Exception:  # the queryable was undeclared or the session closed
                break
            try:
                handle(query)
            except Exception:  # handle answers every failure of a call itself: this is a bug, not a reason to stop
                log.exception("serving a query failed")

    def serve_forever(self) -> None:
        """Block until ``terminate`` or :meth:`stop` (the serving thread does the work)."""
        while not self._stop.wait(0.2):
            pass

    def serve_in_thread(self) -> threading.Thread:
        return self._thread

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        """Stop serving: the queryable and the liveliness token are undeclared. The serving thread ends once its
        wait for a query does, which undeclaring the queryable does not always end: closing the node does, and
        :meth:`Node.close <mupif_lite.transport.Node.close>` waits for the thread."""
        self._stop.set()
        for entity in (self._token, self._queryable):
            try:
                entity.undeclare()
            except Exception:  # the session may already be closed
                pass

    def handle(self, query: zenoh.Query) -> None:
        self.calls += 1
        method = "?"
        fill = None
        sent, unsent = False, None  # the reply went out; the exception that kept it in
        refs: list = []  # the reply's shared-memory chunk and lent tickets
        try:
            try:
                payload = query.payload
                if payload is None:
                    raise CodecError("empty request (expected a codec message with method, args, kwargs, meshes)")
                data = payload.to_bytes()
                # a call without arguments: no codec on the way in (looked up only when short: hashing a
                # request with inline arrays would read all of its bytes)
                framed = self._known_frames.get(data) if len(data) <= self._known_frame_max else None
                if framed is not None:
                    method, reply_shm = framed
                    args, kwargs, caller_meshes = (), {}, _NO_MESHES
                elif data[:4] == ARGS_MAGIC:  # plain arguments: their JSON, no codec walk
                    method, token, args, kwargs, meshes = parse_args_request(data)
                    caller_meshes, reply_shm = set(meshes), token == SHM_TOKEN and self.node.shm_enabled
                elif data[:4] == CALL_MAGIC:  # arrays, fields, batches: struct-packed, no codec walk
                    method, token, args, kwargs, meshes = parse_call(data, self.mesh_cache, self.node.shm_maps.resolve)
                    caller_meshes, reply_shm = set(meshes), token == SHM_TOKEN and self.node.shm_enabled
                elif data[:4] == REQUEST_MAGIC:
                    method, token = parse_request(data)  # CodecError for a malformed frame
                    args, kwargs, caller_meshes, reply_shm = (), {}, _NO_MESHES, False  # a token not ours
                else:
                    method, args, kwargs, caller_meshes, reply_shm = self._parse(data)
                result = self._dispatch(method, args, kwargs)
                out, fill = self._encode_result(method, result, caller_meshes, reply_shm, refs)
            except MeshMissing as exc:
                out = encode({"error": {"type": "MeshMissing", "message": str(exc), "traceback": ""}})
            except Exception as exc:
                level = logging.INFO if isinstance(exc, (InvalidInput, CodecError)) else logging.WARNING
                log.log(level, "%s failed: %s: %s", method, type(exc).__name__, exc)
                out = encode({"error": error_payload(exc)})
            try:
                self._send_reply(query, out, fill is not None)
                sent = True
            except Exception as exc:  # Zenoh refused it
                unsent = exc
        finally:
            if fill is not None:
                try:
                    fill()  # marks the chunk failed when the copy fails: a receiver waiting on it gets a CodecError
                except Exception as exc:
                    log.warning("%s: copying the reply's payload into shared memory failed: %s: %s", method,
                                type(exc).__name__, exc)
                    sent = False
            if not sent:  # chunks and tickets no receiver will pick up: back now, not at their deadline
                self.node.shm_abandon(refs)
            if unsent is not None:  # after the abandon: the caller who reads this finds the arena whole
                self._reply_unsent(query, out, method, unsent)
            query.drop()
        if method == "terminate":
            self._stop.set()
            return
        try:                          # the reply is out: what the next call needs, while the caller works
            self.app.work_ahead()
        except Exception as exc:      # the next call does it itself (work ahead only moves work earlier)
            log.warning("work ahead after %s failed: %s: %s", method, type(exc).__name__, exc)

    def _encode_result(self, method: str, result: Any, caller_meshes: set[str] | frozenset[str],
                       reply_shm: bool, refs: list) -> tuple[bytes, Callable[[], None] | None]:
        """The reply ``{"ok": result}`` and the fill of its shared-memory chunk (None: nothing to copy); ``refs``
        collects the chunk and the tickets of lent output arrays. A CodecError names the method whose result
        cannot be sent; the chunk and tickets are back in the arena by then."""
        out = encode_value(result)  # None, bool, int, float: a reply frame, no codec on the way out
        if out is None:  # arrays inline (below the shared-memory size when the caller can read ours)
            out = reply_frame(result, caller_meshes, self.node.shm_reply_min if reply_shm else None)
        if out is not None:
            return out, None
        node = self.node
        try:  # a large payload is copied into shared memory after the reply is sent,
            # while it travels and the caller decodes its header (the caller waits for the copy);
            # published output arrays go by reference, no copy
            return encode_deferred({"ok": result}, known_meshes=caller_meshes,
                                   shm=node.shm_alloc(REPLY_PICKUP_S, refs, deferred=True, min_bytes=node.shm_reply_min)
                                   if reply_shm else None,
                                   lend=node.shm_lend(REPLY_PICKUP_S, refs) if reply_shm else None)
        except Exception as exc:
            node.shm_abandon(refs)
            refs.clear()
            detail = str(exc) if isinstance(exc, CodecError) else f"{type(exc).__name__}: {exc}"
            raise CodecError(f"{self.name}: the result of {method} cannot be sent: {detail}") from None

    @staticmethod
    def _send_reply(query: zenoh.Query, out: bytes, deferred: bool) -> None:
        if not deferred:  # replies inherit the query's congestion control
            query.reply(query.key_expr, out)
        else:  # its payload is still to be copied: out at once (express: batching held it until the copy was done)
            query.reply(query.key_expr, out, express=True)

    def _reply_unsent(self, query: zenoh.Query, out: bytes, method: str, exc: Exception) -> None:
        """The error reply for a reply Zenoh refused: without it the caller would see no reply at all, as from a
        dead app."""
        log.warning("%s: the reply could not be sent: %s: %s", method, type(exc).__name__, exc)
        error = CodecError(f"{self.name}: the reply to {method} ({len(out)} bytes) could not be sent: "
                           f"{type(exc).__name__}: {exc}")
        try:
            query.reply(query.key_expr, encode({"error": error_payload(error)}))
        except Exception:  # the session is closing: nothing reaches the caller any more
            pass

    def _parse(self, data: bytes) -> tuple[str, list, dict, set[str], bool]:
        req = decode(data, mesh_cache=self.mesh_cache, shm=self.node.shm_maps.resolve)
        if type(req) is not dict or req.keys() not in _REQUEST_KEYS:
            raise CodecError("request must be {method, args, kwargs, meshes[, shm]}")
        method, args, kwargs, meshes = req["method"], req["args"], req["kwargs"], req["meshes"]
        if type(method) is not str or type(args) is not list or type(kwargs) is not dict \
                or type(meshes) is not list or not all(type(h) is str for h in meshes):
            raise CodecError("request: method must be a str, args a list, kwargs a dict, meshes a list of str")
        if method not in _METHODS:
            raise InvalidInput(f"unknown method {method!r}; the API has: {', '.join(API_METHODS + CONTROL_METHODS)}")
        # the caller can open our segments exactly when it has our token (same host, /dev/shm and user)
        reply_shm = self.node.shm_enabled and req.get("shm") == SHM_TOKEN
        return method, args, kwargs, set(meshes), reply_shm

    def _dispatch(self, method: str, args: list, kwargs: dict) -> Any:
        if method == "ping":
            return time.time()
        if method == "batch":
            if len(args) != 1 or not isinstance(args[0], list) or not all(
                    isinstance(c, list) and len(c) == 3 and isinstance(c[0], str) and isinstance(c[1], list)
                    and isinstance(c[2], dict) for c in args[0]):
                raise InvalidInput("batch: expected one list of [method, args, kwargs] triples")
            results = []
            for sub_method, sub_args, sub_kwargs in args[0]:
                if sub_method not in _API:
                    raise InvalidInput(f"batch: {sub_method!r} is not an API method; the API has: {', '.join(API_METHODS)}")
                results.append(self._dispatch(sub_method, sub_args, sub_kwargs))
            return results
        result = getattr(self.app, method)(*args, **kwargs)
        if isinstance(result, Metadata):
            result = result.to_dict()
        return result


def serve(app: Application, name: str, node: Node) -> Server:
    """Expose ``app`` under ``name`` (returns at once; call ``serve_forever`` or ``serve_in_thread``)."""
    return Server(app, name, node)


# --- the process entry of every app kind ------------------------------------------------------------
def base_parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--name", help="name of the app in the namespace (default: <kind>-<pid>)")
    p.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="Zenoh key prefix shared by a run (default %(default)s)")
    p.add_argument("--connect", action="append", default=None,
                   help=f"router endpoint to connect to (repeatable; default $MUPIF_LITE_CONNECT or {DEFAULT_ROUTER})")
    p.add_argument("--listen", action="append", default=None, help="endpoint to listen on (peer/router mode)")
    p.add_argument("--mode", choices=("client", "peer", "router"), default="client")
    p.add_argument("--lease-ms", type=int, default=None, help="Zenoh lease: how fast a frozen peer is noticed")
    p.add_argument("--log-level", default=os.environ.get("MUPIF_LITE_LOG_LEVEL", "INFO"))
    add_credential_options(p)
    return p


def app_main(make_app: Callable[[argparse.Namespace], Application],
             add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
             argv: list[str] | None = None, kind: str = "app") -> int:
    parser = base_parser(f"serve a mupif_lite {kind} app over Zenoh")
    if add_arguments:
        add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    name = args.name or f"{kind}-{os.getpid()}"
    env = config_from_env()
    connect = args.connect or env.connect or ([] if args.mode != "client" else [DEFAULT_ROUTER])
    cfg = TransportConfig(mode=args.mode, connect=connect, listen=args.listen or env.listen,
                          lease_ms=args.lease_ms or env.lease_ms, credentials=Credentials.from_args(args))

    def on_signal(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, on_signal)

    app = make_app(args)
    try:
        node = Node(cfg, args.namespace)
    except MupifError as exc:
        print(f"mupif-lite: {kind} app {name!r}: {exc}", file=sys.stderr, flush=True)
        return 1
    server = Server(app, name, node)
    print(f"mupif-lite: {kind} app {name!r} serving on {server.key} via {', '.join(cfg.connect or cfg.listen)}",
          file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except (KeyboardInterrupt, SystemExit):
        log.info("stopping on signal")
    finally:
        server.close()
        node.close()
        log.info("%s stopped after %d calls", name, server.calls)
    return 0
