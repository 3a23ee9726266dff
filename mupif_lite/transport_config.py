"""How a process joins the network: its Zenoh configuration (role, explicit endpoints, credentials, the user's
overrides), the key expressions of an app, and the transport's size thresholds (:mod:`mupif_lite.transport` uses
them; it re-exports every name here)."""
from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from typing import Any

import zenoh

from .security import Credentials

DEFAULT_NAMESPACE = os.environ.get("MUPIF_LITE_NAMESPACE", "mupif")
# buffers of at least these many bytes go through shared memory, smaller ones inline (bench.shm_threshold):
# requests from 64 KB; replies from 256 KB (a deferred reply adds a wake-up of the caller, which a loaded box
# makes cost more than the inline copy saves up to there)
SHM_PAYLOAD_MIN = int(os.environ.get("MUPIF_LITE_SHM_MIN", 64 << 10))
SHM_REPLY_MIN = int(os.environ.get("MUPIF_LITE_SHM_REPLY_MIN", 256 << 10))
SHM_POOL_BYTES = int(os.environ.get("MUPIF_LITE_SHM_POOL", 256 << 20))  # fields up to 64 MB and more go through SHM
# Zenoh's runtimes (RON, read once per process from $ZENOH_RUNTIME) for the processes of a local run (the workflow
# as the router, the apps it launches): app, acc, net and rx handed over to one worker thread instead of their
# pools; tx keeps its own. Per call, measured with the echo app: 15-25 % less CPU than Zenoh's pools (/proc, loaded
# box; ping 219/213 us caller/app against 293/270). rx and tx must not both be on that one thread: with both on it,
# a burst of 64-256 KB fields under load lost the app (from one call on, every call ended at once with no reply;
# bench/zenoh_runtime_burst.py: 10 of 14 runs, load 1.5-3.4), with tx apart or rx apart none did (0 of 22 each,
# alternating with those runs; tests/distributed/test_transport.py's burst test). Probably a link's reader waiting
# on a writer that needs the same thread. tx apart is the faster of the two: tiny-call p50 lower in 18 of 22 pairs
# (about 220-260 against 250-300 us, loaded). A user's own ZENOH_RUNTIME wins; ZENOH_RUNTIME='()' restores Zenoh's
# pools (a many-core host driving many apps at once).
LOCAL_ZENOH_RUNTIME = "(app: (worker_threads: 1), acc: (handover: app), rx: (handover: app), net: (handover: app))"


def rpc_key(ns: str, name: str) -> str:
    return f"{ns}/app/{name}/rpc"


def alive_key(ns: str, name: str) -> str:
    return f"{ns}/app/{name}/alive"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class TransportConfig:
    """What a process needs to join the network: its role and explicit endpoints."""

    mode: str = "client"                      # client | peer | router
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    shm_pool_bytes: int = SHM_POOL_BYTES
    lease_ms: int | None = None
    credentials: Credentials = field(default_factory=Credentials)  # user/password, TLS (mupif_lite.security)

    def to_zenoh(self) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps(self.connect))
        c.insert_json5("listen/endpoints", json.dumps(self.listen))
        # large payloads travel in our own shared memory (mupif_lite.shm), which Zenoh's Python API cannot
        # hand out without a copy; Zenoh carries only the messages
        c.insert_json5("transport/shared_memory/enabled", "false")
        # larger socket buffers and rx batches measured ~1.5x faster for MB-sized fields (anchors/zenoh.md)
        c.insert_json5("transport/link/rx/buffer_size", str(16 << 20))
        if self.lease_ms:
            c.insert_json5("transport/link/tx/lease", str(int(self.lease_ms)))
        if self.credentials.any:
            self.credentials.apply(c, self.mode)
        for key, value in zenoh_overrides().items():  # the user's last word on any Zenoh key
            try:
                c.insert_json5(key, json.dumps(value))
            except zenoh.ZError as exc:
                raise ValueError(f"MUPIF_LITE_ZENOH_CONFIG: Zenoh refuses {key!r} = {json.dumps(value)}: {exc}") from None
        return c


def zenoh_overrides() -> dict[str, Any]:
    """Zenoh config keys from ``$MUPIF_LITE_ZENOH_CONFIG``, a JSON object ``{"key/path": value}``, applied last.

    >>> os.environ["MUPIF_LITE_ZENOH_CONFIG"] = '{"transport/unicast/lowlatency": true}'
    >>> zenoh_overrides()
    {'transport/unicast/lowlatency': True}
    >>> os.environ["MUPIF_LITE_ZENOH_CONFIG"] = '{"transport/no_such_key": 1}'
    >>> TransportConfig(mode="peer").to_zenoh()
    Traceback (most recent call last):
    ...
    ValueError: MUPIF_LITE_ZENOH_CONFIG: Zenoh refuses 'transport/no_such_key' = 1: ...
    >>> del os.environ["MUPIF_LITE_ZENOH_CONFIG"]
    """
    text = os.environ.get("MUPIF_LITE_ZENOH_CONFIG", "").strip()
    if not text:
        return {}
    try:
        keys = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"MUPIF_LITE_ZENOH_CONFIG: expected a JSON object {{\"key/path\": value}}: {exc}") from None
    if type(keys) is not dict:
        raise ValueError(f"MUPIF_LITE_ZENOH_CONFIG: expected a JSON object {{\"key/path\": value}}, got {type(keys).__name__}")
    return keys


def config_from_env(default_mode: str = "client") -> TransportConfig:
    connect = [e for e in os.environ.get("MUPIF_LITE_CONNECT", "").split(",") if e]
    listen = [e for e in os.environ.get("MUPIF_LITE_LISTEN", "").split(",") if e]
    lease = os.environ.get("MUPIF_LITE_LEASE_MS")
    return TransportConfig(mode=os.environ.get("MUPIF_LITE_MODE", default_mode), connect=connect, listen=listen,
                           lease_ms=int(lease) if lease else None, credentials=Credentials.from_env())


def namespace_from_env() -> str:
    """The namespace of this process's runs: $MUPIF_LITE_NAMESPACE (``mupif-lite run`` sets a per-run one)."""
    return os.environ.get("MUPIF_LITE_NAMESPACE") or "mupif"
