"""The transport benchmark's references move the bytes they claim, and the bench reports the metrics
README names (a short run: speed is read from the table, never asserted)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


def test_the_references_run_and_the_bench_reports_its_metrics(tmp_path):
    pytest.importorskip("Pyro5", reason="the bench extra (pip install '.[bench]'; install.sh --full) is not installed")
    out = tmp_path / "bench.json"
    run = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "bench", "transport", "--sizes", "8KB", "800KB",
                          "--rpc-calls", "100", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    result = json.loads(out.read_text())
    patterns = ["getField", "getField new", "getField copy", "setField"]
    assert [(r["pattern"], r["size"]) for r in result["rows"]] == [(p, s) for s in ("8KB", "800KB") for p in patterns]
    for row in result["rows"]:
        assert row["api_MBps"] > 0 and row["tcp_MBps"] > 0
        if row["pattern"] in ("getField", "setField"):  # the naive socket and Pyro5 move the same bytes as these
            assert all(row[k] > 0 for k in ("tcp_naive_MBps", "pyro5_list_MBps", "pyro5_bytes_MBps"))
    m = result["metrics"]
    for key in ("getfield_800KB_ratio", "getfield_new_800KB_ratio", "getfield_copy_800KB_ratio", "getfield_800KB_vs_pyro5",
                "rpc_p50_us", "zenoh_rpc_p50_us", "rpc_p50_ratio", "rpc_codec_us",
                "rpc_overhead_us", "pyro5_rpc_p50_us", "rpc_p50_vs_pyro5", "tcp_rpc_p50_us"):
        assert key in m, key
    assert m["rpc_p50_ratio"] == pytest.approx(m["rpc_p50_us"] / m["zenoh_rpc_p50_us"])
    assert "rpc_p50_ratio" in run.stdout and "Pyro5" in run.stdout
