"""``mupif-lite bench transport``: getField / setField through the full API against a plain TCP socket
(the best plain version and a naive one) and MuPIF's own Pyro5 transport moving the same bytes, and
tiny-call round trips against the bare Zenoh get/reply floor of the same topology — all measured
interleaved in one run, medians reported."""
from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time
from typing import Any, Callable

import numpy as np

from .field import Field
from .timestep import TimeStep
from .frames import decode_value, encode_value, parse_request, request_frame
from .launch import Launcher
from .tcp_reference import Client
from .transport import free_tcp_port

SIZES = {"8KB": 8 * 1024, "800KB": 800 * 1024, "8MB": 8 * 1024 * 1024, "64MB": 64 * 1024 * 1024}
_TINY_REQUEST = request_frame("getCriticalTimeStep", "0" * 16)  # what the API sends for this call
PYRO5_MAX_BYTES = 8 * 1024 * 1024  # its tolist path moves ~2 MB/s: 64 MB would take a minute per call
# getField's targets hold for the unchanged field (lent) AND for a new version per call (what a coupled run reads
# each step: both sides write the new values first, so it is no cache effect)
TARGETS = [("getfield_8MB_ratio", ">=", 1.5), ("getfield_new_8MB_ratio", ">=", 1.5), ("setfield_8MB_ratio", ">=", 1.0),
           ("getfield_64MB_ratio", ">=", 1.0), ("getfield_new_64MB_ratio", ">=", 1.0),
           ("setfield_64MB_ratio", ">=", 1.0), ("rpc_p50_ratio", "<=", 1.3), ("getfield_8MB_vs_pyro5", ">=", 300.0)]


def interleaved_medians(fns: dict[str, Callable[[], Any]], min_reps: int, budget_s: float) -> dict[str, float]:
    """Median time of each function, run in turns (one call of each per round) so that load changes on a
    shared machine hit all of them alike; the order is shuffled every round (seeded) so that the work a
    call leaves behind in another process (Pyro5's server freeing a million-element list after it replied)
    lands on every function alike, not always on the one after it. Each runs once to warm up, then
    ``min_reps`` times or, for fast ones, as often as fits in ``budget_s``; a function slower than
    ``budget_s`` counts its warm-up."""
    warm = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        fn()
        warm[name] = time.perf_counter() - t0
    reps = {name: max(min_reps, min(200, int(budget_s / max(t, 1e-6)))) for name, t in warm.items()}
    times: dict[str, list[float]] = {name: ([t] if t > budget_s else []) for name, t in warm.items()}
    order, shuffle = list(fns.items()), random.Random(0).shuffle
    for round_ in range(max(reps.values())):
        shuffle(order)
        for name, fn in order:
            if len(times[name]) < reps[name]:
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


def interleaved_latencies(fns: dict[str, Callable[[], Any]], calls: int, block: int = 10) -> dict[str, np.ndarray]:
    """Round-trip times (s) of ``calls`` calls of each function, in alternating blocks of ``block``."""
    out: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        for _ in range(20):
            fn()
    for _ in range(-(-calls // block)):
        for name, fn in fns.items():
            for _ in range(block):
                t0 = time.perf_counter()
                fn()
                out[name].append(time.perf_counter() - t0)
    return {name: np.array(v) for name, v in out.items()}


def _start_tcp_reference() -> tuple[subprocess.Popen, Client]:
    port = free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "mupif_lite.tcp_reference", str(port)])
    for _ in range(200):
        try:
            return proc, Client(port)
        except (ConnectionRefusedError, socket.error):
            time.sleep(0.02)
    proc.kill()
    raise RuntimeError("the TCP reference server did not start")


