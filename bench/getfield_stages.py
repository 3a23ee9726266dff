"""Where the time of one large getField goes, stage by stage, on both sides of the wire.

    python -m bench.getfield_stages [--mb 8] [--calls 200] [--hold]

The caller (this process, the local router) and an echo app (a child process, a Zenoh client as in
``mupif-lite bench transport``) are timed with ``time.perf_counter_ns`` — CLOCK_MONOTONIC, one clock
for every process of the box, so the app's timestamps and the caller's lie on one time line — around
every stage of ``getField("displacement", 0.0)`` of a field of ``--mb`` MB. Each side also counts its
minor page faults per call (``getrusage``: all threads of the process). ``--hold`` keeps the previous
call's field alive during the next call (a caller that holds what it got), the default drops it first
(what the bench does).

Three echo apps are called in turns: ``deferred`` (the server as it is: the reply is sent first and the
payload copied into shared memory while it travels, the caller waits for the copy in ``resolve``) and
``eager`` (the same server with the copy done before the reply is sent, the order of the previous
version), so both are measured under the same load; ``lent``: the same server as ``deferred`` with the field an
output array the app produced (``initialize(rows=...)``), lent without any copy (the interleaved setField then
goes to another field, so the lent one stays unchanged). ``--interleave`` runs what
``mupif-lite bench transport`` runs between two API getFields (a setField, the best and the naive plain
socket moving the same bytes both ways) and times the best socket's get in the same turns.
Medians over ``--calls`` calls per mode, and the median number of page faults per call on each side.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from typing import Any

import numpy as np

_now = time.perf_counter_ns


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


class _TimedQuery:
    """The query as ``Server.handle`` uses it, with the reply timed."""

    def __init__(self, query: Any, record: dict[str, int]):
        self._q, self._rec = query, record
        self.payload, self.key_expr = query.payload, query.key_expr

    def reply(self, key: Any, payload: bytes, **options: Any) -> None:
        self._rec["reply_start"] = _now()
        self._q.reply(key, payload, **options)
        self._rec["reply_end"] = _now()

    def drop(self) -> None:
        self._q.drop()


def _serve(argv: list[str]) -> int:
    """The app side: the echo app with its server's stages timed; the records go to ``--out`` at terminate.
    ``--eager``: the copy into shared memory happens before the reply is sent (the order before deferral)."""
    from mupif_lite import codec, server, shm
    from mupif_lite.echo_app import EchoApp
    out_path = argv[argv.index("--out") + 1]
    del argv[argv.index("--out"):argv.index("--out") + 2]
    eager = "--eager" in argv
    if eager:
        argv.remove("--eager")
    records: list[dict[str, int]] = []
    current: dict[str, int] = {}

    def timed(owner: Any, name: str, before: str | None, after: str | None) -> None:
        fn = getattr(owner, name)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if before:
                current.setdefault(before, _now())
            result = fn(*args, **kwargs)
            if after:
                current[after] = _now()
            return result
        setattr(owner, name, wrapper)
    timed(codec, "json_bytes", "header_start", None)
    timed(shm.ShmArena, "alloc", "alloc_start", "alloc_end")
    timed(shm.ShmArena, "lend", "lend_start", "lend_end")
    timed(server.Server, "_dispatch", None, "dispatch_end")
    encode_deferred = server.encode_deferred

    def timed_encode_deferred(*args: Any, **kwargs: Any) -> Any:
        message, fill = encode_deferred(*args, **kwargs)
        current["encoded"] = _now()
        if fill is None:
            return message, None

        def timed_fill() -> None:
            current["copy_start"] = _now()
            fill()
            current["copy_end"] = _now()
        if eager:
            timed_fill()
            return message, None
        return message, timed_fill
    server.encode_deferred = timed_encode_deferred
    handle = server.Server.handle

    def timed_handle(self: Any, query: Any) -> None:
        current.clear()
        current["received"] = _now()
        f0 = _faults()
        handle(self, _TimedQuery(query, current))
        current["done"] = _now()
        current["faults"] = _faults() - f0
        records.append(dict(current))
    server.Server.handle = timed_handle
    try:
        return server.app_main(lambda a: EchoApp(), argv=argv, kind="echo")
    finally:
        with open(out_path, "w") as f:
            json.dump(records, f)


class _TimedQuerier:
    def __init__(self, querier: Any, rec: dict[str, int]):
        self._q, self._rec = querier, rec

    def get(self, payload: bytes) -> "_TimedQuerier":
        self._rec["sent"] = _now()
        self._replies = self._q.get(payload=payload)
        return self

    def recv(self) -> Any:
        reply = self._replies.recv()
        self._rec["reply_received"] = _now()
        return reply


def _time_caller(node: Any, rec: dict[str, int]) -> None:
    """Timestamps of the caller's decoding stages go to ``rec``."""
    from mupif_lite import codec
    json_value = codec.json_value

    def timed_json_value(text: str) -> Any:
        value = json_value(text)
        rec.setdefault("header_parsed", _now())
        return value
    codec.json_value = timed_json_value
    resolve = node.shm_maps.resolve

    def timed_resolve(ref: Any) -> Any:
        rec["resolve_start"] = _now()
        region = resolve(ref)
        rec["resolved"] = _now()
        return region
    node.shm_maps.resolve = timed_resolve


