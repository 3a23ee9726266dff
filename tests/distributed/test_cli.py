"""The mupif-lite command: router, serve, ps and --help, as a user runs them (real processes)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from mupif_lite.transport import free_tcp_port
from procs import cmdline

CLI = [sys.executable, "-m", "mupif_lite.cli"]


@pytest.mark.parametrize("args", [["--help"], ["router", "--help"], ["serve", "--help"], ["serve", "echo", "--help"],
                                  ["ps", "--help"], ["run", "--help"], ["bench", "--help"], ["fem", "--help"],
                                  ["dem", "--help"], ["bench", "transport", "--help"]])
def test_every_command_has_help(args):
    out = subprocess.run(CLI + args, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower()


def test_router_serve_and_ps_list_the_live_app():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = dict(os.environ, MUPIF_LITE_NAMESPACE=f"clitest{os.getpid()}")
    router = subprocess.Popen(CLI + ["router", "--listen", endpoint], env=env, stdout=subprocess.PIPE, text=True)
    app = None
    try:
        assert "listening" in router.stdout.readline()
        app = subprocess.Popen(CLI + ["serve", "echo", "--name", "cli-echo", "--connect", endpoint], env=env,
                               stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        listed = ""
        while time.monotonic() < deadline and "cli-echo" not in listed:
            listed = subprocess.run(CLI + ["ps", "--connect", endpoint], env=env, capture_output=True, text=True,
                                    timeout=30).stdout
            time.sleep(0.2)
        assert "cli-echo" in listed
        by_env = subprocess.run(CLI + ["ps"], env=dict(env, MUPIF_LITE_CONNECT=endpoint), capture_output=True,
                                text=True, timeout=30)   # the router from MUPIF_LITE_CONNECT, as README says
        assert by_env.stdout.split() == ["cli-echo"], by_env.stderr
        app.send_signal(signal.SIGTERM)  # `serve` execs the app: the signal reaches it, nothing is left behind
        rc = app.wait(10)                # raises TimeoutExpired if it did not stop
        err = app.stderr.read()
        # the app's own clean stop (SIGTERM -> SystemExit -> exit 0, its log says so); a CLI parent killed
        # by the signal would give -15 and leave the app running
        assert rc == 0, err
        assert "cli-echo stopped after" in err, err
        assert not [pid for pid in os.listdir("/proc") if "--name cli-echo" in cmdline(pid)]
    finally:
        for p in (app, router):
            if p is not None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
