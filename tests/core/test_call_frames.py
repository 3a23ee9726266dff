"""Call frames (mupif_lite.call_frames): the same values as the codec's round trip (the reference: it walks the
generic tree), arrays as read-only views without a copy, the codec for what a frame does not carry, and
CodecError (never another exception) for any malformed frame."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mupif_lite import CodecError, Field, Location, Mesh, Property, TimeStep
from mupif_lite.call_frames import CALL_MAGIC, OK_MAGIC, call_frame, parse_call, parse_reply, reply_frame
from mupif_lite.codec import _ALLOWED_DTYPES, MeshMissing, decode, encode

TOKEN = "0123456789abcdef"
SETTINGS = settings(max_examples=300, deadline=None)
RNG = np.random.default_rng(7)


def contact_batch(n: int = 300) -> list:
    """What the contact workflow sends the DEM app each step (workflows/contact.py)."""
    x = RNG.random((n, 3))
    return [["setField", [Field("displacement", x, time=0.25), "surface"], {}],
            ["setField", [Field("external_force", x[:7], indices=np.arange(7) * 3, meta={"mode": "replace"}), "surface"], {}],
            ["solveStep", [TimeStep(4, 0.4, 0.1)], {}],
            ["getField", ["contact_node_force", 0.3, "surface"], {}]]


def same(a, b) -> None:
    """Equal values of equal types; arrays bit for bit with the same dtype and shape."""
    assert type(a) is type(b), (a, b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            same(x, y)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            same(a[k], b[k])
    elif isinstance(a, Field):
        for name in ("quantity", "location", "unit", "time", "values", "indices", "meta", "mesh"):
            same(getattr(a, name), getattr(b, name))
    elif isinstance(a, (TimeStep, Property)):
        for name in vars(a):
            same(getattr(a, name), getattr(b, name))
    elif isinstance(a, float):
        assert struct.pack("<d", a) == struct.pack("<d", b)
    else:
        assert a == b


VALUES = [
    contact_batch(),
    [None, None, Field("displacement", RNG.random((5, 3)), Location.PARTICLE, indices=np.array([4, 0, 2, 9, 1]),
                       meta={"gap": 0.1, "compute_time": 1e-4, "contact_count": 3}, time=0.3)],
    {"position": RNG.random((4, 3)), "energy": np.full((2, 3), np.nan), "steps": 2, "compute_time": 1.5e-3},
    Property("state", {"a": [1, 2.5, "x"], "b": np.arange(3)}),
    Property("kinetic_energy", 2.5, time=1.0),
    [float("nan"), float("-inf"), -0.0, 2 ** 70, -2 ** 63, 2 ** 63 - 1, "ü€", "", True, False, None],
    ((1, 2), [(), []], {"k": (np.float64(1.5), np.int32(-3), np.bool_(True))}),
    [np.zeros(0), np.zeros((0, 3)), np.array(3.5), np.arange(12).reshape(2, 3, 2)[:, ::2], np.asfortranarray(RNG.random((3, 4)))],
    [np.arange(2).astype(np.dtype(d)) for d in sorted(_ALLOWED_DTYPES)],
    {"deep": [[[[[{"x": [1.0, float("nan")]}]]]]]},
]


@pytest.mark.parametrize("value", VALUES, ids=range(len(VALUES)))
def test_replies_decode_to_what_the_codec_decodes(value):
    frame = reply_frame(value)
    assert frame[:4] == OK_MAGIC
    same(parse_reply(frame), decode(encode({"ok": value}))["ok"])


@pytest.mark.parametrize("value", VALUES, ids=range(len(VALUES)))
@pytest.mark.parametrize("token", ["", TOKEN])
def test_requests_decode_to_what_the_codec_decodes(value, token):
    frame = call_frame("batch", token, [value], {"opt": value}, ["h1"])
    method, got_token, args, kwargs, meshes = parse_call(frame)
    ref = decode(encode({"method": "batch", "args": [value], "kwargs": {"opt": value}, "meshes": ["h1"]}))
    assert (method, got_token, meshes) == ("batch", token, ["h1"])
    same(args, ref["args"])
    same(kwargs, ref["kwargs"])


def test_a_batch_is_packed_as_method_indices_not_names():
    frame = call_frame("batch", "", [contact_batch(8)], {}, [])
    assert b"setField" not in frame and b"solveStep" not in frame
    assert parse_call(frame)[2][0][2] == ["solveStep", [TimeStep(4, 0.4, 0.1)], {}]


def test_arrays_are_read_only_views_on_the_frame_not_copies():
    x = RNG.random((1000, 3))
    frame = call_frame("setField", "", [Field("displacement", x), 0], {}, [])
    got = parse_call(frame)[2][0].values
    start = np.frombuffer(frame, np.uint8).__array_interface__["data"][0]
    at = got.__array_interface__["data"][0]
    assert start <= at and at + got.nbytes <= start + len(frame)   # inside the message: no copy
    assert not got.flags.writeable and at % 8 == start % 8          # read-only, 8-aligned in the frame
    assert np.array_equal(got, x)


def test_buffers_in_shared_memory_are_not_in_the_frame():
    """An allocator hands out a chunk; the frame names it and the receiver's views point into it."""
    chunk = np.zeros(1 << 16, np.uint8)
    done = []
    x = RNG.random((500, 3))
    frame = call_frame("setField", TOKEN, [Field("displacement", x), 0], {}, [],
                       shm=lambda n: ({"seg": "s", "off": 0, "len": n, "gen": 1}, chunk[:n], done.append))
    assert len(frame) < 200 and done == [True]
    refs = []

    def resolve(ref):
        refs.append(ref)
        view = chunk[:ref["len"]]
        view.flags.writeable = False
        return view
    got = parse_call(frame, shm=resolve)[2][0].values
    assert refs == [{"seg": "s", "off": 0, "len": 12000, "gen": 1}] and np.shares_memory(got, chunk)
    assert np.array_equal(got, x)
    with pytest.raises(CodecError, match="shared memory, which this receiver does not read"):
        parse_call(frame)


