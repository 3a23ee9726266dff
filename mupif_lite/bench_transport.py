"""``mupif-lite bench transport``: getField / setField through the full API against a plain TCP
socket doing the same bytes, and tiny-call round trips, measured side by side in one run."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from typing import Any

import numpy as np

from .field import Field
from .launch import Launcher
from .tcp_reference import Client
from .transport import free_tcp_port

SIZES = {"8KB": 8 * 1024, "800KB": 800 * 1024, "8MB": 8 * 1024 * 1024, "64MB": 64 * 1024 * 1024}


def _median_time(fn, reps: int) -> float:
    fn()  # warm-up: first-touch of buffers, SHM pool allocation
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _reps(nbytes: int) -> int:
    return int(np.clip(2e8 / nbytes, 5, 200))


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


def _raw_zenoh_rtt(node, calls: int) -> list[float]:
    """The floor: a bare Zenoh get/reply with an 8-byte payload to a replier process with no codec."""
    key = f"{node.namespace}/bench/raw-{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "mupif_lite.bench_transport", "--raw-replier", key,
                             *node.endpoints])
    try:
        deadline = time.monotonic() + 20
        while not list(node.session.get(key, payload=b"ping")):
            if time.monotonic() > deadline:
                raise RuntimeError("raw Zenoh replier did not start")
            time.sleep(0.05)
        out = []
        for _ in range(calls):
            t0 = time.perf_counter()
            list(node.session.get(key, payload=b"12345678"))
            out.append(time.perf_counter() - t0)
        return out
    finally:
        proc.kill()
        proc.wait()


def _serve_raw(key: str, endpoints: list[str]) -> None:
    from .transport import Node, TransportConfig
    node = Node(TransportConfig(mode="client", connect=endpoints))

    def reply(q) -> None:
        q.reply(key, b"12345678")
        q.drop()
    node.session.declare_queryable(key, reply)
    try:
        time.sleep(600)
    finally:
        node.close()


def run(sizes: list[str] | None = None, rpc_calls: int = 2000) -> dict[str, Any]:
    sizes = sizes or list(SIZES)
    rows: list[dict[str, Any]] = []
    metrics: dict[str, Any] = {}
    tcp_proc, tcp = _start_tcp_reference()
    try:
        with Launcher() as run_:
            app = run_.start("echo", name=f"bench-echo-{int(time.time() * 1e3) % 100000}")
            app.initialize()
            for label in sizes:
                nbytes = SIZES[label]
                values = np.random.rand(nbytes // 24, 3)
                field = Field("displacement", values)
                reps = _reps(nbytes)
                t_set = _median_time(lambda: app.setField(field), reps)
                t_get = _median_time(lambda: app.getField("displacement", 0.0), reps)
                flat = values.ravel()
                t_tcp_set = _median_time(lambda: tcp.set(flat), reps)
                t_tcp_get = _median_time(lambda: tcp.get(flat.nbytes), reps)
                for pattern, t_api, t_tcp in (("getField", t_get, t_tcp_get), ("setField", t_set, t_tcp_set)):
                    row = {"pattern": pattern, "bytes": values.nbytes, "size": label,
                           "api_MBps": values.nbytes / t_api / 1e6, "tcp_MBps": values.nbytes / t_tcp / 1e6}
                    row["ratio"] = row["api_MBps"] / row["tcp_MBps"]
                    rows.append(row)
                    metrics[f"{pattern.lower()}_{label}_ratio"] = row["ratio"]
            api_rtt = []
            for _ in range(rpc_calls):
                t0 = time.perf_counter()
                app.getCriticalTimeStep()
                api_rtt.append(time.perf_counter() - t0)
            raw_rtt = _raw_zenoh_rtt(run_.node, rpc_calls)
            tcp_rtt = []
            for _ in range(rpc_calls):
                t0 = time.perf_counter()
                tcp.ping()
                tcp_rtt.append(time.perf_counter() - t0)
    finally:
        tcp.close()
        tcp_proc.wait(5)
    api_us, tcp_us = np.array(api_rtt) * 1e6, np.array(tcp_rtt) * 1e6
    metrics.update(zenoh_rpc_p50_us=float(np.median(raw_rtt) * 1e6), zenoh_rpc_p99_us=float(np.percentile(raw_rtt, 99) * 1e6))
    metrics.update(rpc_p50_us=float(np.median(api_us)), rpc_p99_us=float(np.percentile(api_us, 99)),
                   tcp_rpc_p50_us=float(np.median(tcp_us)), tcp_rpc_p99_us=float(np.percentile(tcp_us, 99)))
    return {"rows": rows, "metrics": metrics}


def print_table(result: dict[str, Any]) -> None:
    print(f"{'pattern':<10} {'size':>6} {'bytes':>10} {'API MB/s':>10} {'TCP MB/s':>10} {'ratio':>7}")
    for r in result["rows"]:
        print(f"{r['pattern']:<10} {r['size']:>6} {r['bytes']:>10} {r['api_MBps']:>10.1f} {r['tcp_MBps']:>10.1f} {r['ratio']:>7.2f}")
    m = result["metrics"]
    print(f"tiny call (getCriticalTimeStep) p50 {m['rpc_p50_us']:.0f} us, p99 {m['rpc_p99_us']:.0f} us; "
          f"bare Zenoh get p50 {m['zenoh_rpc_p50_us']:.0f} us, p99 {m['zenoh_rpc_p99_us']:.0f} us; plain TCP p50 {m['tcp_rpc_p50_us']:.0f} us, p99 {m['tcp_rpc_p99_us']:.0f} us")
    targets = [("getfield_8MB_ratio", ">=", 1.5), ("setfield_8MB_ratio", ">=", 1.0), ("rpc_p50_us", "<=", 120.0)]
    for key, op, target in targets:
        if key in m:
            ok = m[key] >= target if op == ">=" else m[key] <= target
            print(f"  {key} = {m[key]:.2f} (target {op} {target}): {'met' if ok else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="mupif-lite bench transport", description=__doc__)
    p.add_argument("--json", help="write {rows, metrics} to this file")
    p.add_argument("--sizes", nargs="*", choices=list(SIZES), default=None)
    p.add_argument("--rpc-calls", type=int, default=2000)
    p.add_argument("--raw-replier", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.raw_replier:
        _serve_raw(a.raw_replier[0], a.raw_replier[1:])
        return 0
    result = run(a.sizes, a.rpc_calls)
    print_table(result)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
