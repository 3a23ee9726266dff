"""A reply that cannot be encoded or sent gives its shared-memory chunk and the tickets of its lent output arrays
back at once (not at their 60 s pick-up deadline), the caller gets an error naming what failed, and the app answers
the next call. In-process app and caller on one router node (one arena: its bytes in use count both sides)."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
import zenoh

from mupif_lite import CodecError, Field
from mupif_lite import codec
from mupif_lite.echo_app import EchoApp
from mupif_lite.server import Server, serve
from mupif_lite.transport import Node, TransportConfig, connect, free_tcp_port

ROWS = 20_000  # 480 KB of displacement: over the 256 KB reply threshold, so it is lent


@pytest.fixture
def served():
    node = Node(TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]))
    app = EchoApp()
    server = serve(app, f"echo-fail-{os.getpid()}", node)
    app.initialize(rows=ROWS)  # after serve: its displacement is an output array in the node's arena
    app.fields["external_force"] = Field("external_force", np.ones((ROWS, 3)))  # not an output array: copied
    proxy = connect(server.name, node)
    try:
        yield node, app, proxy
    finally:
        server.close()
        node.close()


def _outstanding(node: Node) -> tuple[int, int]:
    arena = node.shm_arena()
    return arena.in_use(), len(arena._tickets)


def _both_fields(proxy):
    return proxy.batch([("getField", "displacement", 0.0), ("getField", "external_force", 0.0)])


def test_the_reply_path_lends_the_output_array_and_copies_the_other(served):
    """The premise of the tests below: one ticket and one chunk go out with this reply, both come back once the
    caller lets go."""
    node, app, proxy = served
    before = _outstanding(node)
    u, f = _both_fields(proxy)
    lent = node.shm_arena().lent
    assert lent >= 1 and _outstanding(node)[1] == before[1] + 1 and _outstanding(node)[0] > before[0]
    assert u.values[1, 0] == 3.0 and f.values[0, 0] == 1.0
    del u, f
    deadline = time.monotonic() + 5.0  # the app marks the chunk filled after the caller may have read it
    while _outstanding(node) != before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert _outstanding(node) == before


def test_a_reply_whose_encoding_fails_after_the_lend_gives_its_ticket_and_chunk_back_at_once(served, monkeypatch):
    node, app, proxy = served
    before = _outstanding(node)
    real = codec.json_bytes

    def refuse_shm_headers(obj):  # the header that names the lent ticket and the chunk: written after both
        if type(obj) is dict and "buffers" in obj and any("shm" in d for d in obj["buffers"]):
            raise ValueError("no header today")
        return real(obj)
    monkeypatch.setattr(codec, "json_bytes", refuse_shm_headers)
    with pytest.raises(CodecError, match="the result of batch cannot be sent: ValueError: no header today"):
        _both_fields(proxy)
    assert _outstanding(node) == before      # no waiting: the ticket and the chunk are free again
    monkeypatch.undo()
    u, f = _both_fields(proxy)               # the app still answers, through shared memory again
    assert u.values[-1, 2] == 3 * ROWS - 1 and f.values.shape == (ROWS, 3)


def test_a_reply_zenoh_refuses_gives_its_ticket_and_chunk_back_and_tells_the_caller(served, monkeypatch):
    node, app, proxy = served
    before = _outstanding(node)
    real = Server._send_reply
    failures = []

    def refuse_first(query, out, deferred):  # Zenoh refusing the reply, as Query.reply raises
        if not failures:
            failures.append(len(out))
            raise zenoh.ZError("refused")
        real(query, out, deferred)
    monkeypatch.setattr(Server, "_send_reply", staticmethod(refuse_first))
    with pytest.raises(CodecError, match=r"the reply to batch \(\d+ bytes\) could not be sent: ZError: refused"):
        _both_fields(proxy)
    assert len(failures) == 1 and _outstanding(node) == before
    u, f = _both_fields(proxy)
    assert u.values[1, 0] == 3.0 and f.values.shape == (ROWS, 3)


def test_a_value_the_codec_refuses_beside_a_lent_array_takes_no_ticket(served):
    """The codec walks the whole result before it lends anything: a refused value costs no ticket."""
    node, app, proxy = served
    before = _outstanding(node)
    app.fields["stress"] = Field("displacement", app.fields["displacement"].values, meta={"$x": 1})
    with pytest.raises(CodecError, match=r"the result of batch cannot be sent: dict keys must not start with '\$'"):
        proxy.batch([("getField", "displacement", 0.0), ("getField", "stress", 0.0)])
    assert _outstanding(node) == before
    assert proxy.getCriticalTimeStep() == 0.5


def test_a_request_zenoh_refuses_gives_its_chunk_back(served, monkeypatch):
    """The caller's side: a large setField's chunk (no pick-up deadline) comes back when the query cannot be sent."""
    node, app, proxy = served
    big = Field("external_force", np.full((ROWS, 3), 2.0))  # 480 KB: over the 64 KB request threshold
    before = node.shm_in_use()

    def refuse(payload, timeout):
        raise zenoh.ZError("refused")
    monkeypatch.setattr(proxy, "_send", refuse)
    with pytest.raises(zenoh.ZError, match="refused"):
        proxy.setField(big)
    assert node.shm_in_use() == before
    monkeypatch.undo()
    sent = node.shm_sent
    proxy.setField(big)
    assert node.shm_sent == sent + 1 and app.fields["external_force"].values[0, 0] == 2.0
