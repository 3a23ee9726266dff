"""The load test with the issue's numbers: 50 concurrent clients (5 processes x 10 threads, each thread its own
proxy) calling one served echo app for 30 s through `mupif-lite bench load` (tiny calls, small fields and, every
10th call, a 288 KB field through shared memory): no error, every client made calls,
no process and no /dev/shm segment left behind (checked here as well as by the bench itself)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mupif_lite.shm import all_segments
from procs import cmdline


@pytest.mark.slow
def test_fifty_clients_for_thirty_seconds_no_errors_no_leftovers(tmp_path):
    out_json = tmp_path / "load.json"
    shm_before = all_segments()
    bench = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "bench", "load", "--clients", "50", "--seconds",
                            "30", "--processes", "5", "--json", str(out_json)], capture_output=True, text=True,
                           timeout=30 + 90 + 120)   # the bench's own kill margin plus start-up: bounded
    assert bench.returncode == 0, bench.stdout + bench.stderr
    result = json.loads(out_json.read_text())
    m = result["metrics"]
    assert m["errors"] == 0, result["rows"][-1]["error_kinds"]
    assert m["clients"] == 50 and m["clients_reporting"] == 50 and m["processes"] == 5
    assert m["min_calls_per_client"] > 0          # every one of the 50 clients got answers (fairness floor)
    assert m["calls"] > 0 and m["calls_per_s"] > 0 and m["p99_us"] >= m["p50_us"] > 0
    assert m["shm_replies"] > 0                   # every 10th call's 288 KB field came through the app's arena
    assert m["leaked_processes"] == 0 and m["shm_left"] == 0
    pids = set(result["pids"])
    assert len(pids) == 1 + 1 + 5                 # the echo app, the reference client, the 5 load clients
    assert not [p for p in pids if os.path.exists(f"/proc/{p}") and "bench_load" in cmdline(str(p))]
    assert not [p for p in os.listdir("/proc") if p.isdigit() and f"load-echo-{bench_pid(result)}" in cmdline(p)]
    left = [s for s in all_segments() - shm_before if any(f"mupif-lite-{p}-" in s for p in pids)]
    assert not left, left
    assert "calls/s" in bench.stdout and "p99 ms" in bench.stdout   # the printed table


def bench_pid(result: dict) -> str:
    """The bench process's pid, from the app name it gave its echo app (``load-echo-<pid>``)."""
    return str(result["app"]).rsplit("-", 1)[1]
