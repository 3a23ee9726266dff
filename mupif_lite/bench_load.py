"""``mupif-lite bench load``: many concurrent clients calling one served echo app, bounded and self-stopping.

    mupif-lite bench load [--clients 50] [--seconds 30] [--processes 5] [--rows 100] [--json F]

This process is the router (127.0.0.1) and launches one echo app; ``--processes`` client processes of
``clients / processes`` threads each call it for ``--seconds``: each thread has its own proxy (the
process's one Zenoh session is shared, as in every mupif_lite process) and alternates a tiny call
(``getCriticalTimeStep``) with a ``getField`` of ``--rows`` x 3 floats; every ``--large-every``-th call is a
``getField`` of ``--large-rows`` x 3 floats (288 KB by default), above the shared-memory threshold, so the
app's arena is used and freed under load too. Every reply is checked. Threads in a
few processes rather than 50 processes: 50 Zenoh sessions (each with its own runtime threads) on a
2-core box would measure the scheduler, not the transport; sessions per process stay the project's one.
The app serves one call at a time, so the calls queue at it: calls/s is the app's throughput under
load and the latency includes the wait behind the other clients. A reference row with one client
(one thread, same proxy path) runs first in the same run.

Bounded: every call has a timeout (10 s), a client process exits by its own alarm at ``seconds + 60``
and is killed by this process at ``seconds + 90``. After the run every process started here must be
gone and no shared-memory segment made during the run left in /dev/shm; both are reported (and make
the exit status 1), as are the errors.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from typing import Any

import numpy as np

CALL_TIMEOUT_S = 10.0
SELF_STOP_MARGIN_S = 60.0
KILL_MARGIN_S = 90.0
MAX_CONSECUTIVE_ERRORS = 50


# --- the client side (a child process) ------------------------------------------------------------
def _client_thread(proxy: Any, rows: int, large_rows: int, large_every: int, start_at: float, stop_at: float,
                   out: dict[str, Any]) -> None:
    expected_last = float(rows * 3 - 1)
    large_last = float(large_rows * 3 - 1)
    lat: list[int] = []
    errors: Counter = Counter()
    consecutive = 0
    while time.time() < start_at:
        time.sleep(0.001)
    k = 0
    while time.time() < stop_at and consecutive < MAX_CONSECUTIVE_ERRORS:
        t0 = time.perf_counter()
        try:
            if large_every and k % large_every == large_every - 1:   # through the app's shared-memory arena
                values = proxy.getField("external_force", 0.0).values
                if values.shape != (large_rows, 3) or float(values[-1, -1]) != large_last:
                    raise ValueError(f"getField(external_force) returned shape {values.shape}, last {values[-1, -1]!r}")
                del values  # frees the chunk for the app
            elif k % 2 == 0:
                dt = proxy.getCriticalTimeStep()
                if dt != 0.5:
                    raise ValueError(f"getCriticalTimeStep returned {dt!r}, expected 0.5")
            else:
                values = proxy.getField("displacement", 0.0).values
                if values.shape != (rows, 3) or float(values[-1, -1]) != expected_last:
                    raise ValueError(f"getField returned shape {values.shape}, last {values[-1, -1]!r}")
            lat.append(int((time.perf_counter() - t0) * 1e6))
            consecutive = 0
        except Exception as exc:  # noqa: BLE001 - every failure is counted and reported by its type
            errors[f"{type(exc).__name__}: {str(exc)[:160]}"] += 1
            consecutive += 1
        k += 1
    out["latencies_us"] = lat
    out["errors"] = dict(errors)


def run_client(args: argparse.Namespace) -> int:
    """One client process: ``--threads`` threads, each with its own proxy to ``--app``; JSON on stdout."""
    signal.alarm(int(args.stop_at - time.time() + SELF_STOP_MARGIN_S))  # self-stopping, whatever happens
    from .transport import AppProxy, Node, TransportConfig, config_from_env
    node = Node(TransportConfig(mode="client", connect=[args.connect], credentials=config_from_env().credentials),
                args.namespace)
    try:
        node.wait_for_app(args.app, timeout=60)
        results: list[dict[str, Any]] = [{} for _ in range(args.threads)]
        threads = [threading.Thread(target=_client_thread, daemon=True,
                                    args=(AppProxy(args.app, node, timeout=CALL_TIMEOUT_S), args.rows, args.large_rows,
                                          args.large_every, args.start_at, args.stop_at, results[i]))
                   for i in range(args.threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(args.stop_at - time.time() + CALL_TIMEOUT_S + 5)
        for r in results:
            if "latencies_us" not in r:  # the thread did not return within its last call's timeout
                r.update(latencies_us=[], errors={"ThreadStuck: no return within the call timeout": 1})
        json.dump({"process": args.index, "pid": os.getpid(), "threads": results, "shm_received": node.shm_received},
                  sys.stdout)
        sys.stdout.flush()
    finally:
        node.close()
    return 0


# --- the driver -----------------------------------------------------------------------------------
def _percentiles(lat_us: np.ndarray) -> dict[str, float]:
    if lat_us.size == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    return {"p50_us": float(np.percentile(lat_us, 50)), "p99_us": float(np.percentile(lat_us, 99)),
            "max_us": float(lat_us.max())}


def _phase(endpoint: str, namespace: str, app: str, clients: int, processes: int, seconds: float,
           rows: int, large_rows: int, large_every: int) -> dict[str, Any]:
    """Run ``clients`` threads over ``processes`` child processes for ``seconds``; merged results."""
    per = [clients // processes + (1 if i < clients % processes else 0) for i in range(processes)]
    per = [n for n in per if n]
    start_at = time.time() + 3.0 + 0.3 * len(per)  # every process has its session open by then
    stop_at = start_at + seconds
    procs = []
    for i, n in enumerate(per):
        cmd = [sys.executable, "-m", "mupif_lite.bench_load", "client", "--connect", endpoint, "--namespace",
               namespace, "--app", app, "--threads", str(n), "--rows", str(rows), "--large-rows", str(large_rows),
               "--large-every", str(large_every), "--start-at", repr(start_at),
               "--stop-at", repr(stop_at), "--index", str(i)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outputs, crashed = [], []
    for i, p in enumerate(procs):
        try:
            out, err = p.communicate(timeout=max(1.0, stop_at - time.time() + KILL_MARGIN_S))
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        if p.returncode != 0 or not out.strip():
            crashed.append(f"client process {i} exit {p.returncode}: {err.strip()[-300:]}")
            continue
        outputs.append(json.loads(out))
    threads = [t for o in outputs for t in o["threads"]]
    lat = np.concatenate([np.asarray(t["latencies_us"], dtype=float) for t in threads]) if threads else np.zeros(0)
    errors: Counter = Counter()
    for t in threads:
        errors.update(t["errors"])
    for c in crashed:
        errors[c] += 1
    calls = [len(t["latencies_us"]) for t in threads]
    return {"clients": clients, "processes": len(per), "threads_per_process": max(per), "seconds": seconds,
            "calls": int(lat.size), "calls_per_s": lat.size / seconds, **_percentiles(lat),
            "errors": int(sum(errors.values())), "error_kinds": dict(errors),
            "clients_reporting": len(threads), "min_calls_per_client": min(calls) if calls else 0,
            "shm_replies": sum(o["shm_received"] for o in outputs),
            "pids": [p.pid for p in procs]}


def _alive(pids: list[int]) -> list[int]:
    alive = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    alive.append(pid)
        except FileNotFoundError:
            pass
    return alive


def _made_by(segment: str, pids: set[int]) -> bool:
    """True for our arenas of ``pids`` and for any Zenoh segment (other users' arenas on a shared box are not ours)."""
    from .shm import _SEGMENT_NAME
    owner = _SEGMENT_NAME.fullmatch(os.path.basename(segment))
    return owner is None or int(owner.group(1)) in pids


def run_bench(clients: int, seconds: float, processes: int, rows: int, reference_seconds: float,
              large_rows: int = 0, large_every: int = 0) -> dict[str, Any]:
    from .launch import Launcher
    from .shm import all_segments
    from .transport import close_default_node, default_node
    shm_before = all_segments()
    node = default_node()
    app = f"load-echo-{os.getpid()}"
    started: list[int] = []
    with Launcher() as launcher:
        echo = launcher.start("echo", name=app)
        echo.initialize(rows=rows)
        if large_every:
            from .field import Field
            echo.setField(Field("external_force", np.arange(large_rows * 3, dtype=float).reshape(large_rows, 3)))
        started.append(launcher.process(app).proc.pid)
        endpoint = node.endpoints[0]
        rows_out = []
        if reference_seconds > 0:
            rows_out.append(dict(_phase(endpoint, node.namespace, app, 1, 1, reference_seconds, rows, large_rows,
                                        large_every), label="reference"))
        rows_out.append(dict(_phase(endpoint, node.namespace, app, clients, processes, seconds, rows, large_rows,
                                    large_every), label="load"))
        for r in rows_out:
            started += r.pop("pids")
    close_default_node()
    time.sleep(0.5)
    leaked = _alive(started)
    shm_left = sorted(p for p in all_segments() - shm_before if _made_by(p, {os.getpid(), *started}))
    load = rows_out[-1]
    metrics = {"clients": clients, "seconds": seconds, "processes": load["processes"],
               "calls": load["calls"], "calls_per_s": load["calls_per_s"], "p50_us": load["p50_us"],
               "p99_us": load["p99_us"], "max_us": load["max_us"], "errors": load["errors"],
               "clients_reporting": load["clients_reporting"], "min_calls_per_client": load["min_calls_per_client"],
               "shm_replies": load["shm_replies"], "leaked_processes": len(leaked), "shm_left": len(shm_left)}
    if len(rows_out) > 1:
        ref = rows_out[0]
        metrics.update(reference_calls_per_s=ref["calls_per_s"], reference_p50_us=ref["p50_us"],
                       reference_p99_us=ref["p99_us"], throughput_vs_one_client=load["calls_per_s"] / ref["calls_per_s"]
                       if ref["calls_per_s"] else float("nan"))
    return {"rows": rows_out, "metrics": metrics, "app": app, "pids": started, "leaked_pids": leaked, "shm_left_paths": shm_left}


def print_table(result: dict[str, Any]) -> None:
    head = ("run", "clients", "proc x thr", "s", "calls", "calls/s", "p50 ms", "p99 ms", "max ms", "errors",
            "min calls/client")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in result["rows"]:
        print(" | ".join([r["label"], str(r["clients"]), f"{r['processes']} x {r['threads_per_process']}",
                          f"{r['seconds']:g}", str(r["calls"]), f"{r['calls_per_s']:.0f}", f"{r['p50_us'] / 1e3:.2f}",
                          f"{r['p99_us'] / 1e3:.2f}", f"{r['max_us'] / 1e3:.1f}", str(r["errors"]),
                          str(r["min_calls_per_client"])]))
    m = result["metrics"]
    print(f"\nleaked processes: {m['leaked_processes']}   /dev/shm segments left: {m['shm_left']}   "
          f"clients reporting: {m['clients_reporting']} of {m['clients']}   "
          f"replies through shared memory: {m['shm_replies']}")
    for r in result["rows"]:
        for kind, n in r["error_kinds"].items():
            print(f"  {r['label']} error x{n}: {kind}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench load", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="role", required=True)
    b = sub.add_parser("bench", help="run the load test (what `mupif-lite bench load` does)")
    b.add_argument("--clients", type=int, default=50, help="concurrent clients (default %(default)s)")
    b.add_argument("--seconds", type=float, default=30.0, help="duration of the load (default %(default)s)")
    b.add_argument("--processes", type=int, default=5, help="client processes the clients are spread over")
    b.add_argument("--rows", type=int, default=100, help="rows (x 3 floats) of the getField calls")
    b.add_argument("--large-rows", type=int, default=12000,
                   help="rows (x 3 floats) of the large getField, >= 256 KB so it goes through shared memory")
    b.add_argument("--large-every", type=int, default=10, help="every N-th call of a client is the large one (0: none)")
    b.add_argument("--reference-seconds", type=float, default=5.0, help="the one-client reference row (0: none)")
    b.add_argument("--json", help="write {rows, metrics, app, pids (of every process started), leaked_pids, shm_left_paths}")
    c = sub.add_parser("client", help="one client process (started by `bench`)")
    for opt in ("--connect", "--namespace", "--app"):
        c.add_argument(opt, required=True)
    c.add_argument("--threads", type=int, required=True)
    c.add_argument("--rows", type=int, required=True)
    c.add_argument("--large-rows", type=int, required=True)
    c.add_argument("--large-every", type=int, required=True)
    c.add_argument("--start-at", type=float, required=True)
    c.add_argument("--stop-at", type=float, required=True)
    c.add_argument("--index", type=int, default=0)
    args = p.parse_args(argv)
    if args.role == "client":
        return run_client(args)
    if args.large_every < 0:
        p.error(f"--large-every: expected 0 (none) or a positive integer, got {args.large_every}")
    for name in ("clients", "processes", "rows", "large_rows"):
        if getattr(args, name) < 1:
            p.error(f"--{name}: expected a positive integer, got {getattr(args, name)}")
    if args.seconds <= 0:
        p.error(f"--seconds: expected a positive duration, got {args.seconds}")
    from .transport import close_default_node
    try:
        result = run_bench(args.clients, args.seconds, min(args.processes, args.clients), args.rows,
                           args.reference_seconds, args.large_rows, args.large_every)
    finally:
        close_default_node()  # (already closed on success: the leak check runs after it)
    print_table(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({k: result[k] for k in ("rows", "metrics", "app", "pids", "leaked_pids", "shm_left_paths")}, f, indent=1)
    m = result["metrics"]
    return 0 if (m["errors"] == 0 and m["leaked_processes"] == 0 and m["shm_left"] == 0) else 1


if __name__ == "__main__":
    raise SystemExit(main())