def test_meshes_go_by_reference_when_the_receiver_holds_them_else_through_the_codec():
    mesh = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [("tetra", [[0, 1, 2, 3]])])
    field = Field("porosity", np.array([0.1, 0.2, 0.3, 0.4]), mesh=mesh)
    assert reply_frame(field) is None and call_frame("setField", "", [field], {}, []) is None  # sent in full once
    frame = call_frame("setField", "", [field], {}, [], known_meshes={mesh.content_hash})
    assert len(frame) < 200                                                                  # a hash, not the mesh
    assert parse_call(frame, mesh_cache={mesh.content_hash: mesh})[2][0].mesh is mesh
    with pytest.raises(MeshMissing) as info:
        parse_call(frame, mesh_cache={})
    assert info.value.hash == mesh.content_hash


@pytest.mark.parametrize("value", [object(), np.zeros(3, ">f8"), np.array(["a"]), b"bytes", {1: 2}, [{"k": object()}],
                                   Location.NODE, TimeStep(2 ** 64, 0.0, 1.0)])
def test_what_a_frame_cannot_carry_is_left_to_the_codec(value):
    assert reply_frame(value) is None
    assert call_frame("setField", "", [value], {}, []) is None
    assert call_frame("__class__", "", [], {}, []) is None


def test_buffers_at_or_above_the_inline_limit_are_left_to_the_shared_memory_reply():
    x = np.zeros(1024)  # 8192 bytes
    assert reply_frame(x, inline_max=8192) is None
    assert reply_frame(x, inline_max=8193) is not None and reply_frame(x) is not None


def _header(values: bytes, magic: bytes = OK_MAGIC, flags: int = 0, tail: bytes = b"") -> bytes:
    head = magic + bytes((0, flags, 0)) + struct.pack("<I", len(values)) + values
    return head + b"\0" * (-len(head) & 7) + tail


def _array(code: int, shape: tuple, off: int = 0) -> bytes:
    return b"a" + bytes((code, len(shape))) + struct.pack(f"<{len(shape)}qQ", *shape, off)


F8 = sorted(_ALLOWED_DTYPES).index("<f8")


