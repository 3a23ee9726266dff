"""Which Zenoh runtime layout keeps a local app reachable through a burst of fields around the shm thresholds,
and what a tiny call costs in each (transport.LOCAL_ZENOH_RUNTIME's choice).

    python3 -m bench.zenoh_runtime_burst --runs 3 --rounds 30

Each run is a fresh process (Zenoh reads $ZENOH_RUNTIME once per process), the layouts alternate run by run in
one window: ``one`` (all on one worker: the runtime that lost apps under load), ``rx`` (rx on its own pool) and
``tx`` (tx on its own pool, rx on the one worker). A run launches the echo app, does ``--rounds`` × 4 sizes of
setField + getField (just below / above SHM_PAYLOAD_MIN and SHM_REPLY_MIN), counts the calls that ended in
AppDied (from the first on, every call tends to), then times ``--pings`` tiny calls (p50, µs) and the CPU of both
processes per ping (workflow: process_time; app: /proc utime+stime). The ``one`` layout must lose an app in the
same window for a loss-free run of the others to count. One line of JSON per run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ONE_WORKER = "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), net: (handover: app), rx: (handover: app))"
LAYOUTS = {
    "one": ONE_WORKER,
    "rx": "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), net: (handover: app))",
    "tx": "(app: (worker_threads: 1), acc: (handover: app), rx: (handover: app), net: (handover: app))",
}


def one_run(rounds: int, pings: int) -> dict:
    import numpy as np

    from mupif_lite import AppDied, Field
    from mupif_lite.launch import Launcher, process_cpu_seconds
    from mupif_lite.transport import SHM_PAYLOAD_MIN, SHM_REPLY_MIN

    sizes = [SHM_PAYLOAD_MIN - 4096, SHM_PAYLOAD_MIN + 4096, SHM_REPLY_MIN - 4096, SHM_REPLY_MIN + 4096]
    lost, first_lost, calls = 0, None, 0
    with tempfile.TemporaryDirectory() as tmp, Launcher(tmp) as run:
        echo = run.start("echo", name=f"echo-burst-{os.getpid()}")
        echo.initialize(rows=4)
        pid = run.process(echo).proc.pid
        t0 = time.perf_counter()
        for i in range(rounds):
            for nbytes in sizes:
                values = np.random.default_rng(i).random((nbytes // 24, 3))
                for call in (lambda: echo.setField(Field("displacement", values)),
                             lambda: echo.getField("displacement", 0.0)):
                    calls += 1
                    try:
                        call()
                    except AppDied:
                        lost += 1
                        first_lost = calls if first_lost is None else first_lost
        burst_s = time.perf_counter() - t0
        lat, cpu_w, cpu_a = [], time.process_time(), process_cpu_seconds(pid)
        if not lost:
            for _ in range(pings):
                t = time.perf_counter()
                echo.ping()
                lat.append(time.perf_counter() - t)
        cpu_w, cpu_a = time.process_time() - cpu_w, process_cpu_seconds(pid) - cpu_a
        lat.sort()
        return {"calls": calls, "lost": lost, "first_lost": first_lost, "burst_s": round(burst_s, 2),
                "ping_p50_us": round(lat[len(lat) // 2] * 1e6, 1) if lat else None,
                "ping_cpu_us": [round(cpu_w / pings * 1e6, 1), round(cpu_a / pings * 1e6, 1)] if lat else None}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per layout (alternating)")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--pings", type=int, default=400)
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(one_run(a.rounds, a.pings)), flush=True)
        return
    for r in range(a.runs):
        for name in a.layouts:
            env = dict(os.environ, ZENOH_RUNTIME=LAYOUTS[name])
            load = os.getloadavg()[0]
            out = subprocess.run([sys.executable, "-m", "bench.zenoh_runtime_burst", "--child", "1",
                                  "--rounds", str(a.rounds), "--pings", str(a.pings)],
                                 env=env, capture_output=True, text=True, timeout=1800)
            line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else json.dumps({"error": out.stderr[-400:]})
            row = {"run": r, "layout": name, "load1": round(load, 2), **json.loads(line)}
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