_STAGES = [  # (label, from, to)
    ("request: caller sends -> app receives", "sent", "received"),
    ("app: parse request, getField dispatch", "received", "dispatch_end"),
    ("app: encode walk (tree, descriptors)", "dispatch_end", "alloc_start"),
    ("app: arena chunk alloc", "alloc_start", "alloc_end"),
    ("app: lend an output array (ticket)", "lend_start", "lend_end"),
    ("app: header JSON + message join", "header_start", "encoded"),
    ("app: copy the payload into the chunk", "copy_start", "copy_end"),
    ("app: query.reply (hand to Zenoh)", "reply_start", "reply_end"),
    ("reply: app hands off -> caller recv returns", "reply_end", "reply_received"),
    ("caller: header parse (bytes + JSON)", "reply_received", "header_parsed"),
    ("caller: chunk resolve (claim, wait, view)", "resolve_start", "resolved"),
    ("caller: arrays, Field, reply checks", "resolved", "returned"),
]


def _start_app(node: Any, name: str, out: str, eager: bool) -> Any:
    import subprocess
    cmd = [sys.executable, "-m", "bench.getfield_stages", "--serve", "--out", out, "--name", name,
           "--namespace", node.namespace, *sum((["--connect", e] for e in node.endpoints), [])]
    proc = subprocess.Popen(cmd + (["--eager"] if eager else []), stderr=subprocess.DEVNULL)
    node.wait_for_app(name, 30.0, is_alive=lambda: proc.poll() is None)
    return proc