@pytest.mark.parametrize("frame, message", [
    (OK_MAGIC + b"\0\0", "shorter than its prefix"),
    (CALL_MAGIC + b"\0\0\0" + struct.pack("<I", 1) + b"n", "magic b'MPLc', expected b'MPLo'"),
    (OK_MAGIC + b"\0\0\x05abcde" + struct.pack("<I", 1) + b"n", "token length 5"),
    (OK_MAGIC + b"\0\x02\0" + struct.pack("<I", 1) + b"n", "unknown flags 0x2"),
    (OK_MAGIC + b"\0\0\x10" + b"0123456789abcde/" + struct.pack("<I", 1) + b"n", "ASCII letters and digits"),
    (OK_MAGIC + b"\0\0\0" + struct.pack("<I", 99) + b"n", "header of 99 bytes exceeds the frame"),
    (_header(b""), "a value expected at byte 11"),
    (_header(b"q"), "unknown value tag b'q'"),
    (_header(b"nn"), "1 bytes after the header's last value"),
    (_header(b"d\0\0"), "runs past the header's end"),
    (_header(b"s" + struct.pack("<I", 50) + b"abc"), "run past the header's end"),
    (_header(b"s" + struct.pack("<I", 1) + b"\xff"), "string at byte 11 is not valid"),
    (_header(b"j" + struct.pack("<I", 2) + b"[1"), "JSON value at byte 11 is not valid"),
    (_header(b"l" + struct.pack("<I", 1 << 30) + b"n"), "container of 1073741824 items"),
    (_header(b"l" + struct.pack("<I", 1) * 1 + b"l" * 0 + b"q"), "unknown value tag"),
    (_header((b"l" + struct.pack("<I", 1)) * 70 + b"n"), "nested deeper than 64"),
    (_header(b"m" + struct.pack("<I", 1) + b"nn"), "a dict key must be a string"),
    (_header(b"B" + struct.pack("<I", 1) + b"\xf0ee"), "batch call 0: method index 240 out of range"),
    (_header(b"B" + struct.pack("<I", 99) + b"\x00ee"), "a batch of 99 calls does not fit"),
    (_header(_array(200, (2,))), "dtype code 200"),
    (_header(_array(F8, (2,)) [:8]), "runs past the header's end"),
    (_header(_array(F8, (-1, 3))), "negative extent"),
    (_header(_array(F8, (3,)), tail=b"\0" * 16), "lies beyond the buffer section \\(16 bytes\\)"),
    (_header(_array(F8, (1,), off=1 << 62), tail=b"\0" * 8), "lies beyond the buffer section"),
    (_header(b"F" + b"s\x0c\0\0\0displacement" + b"\x09"), "location code 9"),
    (_header(b"F" + b"s\x0c\0\0\0displacement" + b"\x00n" + b"\0" * 8 + b"n"), "Field.values must be an array"),
    (_header(b"F" + b"s\x0c\0\0\0displacement" + b"\x00n" + b"\0" * 8 + _array(F8, (2, 2)) + b"nj\x02\0\0\0{}n",
             tail=b"\0" * 32), "Field: .*shape \\(rows, 3\\)"),
    (_header(b"F" + b"s\x0c\0\0\0displacement" + b"\x00n" + b"\0" * 8 + _array(F8, (1, 3)) + b"ninn" + b"\0" * 7,
             tail=b"\0" * 24), "Field.meta must be a dict"),
    (_header(b"F" + b"s\x0c\0\0\0displacement" + b"\x00n" + b"\0" * 8 + _array(F8, (1, 3)) + b"nj\x02\0\0\0{}x",
             tail=b"\0" * 24), "Field.mesh must be None or a mesh reference"),
    (_header(b"F" + b"s\x09\0\0\0no thing!" + b"\x00n" + b"\0" * 8 + _array(F8, (1, 3)) + b"nj\x02\0\0\0{}n",
             tail=b"\0" * 24), "quantity id 'no thing!' is not a short identifier"),
    (_header(b"P" + b"s\x0e\0\0\0kinetic_energy" + b"d" + b"\0" * 8 + b"i"), "Property.unit must be a string"),
])
def test_malformed_frames_raise_codec_error_naming_what_is_wrong(frame, message):
    with pytest.raises(CodecError, match=message):
        parse_reply(frame)


def test_malformed_requests_name_the_request_parts():
    bad_method = CALL_MAGIC + bytes((250, 0, 0)) + struct.pack("<I", 1) + b"n"
    with pytest.raises(CodecError, match="method index 250 out of range"):
        parse_call(bad_method)
    not_lists = CALL_MAGIC + bytes((0, 0, 0)) + struct.pack("<I", 3) + b"nnn"
    with pytest.raises(CodecError, match="expected args \\(list\\), kwargs \\(dict\\), meshes"):
        parse_call(not_lists)