class BareZenoh:
    """The floor: a bare Zenoh get/reply (8-byte payloads, no codec, reply from the callback) to a
    replier process that is a client of this process's router — the topology of the API's echo app —
    through a querier declared once (~3k fewer instructions per get than ``session.get``, callgrind),
    taking the first reply without waiting for the query's final message, as the API does.

    >>> from mupif_lite.transport import Node, TransportConfig, free_tcp_port
    >>> node = Node(TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    >>> bare = BareZenoh(node); bare.get(); bare.close(); node.close()
    """

    def __init__(self, node, start_timeout: float = 20.0):
        self.node = node
        self.key = f"{node.namespace}/bench/raw-{os.getpid()}"
        self._querier = node.session.declare_querier(self.key)
        self._codec_querier = node.session.declare_querier(self.key + "/codec")
        self.proc = subprocess.Popen([sys.executable, "-m", "mupif_lite.bench_transport", "--raw-replier", self.key,
                                      *node.endpoints])
        deadline = time.monotonic() + start_timeout
        while not list(node.session.get(self.key, payload=b"ping")):
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError("raw Zenoh replier did not start")
            time.sleep(0.05)

    def get(self) -> None:
        self._querier.get(payload=b"12345678").recv()

    def get_with_codec(self) -> None:
        """The same get/reply with the API's encoding of this call on both sides (its request frame, parsed
        by the replier, and a reply frame, :mod:`mupif_lite.frames`): the floor plus the codec, without the
        API around it."""
        decode_value(self._codec_querier.get(payload=_TINY_REQUEST).recv().ok.payload.to_bytes())

    def close(self) -> None:
        self._querier.undeclare()
        self._codec_querier.undeclare()
        self.proc.kill()
        self.proc.wait()


def _serve_raw(key: str, endpoints: list[str]) -> None:
    from .transport import Node, TransportConfig
    node = Node(TransportConfig(mode="client", connect=endpoints))

    def reply(q) -> None:
        q.reply(q.key_expr, b"12345678")
        q.drop()

    def reply_with_codec(q) -> None:
        parse_request(q.payload.to_bytes())
        q.reply(q.key_expr, encode_value(0.5))
        q.drop()
    node.session.declare_queryable(key, reply)
    node.session.declare_queryable(key + "/codec", reply_with_codec)
    try:
        time.sleep(600)
    finally:
        node.close()


# the rows: (key in the metrics, pattern printed, the API function's and the socket's names in the timings)
ROWS = [("getfield", "getField", "api_get", "tcp_get"), ("getfield_new", "getField new", "api_new", "tcp_new"),
        ("getfield_copy", "getField copy", "api_copy", "tcp_get"), ("setfield", "setField", "api_set", "tcp_set")]