def measure(mb: float, calls: int, hold: bool, interleave: bool, modes: list[str]) -> dict[str, Any]:
    """Per-stage medians of ``calls`` getFields for each mode (``eager``, ``deferred``: one app each,
    called in turns), the best plain socket's get of the same bytes in the same turns, page faults."""
    from mupif_lite.bench_transport import _start_tcp_reference
    from mupif_lite.field import Field
    from mupif_lite.transport import AppProxy, Node, TransportConfig, free_tcp_port
    node = Node(TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]),
                namespace=f"stages{os.getpid()}")
    outs = {m: tempfile.NamedTemporaryFile(prefix=f"getfield-stages-{m}-", suffix=".json", delete=False).name
            for m in modes}
    procs: dict[str, Any] = {}
    tcp_proc, tcp = _start_tcp_reference()
    values = np.random.rand(int(mb * 2 ** 20) // 24, 3)
    field, force = Field("displacement", values), Field("external_force", values)
    flat = values.ravel()
    rec: dict[str, int] = {}
    caller: dict[str, list[dict[str, int]]] = {m: [] for m in modes}
    tcp_s: list[float] = []
    try:
        apps = {}
        for m in modes:
            procs[m] = _start_app(node, f"stages-{m}", outs[m], m == "eager")
            apps[m] = AppProxy(f"stages-{m}", node)
            if m == "lent":
                apps[m].initialize(rows=len(values))
            else:
                apps[m].setField(field)
            for _ in range(5):
                apps[m].getField("displacement", 0.0)
            apps[m]._queriers = {t: _TimedQuerier(q, rec) for t, q in apps[m]._queriers.items()}
        _time_caller(node, rec)
        held: dict[str, Any] = {}
        for _ in range(calls):
            for m in modes:
                if interleave:  # what the transport bench runs between two API getFields
                    apps[m].setField(force if m == "lent" else field)
                    t0 = time.perf_counter()
                    tcp.get(flat.nbytes)
                    tcp_s.append(time.perf_counter() - t0)
                    tcp.set(flat)
                    tcp.get_naive(flat.nbytes)
                    tcp.set_naive(flat)
                if not hold:
                    held.pop(m, None)
                rec.clear()
                f0 = _faults()
                got = apps[m].getField("displacement", 0.0)
                rec["returned"] = _now()
                rec["faults"] = _faults() - f0
                caller[m].append(dict(rec))
                held[m] = got
                del got
        held.clear()
        for m in modes:
            apps[m].terminate()
            procs[m].wait(10)
    finally:
        tcp.close()
        tcp_proc.wait(5)
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        node.close()
    result: dict[str, Any] = {"mb": mb, "calls": calls, "hold": hold, "interleave": interleave, "modes": {}}
    if tcp_s:
        result["tcp_get_us"] = float(np.median(tcp_s) * 1e6)
    for m in modes:
        with open(outs[m]) as f:
            app_records = [r for r in json.load(f) if "copy_start" in r or "lend_end" in r][-calls:]
        os.unlink(outs[m])
        merged = [{**a, **c, "app_faults": a["faults"], "caller_faults": c["faults"]}
                  for a, c in zip(app_records, caller[m])]
        total = float(np.median([(r["returned"] - r["sent"]) / 1e3 for r in merged]))
        result["modes"][m] = {
            "stages_us": {label: float(np.median([(r[b] - r[a]) / 1e3 for r in merged])) if a in merged[0] and b in merged[0]
                          else None for label, a, b in _STAGES},
            "total_us": total, "MBps": values.nbytes / total,
            "app_faults_per_call": float(np.median([r["app_faults"] for r in merged])),
            "caller_faults_per_call": float(np.median([r["caller_faults"] for r in merged]))}
    return result


def _us(x: float | None) -> str:
    return f"{x:10.1f}" if x is not None else f"{'-':>10}"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--serve"]:
        return _serve(argv[1:])
    p = argparse.ArgumentParser(prog="python -m bench.getfield_stages", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mb", type=float, default=8.0)
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--hold", action="store_true", help="keep the previous call's field alive during the next")
    p.add_argument("--interleave", action="store_true",
                   help="run what the transport bench runs between two getFields (setField, plain sockets)")
    p.add_argument("--modes", nargs="+", choices=("eager", "deferred", "lent"), default=["eager", "deferred", "lent"])
    p.add_argument("--json", help="write the result to this file")
    a = p.parse_args(argv)
    r = measure(a.mb, a.calls, a.hold, a.interleave, a.modes)
    print(f"getField of {a.mb:g} MB, {a.calls} calls per mode in turns{', bench neighbours between' if a.interleave else ''}"
          f"{', previous field held' if a.hold else ''}; medians in us")
    print(f"  {'stage':<46}" + "".join(f"{m:>10}" for m in a.modes))
    for label, _, _ in _STAGES:
        print(f"  {label:<46}" + "".join(_us(r['modes'][m]['stages_us'][label]) for m in a.modes))
    print(f"  {'total (caller sends -> getField returns)':<46}" + "".join(f"{r['modes'][m]['total_us']:10.1f}" for m in a.modes))
    print(f"  {'minor page faults per call: app / caller':<46}" + "".join(
        f"{r['modes'][m]['app_faults_per_call']:>5.0f} /{r['modes'][m]['caller_faults_per_call']:>2.0f}" for m in a.modes))
    if "tcp_get_us" in r:
        print(f"  best plain socket get, same turns: {r['tcp_get_us']:.1f} us; ratio (socket time / API time): "
              + ", ".join(f"{m} {r['tcp_get_us'] / r['modes'][m]['total_us']:.2f}" for m in a.modes))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
