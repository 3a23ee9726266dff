"""Dict keys starting with '$' (the codec's tags) over real Zenoh: a caller refuses them before sending, naming the
app, method, argument and key, whichever packing path the call would take; an app refuses a frame that has one
(a hostile or broken sender) with an error reply and keeps serving; a result that has one gets an error reply
naming the method, and the app answers the next call."""
from __future__ import annotations

import os

import numpy as np
import pytest

from mupif_lite import CodecError, Field, TimeStep
from mupif_lite.call_frames import call_frame
from mupif_lite.codec import decode, encode
from mupif_lite.echo_app import EchoApp
from mupif_lite.frames import ARGS_MAGIC, CALL_METHODS
from mupif_lite.server import serve
from mupif_lite.transport import connect, rpc_key

KEY_ERROR = r"dict keys must not start with '\$' \('\$nd'\)"


def test_a_dollar_key_is_refused_on_the_callers_side_naming_the_method_argument_and_key(echo, monkeypatch):
    def nothing_may_be_sent(*args, **kwargs):
        raise AssertionError("a call with a '$' key was sent")
    monkeypatch.setattr(echo, "_send", nothing_may_be_sent)
    name = echo.name
    cases = [  # each would have taken another path: plain JSON frame, call frame key by key, Field meta, batch
        (lambda: echo.initialize(opts={"$nd": 0}), f"{name}.initialize: keyword argument 'opts': cannot be sent"),
        (lambda: echo.initialize(opts={"$nd": [np.zeros(2)]}), f"{name}.initialize: keyword argument 'opts'"),
        (lambda: echo.setField(Field("displacement", np.zeros((2, 3)), meta={"$nd": 1})),
         f"{name}.setField: argument 0 \\(field\\): cannot be sent"),
        (lambda: echo.batch([("solveStep", TimeStep(1, 1.0, 1.0)), ("initialize", {"opts": {"a": {"$nd": 1}}})]),
         f"{name}.batch: batch call 1 \\(initialize\\), keyword argument 'opts'"),
        (lambda: echo.start("getField", "displacement", 0.0, {"$nd": 0}), f"{name}.getField: argument 2 \\(objectID\\)"),
    ]
    for call, where in cases:
        with pytest.raises(CodecError, match=f"{where}.*{KEY_ERROR}"):
            call()
    monkeypatch.undo()
    assert echo.getField("displacement", 0.0).values.shape == (4, 3)


def test_a_frame_with_a_dollar_key_gets_an_error_reply_and_the_app_keeps_serving(run, echo):
    session, key = run.node.session, rpc_key(run.node.namespace, echo.name)
    init = bytes((CALL_METHODS.index("initialize"),))
    hostile = [
        ARGS_MAGIC + init + b'\x00[[],{"opts":{"$nd":0}},[]]',                                     # plain arguments
        call_frame("initialize", "", [], {"opts": {"Xnd": [np.zeros(2)]}}, []).replace(b"\x03\0\0\0Xnd", b"\x03\0\0\0$nd"),
        call_frame("initialize", "", [], {"opts": {"Xnd": 0}}, []).replace(b'"Xnd"', b'"$nd"'),   # its JSON value
        encode({"method": "initialize", "args": [], "kwargs": {"opts": {"Xnd": 0, "b": [np.zeros(1)]}},
                "meshes": []}).replace(b'"Xnd"', b'"$nd"'),                                         # the codec's request
    ]
    for payload in hostile:
        replies = list(session.get(key, payload=payload, timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        error = decode(replies[0].ok.payload.to_bytes())["error"]
        assert error["type"] == "CodecError" and "'$nd'" in error["message"], error  # not the app's InvalidInput
        assert echo.getCriticalTimeStep() == 0.5
    assert echo.getField("displacement", 0.0).values.shape == (4, 3)  # initialize(rows=4) still holds


def test_a_result_with_a_dollar_key_gets_an_error_reply_naming_the_method(run):
    app = EchoApp()
    app.initialize(rows=2)
    app.fields["external_force"] = Field("external_force", np.ones((2, 3)), meta={"$nd": 0})
    server = serve(app, f"echo-result-{os.getpid()}", run.node)
    try:
        proxy = connect(server.name, run.node)
        with pytest.raises(CodecError, match=f"{server.name}: the result of getField cannot be sent: {KEY_ERROR}"):
            proxy.getField("external_force", 0.0)
        assert proxy.getField("displacement", 0.0).values.tolist() == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    finally:
        server.close()
