"""A process that served an app exits cleanly whether it closed its server, its node, both or neither. Before the
node waited for its serving threads (and closed itself at exit when nobody had), a process that had answered a
call and then exited with only its server closed, or nothing closed, aborted at interpreter exit with glibc's
"FATAL: exception not rethrown" (SIGABRT; 6 of 6 runs each): the daemon serving thread, coming back
from Zenoh's recv during finalisation, was ended by a forced unwind through Zenoh's frames. Undeclaring the
queryable alone does not always end that recv (in about half the runs it was still waiting 2 s later); closing
the session does."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

_ROOT = str(Path(__file__).resolve().parents[2])
_SERVE_ONE_CALL_AND_EXIT = """
from mupif_lite.echo_app import EchoApp
from mupif_lite.frames import decode_value, request_frame
from mupif_lite.server import serve
from mupif_lite.transport import Node, TransportConfig, free_tcp_port, rpc_key
node = Node(TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
app = EchoApp()
server = serve(app, "shutdown-probe", node)
app.initialize(rows=2)
node.wait_for_app("shutdown-probe", 10.0)
replies = node.session.get(rpc_key(node.namespace, "shutdown-probe"), payload=request_frame("getCriticalTimeStep", ""),
                           timeout=10.0)
assert [decode_value(r.ok.payload.to_bytes()) for r in replies] == [0.5]
{close}
print("closed", flush=True)
"""


@pytest.mark.parametrize("close", ["server.close()", "", "server.close(); node.close()", "node.close()"])
def test_a_process_that_served_a_call_exits_without_aborting(close):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([_ROOT] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    for _ in range(3):
        done = subprocess.run([sys.executable, "-c", _SERVE_ONE_CALL_AND_EXIT.replace("{close}", close)], env=env, capture_output=True, text=True,
                              timeout=60)
        assert done.stdout == "closed\n"
        assert done.returncode == 0 and "not rethrown" not in done.stderr, (done.returncode, done.stderr[-500:])