def _throughput(app, tcp: Client, pyro, label: str) -> list[dict[str, Any]]:
    """The rows of one size. The echo app holds ``displacement`` as an output array it produced (a solver's
    result: lent to the caller, no copy) and ``external_force`` as it was given by setField (the caller's
    shared memory: copied into a reply chunk on each getField, as any array an app did not publish)."""
    nbytes = SIZES[label]
    values = np.random.rand(nbytes // 24, 3)
    field, force = Field("displacement", values), Field("external_force", values)
    step = [TimeStep(1, 1.0, 1.0)]

    def api_new() -> Any:  # one round trip: the app writes displacement + 1.0 into a new output array, replies it
        step[0] = step[0].next()
        return app.batch([("solveStep", step[0]), ("getField", "displacement", step[0].time)])[1]
    flat = values.ravel()
    fns: dict[str, Callable[[], Any]] = {
        "api_get": lambda: app.getField("displacement", 0.0), "api_new": api_new,
        "api_copy": lambda: app.getField("external_force", 0.0), "api_set": lambda: app.setField(force),
        "tcp_get": lambda: tcp.get(flat.nbytes), "tcp_new": lambda: tcp.get_new(flat.nbytes),
        "tcp_set": lambda: tcp.set(flat),
        "naive_get": lambda: tcp.get_naive(flat.nbytes), "naive_set": lambda: tcp.set_naive(flat)}
    if pyro is not None and nbytes <= PYRO5_MAX_BYTES:
        fns.update({"pyro5_list_get": lambda: pyro.get_list(flat.nbytes), "pyro5_list_set": lambda: pyro.set_list(flat),
                    "pyro5_bytes_get": lambda: pyro.get_bytes(flat.nbytes), "pyro5_bytes_set": lambda: pyro.set_bytes(flat)})
    app.setField(field)
    app.solveStep(step[0])  # displacement + 1.0, now an output array of the app
    app.setField(force)
    t = interleaved_medians(fns, min_reps=3 if pyro is not None else 5, budget_s=float(np.clip(nbytes / 4e7, 0.3, 2.0)))
    rows = []
    for key, pattern, api, ref in ROWS:
        op = ref.rpartition("_")[2]
        plain = key in ("getfield", "setfield")  # the naive socket and Pyro5 move the same bytes as these rows
        mbps = {name: values.nbytes / t[name] / 1e6 for name in (f"naive_{op}", f"pyro5_list_{op}", f"pyro5_bytes_{op}")
                if plain and name in t}
        row = {"pattern": pattern, "key": key, "size": label, "bytes": values.nbytes,
               "api_MBps": values.nbytes / t[api] / 1e6, "tcp_MBps": values.nbytes / t[ref] / 1e6,
               "tcp_naive_MBps": mbps.get(f"naive_{op}"), "pyro5_list_MBps": mbps.get(f"pyro5_list_{op}"),
               "pyro5_bytes_MBps": mbps.get(f"pyro5_bytes_{op}")}
        row["ratio"] = row["api_MBps"] / row["tcp_MBps"]
        row["ratio_naive"] = row["api_MBps"] / row["tcp_naive_MBps"] if row["tcp_naive_MBps"] else None
        rows.append(row)
    return rows


def run(sizes: list[str] | None = None, rpc_calls: int = 3000, pyro5: bool = True) -> dict[str, Any]:
    from . import bench_pyro5
    sizes = sizes or list(SIZES)
    rows: list[dict[str, Any]] = []
    metrics: dict[str, Any] = {}
    tcp_proc, tcp = _start_tcp_reference()
    pyro = bench_pyro5.Pyro5Peer(free_tcp_port()) if pyro5 and bench_pyro5.available() else None
    try:
        with Launcher() as run_:
            app = run_.start("echo", name=f"bench-echo-{int(time.time() * 1e3) % 100000}")
            app.initialize(advance=True)  # each solveStep writes a new displacement version (the getField new rows)
            bare = BareZenoh(run_.node)
            try:
                for label in sizes:
                    rows += _throughput(app, tcp, pyro, label)
                rpc = {"api": app.getCriticalTimeStep, "zenoh": bare.get, "zenoh_codec": bare.get_with_codec,
                       "tcp": tcp.ping}
                if pyro is not None:
                    rpc["pyro5"] = pyro.tiny
                lat = interleaved_latencies(rpc, rpc_calls)
            finally:
                bare.close()
    finally:
        tcp.close()
        tcp_proc.wait(5)
        if pyro is not None:
            pyro.close()
    for row in rows:
        key = f"{row['key']}_{row['size']}"
        metrics[f"{key}_ratio"] = row["ratio"]
        if row["ratio_naive"] is not None:
            metrics[f"{key}_ratio_naive"] = row["ratio_naive"]
        if row["pyro5_list_MBps"]:
            metrics[f"{key}_vs_pyro5"] = row["api_MBps"] / row["pyro5_list_MBps"]
            metrics[f"{key}_vs_pyro5_bytes"] = row["api_MBps"] / row["pyro5_bytes_MBps"]
    for name, rtt in lat.items():
        prefix = "rpc" if name == "api" else f"{name}_rpc"
        metrics[f"{prefix}_p50_us"] = float(np.median(rtt) * 1e6)
        metrics[f"{prefix}_p99_us"] = float(np.percentile(rtt, 99) * 1e6)
    metrics["rpc_p50_ratio"] = metrics["rpc_p50_us"] / metrics["zenoh_rpc_p50_us"]
    metrics["rpc_overhead_us"] = metrics["rpc_p50_us"] - metrics["zenoh_rpc_p50_us"]
    metrics["rpc_codec_us"] = metrics["zenoh_codec_rpc_p50_us"] - metrics["zenoh_rpc_p50_us"]  # of the overhead
    if "pyro5_rpc_p50_us" in metrics:
        metrics["rpc_p50_vs_pyro5"] = metrics["rpc_p50_us"] / metrics["pyro5_rpc_p50_us"]
    return {"rows": rows, "metrics": metrics}


def _fmt(x: float | None) -> str:
    return f"{x:9.1f}" if x else f"{'-':>9}"


def print_table(result: dict[str, Any]) -> None:
    print("MB/s; TCP = best plain socket (sendall(memoryview) / recv_into a reused array), naive = tobytes / new "
          "bytearray; Pyro5 = serpent, {'arr': a.tolist()} and raw bytes")
    print("getField: a field the app produced in an output array and has not changed since (the socket server's "
          "source array does not change either): lent, no copy (API) / 2 kernel copies (socket)")
    print("getField new: the app writes a new version (previous + 1.0) just before each reply, so does the socket "
          "server (two arrays in turn); API 0 copies + the write, socket 2 copies + the write")
    print("getField copy: a field the app did not publish (what setField gave it): 1 copy into shared memory, "
          "against the same socket get; setField: 1 copy (the caller's, into shared memory)")
    print(f"{'pattern':<13} {'size':>5} {'API':>9} {'TCP':>9} {'naive':>9} {'Pyro5':>9} {'P5 bytes':>9} "
          f"{'API/TCP':>8} {'API/naive':>9} {'API/Pyro5':>9}")
    for r in result["rows"]:
        vs_pyro = f"{r['api_MBps'] / r['pyro5_list_MBps']:9.0f}" if r["pyro5_list_MBps"] else f"{'-':>9}"
        vs_naive = f"{r['ratio_naive']:9.2f}" if r["ratio_naive"] else f"{'-':>9}"
        print(f"{r['pattern']:<13} {r['size']:>5} {_fmt(r['api_MBps'])} {_fmt(r['tcp_MBps'])} {_fmt(r['tcp_naive_MBps'])} "
              f"{_fmt(r['pyro5_list_MBps'])} {_fmt(r['pyro5_bytes_MBps'])} {r['ratio']:8.2f} {vs_naive} {vs_pyro}")
    m = result["metrics"]
    print(f"tiny call p50 / p99 (us): API {m['rpc_p50_us']:.0f} / {m['rpc_p99_us']:.0f}; bare Zenoh get/reply, same "
          f"topology {m['zenoh_rpc_p50_us']:.0f} / {m['zenoh_rpc_p99_us']:.0f}; plain TCP {m['tcp_rpc_p50_us']:.0f} / "
          f"{m['tcp_rpc_p99_us']:.0f}" + (f"; Pyro5 {m['pyro5_rpc_p50_us']:.0f} / {m['pyro5_rpc_p99_us']:.0f}"
                                            if "pyro5_rpc_p50_us" in m else " (Pyro5 not installed: pip install '.[bench]')"))
    print(f"  rpc_overhead_us = {m['rpc_overhead_us']:.0f} (API p50 - bare Zenoh p50; of it rpc_codec_us = "
          f"{m['rpc_codec_us']:.0f}: the same get/reply with the API's frames on both sides, p50 {m['zenoh_codec_rpc_p50_us']:.0f})"
          + (f"; rpc_p50_vs_pyro5 = {m['rpc_p50_vs_pyro5']:.2f} (ours / Pyro5's)" if "rpc_p50_vs_pyro5" in m else ""))
    for size in ("8MB", "64MB"):
        if f"getfield_copy_{size}_ratio" in m:
            print(f"  {size}: getfield_copy_{size}_ratio = {m[f'getfield_copy_{size}_ratio']:.2f} (no target: a field the "
                  "app did not publish, explained in the header)")
    for key, op, target in TARGETS:
        if key in m:
            ok = m[key] >= target if op == ">=" else m[key] <= target
            print(f"  {key} = {m[key]:.2f} (target {op} {target:g}): {'met' if ok else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="mupif-lite bench transport", description=__doc__)
    p.add_argument("--json", help="write {rows, metrics} to this file")
    p.add_argument("--sizes", nargs="*", choices=list(SIZES), default=None)
    p.add_argument("--rpc-calls", type=int, default=3000)
    p.add_argument("--no-pyro5", action="store_true", help="skip the Pyro5 rows")
    p.add_argument("--raw-replier", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.raw_replier:
        _serve_raw(a.raw_replier[0], a.raw_replier[1:])
        return 0
    result = run(a.sizes, a.rpc_calls, pyro5=not a.no_pyro5)
    print_table(result)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