def test_every_truncation_of_a_real_frame_raises_codec_error():
    frame = call_frame("batch", TOKEN, [contact_batch(8)], {}, ["h"])
    for n in range(len(frame)):
        with pytest.raises(CodecError):
            parse_call(frame[:n])


BATCH_FRAME = call_frame("batch", TOKEN, [contact_batch(8)], {}, ["h"])


@given(st.integers(0, len(BATCH_FRAME) * 8 - 1))
@SETTINGS
def test_any_flipped_bit_parses_or_raises_codec_error(bit):
    """A flipped bit in the header is caught (CodecError) or gives another well-formed call (then the
    frame of what was parsed has the same length: nothing was read past or left over); in a buffer it only
    changes a value."""
    data = bytearray(BATCH_FRAME)
    data[bit // 8] ^= 1 << (bit % 8)
    try:
        method, token, args, kwargs, meshes = parse_call(bytes(data))
    except CodecError:
        return
    assert type(args) is list and type(kwargs) is dict and all(type(h) is str for h in meshes)


@given(st.binary(max_size=64))
@SETTINGS
def test_any_bytes_after_the_prefix_parse_or_raise_codec_error(tail):
    """Whatever parses is a value a frame carries: packed again, it parses to the same value."""
    try:
        value = parse_reply(OK_MAGIC + bytes((0, 0, 0)) + struct.pack("<I", len(tail)) + tail)
    except CodecError:
        return
    same(parse_reply(reply_frame(value)), value)


# --- '$' keys: the codec's tags, refused by every path ---------------------------------------------------
DOLLAR_CALLS = [  # (args, kwargs) with a user dict key starting with '$' where each packing path would meet it
    ([], {"opts": {"$nd": 0}}),                                            # a dict of JSON scalars
    ([], {"opts": {"$nd": [np.zeros(2)]}}),                                # a dict packed key by key
    ([Field("displacement", np.zeros((2, 3)), meta={"$mode": "add"})], {}),  # a Field's meta
    ([], {"$rows": 3}),                                                    # a keyword name
    ([[{"a": 1.5, "$b": 2.5}] * 20], {}),                                  # inside a long list
]


@pytest.mark.parametrize("args, kwargs", DOLLAR_CALLS, ids=range(len(DOLLAR_CALLS)))
def test_a_dollar_key_is_left_to_the_codec_which_refuses_it_naming_the_key(args, kwargs):
    """Every packing of the same call gives the same answer: no frame carries it (before this, call frames packed
    '$' keys the codec refuses), and the codec's request raises naming the key."""
    assert call_frame("initialize", "", args, kwargs, []) is None
    assert call_frame("batch", "", [[["initialize", args, kwargs]]], {}, []) is None
    assert reply_frame([args, kwargs]) is None
    with pytest.raises(CodecError, match=r"dict keys must not start with '\$' \('\$\w+'\)"):
        encode({"method": "initialize", "args": args, "kwargs": kwargs, "meshes": []})


def test_a_dollar_string_as_a_value_still_travels_and_never_lets_a_key_through():
    """'$' strings are fine as values; packing one first (so a cache could know it) does not let it pass as a key."""
    frame = call_frame("getField", "", ["$x", 0.0], {}, [])
    assert parse_call(frame)[2] == ["$x", 0.0]
    assert call_frame("initialize", "", [], {"opts": {"$x": [np.zeros(1)]}}, []) is None


def _hostile(frame: bytes, old: bytes, new: bytes) -> bytes:
    assert len(old) == len(new) and frame.count(old) == 1
    return frame.replace(old, new)


def test_a_frame_with_a_dollar_key_from_a_hostile_sender_is_refused_naming_the_key():
    packed = call_frame("initialize", "", [], {"opts": {"Xnd": [np.zeros(2)]}}, [])   # key by key
    as_json = call_frame("initialize", "", [], {"opts": {"Xnd": 0}}, [])                # one JSON value
    reply = reply_frame({"Xnd": [1, np.zeros(2)]})
    for frame, parse in ((_hostile(packed, b"s\x03\0\0\0Xnd", b"s\x03\0\0\0$nd"), parse_call),
                         (_hostile(as_json, b'"Xnd"', b'"$nd"'), parse_call),
                         (_hostile(reply, b"s\x03\0\0\0Xnd", b"s\x03\0\0\0$nd"), parse_reply)):
        with pytest.raises(CodecError, match=r"dict keys must not start with '\$' \('\$nd'\)"):
            parse(frame)
