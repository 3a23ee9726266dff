"""Frames (mupif_lite.frames): exact round trips of what they carry, the codec for everything else, and
CodecError (never another exception) for any malformed frame."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mupif_lite import CodecError
from mupif_lite.frames import (ARGS_MAGIC, CALL_METHODS, REQUEST_MAGIC, VALUE_MAGIC, args_request_frame, decode_value,
                               encode_value, parse_args_request, parse_request, request_frame)

SETTINGS = settings(max_examples=200, deadline=None)
TOKEN = "0123456789abcdef"


@given(st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 63 - 1) | st.floats(allow_nan=True))
@SETTINGS
def test_scalars_round_trip_bit_for_bit(value):
    got = decode_value(encode_value(value))
    assert type(got) is type(value)
    if type(value) is float:
        assert struct.pack("<d", got) == struct.pack("<d", value)  # NaN payloads and the sign of zero survive
    else:
        assert got == value


@pytest.mark.parametrize("value", [2 ** 63, -2 ** 63 - 1, "text", [1.0], {"a": 1}, (1,), 1.5j])
def test_what_a_frame_cannot_carry_is_left_to_the_codec(value):
    assert encode_value(value) is None


@pytest.mark.parametrize("method", CALL_METHODS)
@pytest.mark.parametrize("token", ["", TOKEN])
def test_request_frames_name_the_method_and_the_token(method, token):
    assert parse_request(request_frame(method, token)) == (method, token)


def test_request_frames_refuse_unknown_methods_and_bad_tokens():
    with pytest.raises(CodecError, match="unknown method '__class__'"):
        request_frame("__class__", "")
    with pytest.raises(CodecError, match="0 or 16 characters"):
        request_frame("ping", "abc")


@pytest.mark.parametrize("frame, message", [
    (REQUEST_MAGIC, "expected 5 or 21 bytes"),
    (REQUEST_MAGIC + bytes([len(CALL_METHODS)]), f"method index {len(CALL_METHODS)} out of range"),
    (REQUEST_MAGIC + b"\xff", "out of range"),
    (REQUEST_MAGIC + b"\x00" + b"abc", "expected 5 or 21 bytes"),
    (REQUEST_MAGIC + b"\x00" + b"0123456789abcde\xff", "ASCII letters and digits"),
    (REQUEST_MAGIC + b"\x00" + b"0123456789abcde/", "ASCII letters and digits"),
])
def test_malformed_request_frames_raise_codec_error(frame, message):
    with pytest.raises(CodecError, match=message):
        parse_request(frame)


@pytest.mark.parametrize("frame", [
    VALUE_MAGIC, VALUE_MAGIC + b"x", VALUE_MAGIC + b"d" + b"\0" * 7, VALUE_MAGIC + b"d" + b"\0" * 9,
    VALUE_MAGIC + b"n\0", VALUE_MAGIC + b"q" + b"\0" * 8, VALUE_MAGIC + b"t" + b"\0" * 8])
def test_malformed_reply_frames_raise_codec_error(frame):
    with pytest.raises(CodecError, match="reply frame"):
        decode_value(frame)


@given(st.binary(max_size=24))
@SETTINGS
def test_any_bytes_after_a_magic_decode_or_raise_codec_error(tail):
    """Every tail either is a well-formed frame (then its value is the one packed) or raises CodecError."""
    try:
        value = decode_value(VALUE_MAGIC + tail)
    except CodecError:
        assert not (len(tail) == 9 and tail[:1] in b"di") and not (len(tail) == 1 and tail in (b"n", b"t", b"f"))
    else:
        assert encode_value(value) == VALUE_MAGIC + tail  # bit for bit, NaN payloads included
    try:
        method, token = parse_request(REQUEST_MAGIC + tail)
    except CodecError:
        assert not (len(tail) in (1, 17) and tail[0] < len(CALL_METHODS) and (len(tail) == 1 or tail[1:].isalnum()))
    else:
        assert request_frame(method, token) == REQUEST_MAGIC + tail


@pytest.mark.parametrize("args, kwargs", [(["displacement", 0.1, 0], {}), ([], {"rows": 3, "name": "a"}),
                                          ([[1, 2.5], {"mode": "add"}, None, True], {"x": [None]})])
def test_arguments_frames_round_trip(args, kwargs):
    frame = args_request_frame("getField", TOKEN, args, kwargs, ["h1", "h2"])
    assert parse_args_request(frame) == ("getField", TOKEN, args, kwargs, ["h1", "h2"])


@pytest.mark.parametrize("args, kwargs", [([float("nan")], {}), ([(1, 2)], {}), ([np.zeros(2)], {}), ([], {"$nd": 0}),
                                          ([{1: 2}], {}), ([2 ** 70 * 1.0, object()], {})])
def test_arguments_that_need_the_codec_get_no_frame(args, kwargs):
    assert args_request_frame("getField", "", args, kwargs, []) is None
    assert args_request_frame("__class__", "", [1], {}, []) is None  # unknown: the codec's request, the server's error


@pytest.mark.parametrize("frame, message", [
    (ARGS_MAGIC + b"\x00", "shorter than its 6-byte prefix"),
    (ARGS_MAGIC + bytes([len(CALL_METHODS), 0]) + b"[[],{},[]]", "out of range"),
    (ARGS_MAGIC + b"\x00\x05abcde[[],{},[]]", "token length 5"),
    (ARGS_MAGIC + b"\x00\x10" + b"0123456789abcde", "frame too short"),
    (ARGS_MAGIC + b"\x00\x10" + b"0123456789abcde\xff" + b"[[],{},[]]", "ASCII letters and digits"),
    (ARGS_MAGIC + b"\x00\x00" + b"[[],{},[]", "not valid UTF-8 JSON"),
    (ARGS_MAGIC + b"\x00\x00" + b"\xff", "not valid UTF-8 JSON"),
    (ARGS_MAGIC + b"\x00\x00" + b"[[],{},[]] x", "not valid UTF-8 JSON"),
    (ARGS_MAGIC + b"\x00\x00" + b"[" * 100000, "not valid UTF-8 JSON"),
    (ARGS_MAGIC + b"\x00\x00" + b"[[],[],[]]", "expected \\[args"),
    (ARGS_MAGIC + b"\x00\x00" + b"[[],{},[1]]", "expected \\[args"),
    (ARGS_MAGIC + b"\x00\x00" + b"{}", "expected \\[args"),
])
def test_malformed_arguments_frames_raise_codec_error(frame, message):
    with pytest.raises(CodecError, match=message):
        parse_args_request(frame)


@given(st.binary(max_size=40))
@SETTINGS
def test_any_bytes_after_the_arguments_magic_parse_or_raise_codec_error(tail):
    try:
        method, token, args, kwargs, meshes = parse_args_request(ARGS_MAGIC + tail)
    except CodecError:
        return
    assert method in CALL_METHODS and type(args) is list and type(kwargs) is dict and all(type(h) is str for h in meshes)


def test_an_arguments_frame_with_a_dollar_key_from_a_hostile_sender_is_refused_naming_the_key():
    """Our senders never frame a '$' key (the codec refuses it); a frame that has one is refused, wherever the key
    is, while '$' in strings is fine."""
    head = ARGS_MAGIC + bytes((CALL_METHODS.index("initialize"), 0))
    for body in (b'[[],{"opts":{"$nd":0}},[]]', b'[[{"a":[{"$t":[1]}]}],{},[]]', b'[[],{"$rows":3},[]]'):
        with pytest.raises(CodecError, match=r"arguments frame: dict keys must not start with '\$' \('\$\w+'\)"):
            parse_args_request(head + body)
    assert parse_args_request(head + b'[["$x"],{"k":"$y"},[]]')[2:4] == (["$x"], {"k": "$y"})
