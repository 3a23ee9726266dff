"""The wire format: exact round trips of every data type, meshes by reference, and robustness to bad bytes.

"Exact" means bit for bit: same Python types, same array dtype, shape and bytes (so NaN payloads and the
sign of zero survive), same units and metadata.
"""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mupif_lite import CodecError, Field, Location, Mesh, Property, TimeStep
from mupif_lite.codec import MeshMissing, decode, encode

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DTYPES = ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
          "float32", "float64", "complex64", "complex128"]

# --- strategies -----------------------------------------------------------------------------------------
arrays = st.sampled_from(DTYPES).flatmap(
    lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)))
keys = st.text(max_size=8).filter(lambda k: not k.startswith("$"))
leaves = (st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=True, allow_infinity=True)
          | st.text(max_size=12) | arrays)
trees = st.recursive(leaves, lambda kids: st.lists(kids, max_size=4) | st.lists(kids, max_size=4).map(tuple)
                     | st.dictionaries(keys, kids, max_size=4), max_leaves=12)
json_trees = st.recursive(st.none() | st.booleans() | st.integers(-1000, 1000) | st.floats() | st.text(max_size=6),
                          lambda kids: st.lists(kids, max_size=3) | st.dictionaries(keys, kids, max_size=3), max_leaves=6)
finite = st.floats(-1e6, 1e6, allow_nan=False)


@st.composite
def meshes(draw):
    n = draw(st.integers(4, 8))
    points = draw(hnp.arrays(np.float64, (n, 3), elements=finite))
    blocks = []
    for name, k in draw(st.lists(st.sampled_from([("triangle", 3), ("tetra", 4), ("hexahedron", 8), ("quad", 4)]),
                                 min_size=0, max_size=2)):
        blocks.append((name, draw(hnp.arrays(np.int64, (draw(st.integers(0, 3)), k), elements=st.integers(0, n - 1)))))
    return Mesh(points, blocks)


QUANTITY_SHAPES = {"displacement": (3,), "stress": (6,), "porosity": (), "tangent": (6, 6), "surface": None}


@st.composite
def fields(draw, mesh=None):
    q = draw(st.sampled_from(sorted(QUANTITY_SHAPES)))
    rows = draw(st.integers(0, 4))
    comp = QUANTITY_SHAPES[q]
    if comp is None:
        comp = draw(hnp.array_shapes(min_dims=0, max_dims=2, min_side=0, max_side=3))
    values = draw(hnp.arrays(draw(st.sampled_from(["float64", "float32", "int32"])), (rows,) + comp))
    indices = draw(st.none() | hnp.arrays(np.int64, (rows,)))
    return Field(q, values, draw(st.sampled_from(list(Location))), draw(st.none() | st.text(max_size=5)),
                 draw(st.floats()), mesh if mesh is not None else draw(st.none() | meshes()), indices,
                 draw(st.dictionaries(keys, json_trees, max_size=3)))


timesteps = st.builds(TimeStep, st.integers(-2 ** 62, 2 ** 62), st.floats(), st.floats(), st.floats())
properties = (st.builds(Property, st.just("kinetic_energy"), st.floats() | st.integers(-10, 10) | json_trees,
                        st.none() | st.text(max_size=4), st.floats())
              | st.builds(Property, st.just("rve_tangent"), hnp.arrays(np.float64, st.sampled_from([(6, 6), (2, 6, 6)])),
                          st.none(), st.floats()))
anything = st.recursive(trees | fields() | meshes() | timesteps | properties,
                        lambda kids: st.lists(kids, max_size=3) | st.dictionaries(keys, kids, max_size=3), max_leaves=5)


# --- exact comparison -----------------------------------------------------------------------------------
def same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, Mesh):
        return (a.content_hash == b.content_hash and same(a.points, b.points)
                and same([list(c) for c in a.cells], [list(c) for c in b.cells]))
    if isinstance(a, Field):
        return all(same(getattr(a, k), getattr(b, k)) for k in ("quantity", "values", "unit", "time", "mesh",
                                                                "indices", "meta")) and a.location is b.location
    if isinstance(a, TimeStep):
        return type(a.number) is type(b.number) and a.number == b.number and all(
            same(getattr(a, k), getattr(b, k)) for k in ("time", "dt", "targetTime"))
    if isinstance(a, Property):
        return all(same(getattr(a, k), getattr(b, k)) for k in ("quantity", "value", "unit", "time"))
    return a == b


@SETTINGS
@given(anything)
def test_every_type_round_trips_exactly(obj):
    assert same(decode(encode(obj)), obj)


@SETTINGS
@given(arrays)
def test_arrays_round_trip_as_read_only_views_or_writable_copies(a):
    view = decode(encode(a))
    assert same(view, a) and not view.flags.writeable
    copy = decode(encode(a), copy=True)
    assert same(copy, a) and copy.flags.writeable


def test_non_native_and_non_contiguous_arrays_arrive_equal():
    big = np.arange(6, dtype=">f8").reshape(2, 3)
    got = decode(encode(big))
    assert got.dtype == np.float64 and np.array_equal(got, big)
    strided = np.arange(24, dtype=np.int32).reshape(4, 6)[::2, ::3]
    assert same(decode(encode(strided)), np.ascontiguousarray(strided))
    assert same(decode(encode(np.array(2.5))), np.array(2.5))  # 0-d stays 0-d


def test_unencodable_values_raise_codec_error():
    for bad in ({1: 2}, {"$nd": 0}, np.array(["text"]), object(), np.zeros(2, dtype="f2")):
        with pytest.raises(CodecError):
            encode(bad)


# --- meshes: once, then by reference --------------------------------------------------------------------
def _mesh() -> Mesh:
    g = np.linspace(0, 1, 11)
    pts = np.stack([a.ravel() for a in np.meshgrid(g, g, g, indexing="ij")], axis=1)
    return Mesh(pts, [("tetra", np.arange(40).reshape(10, 4))])


def test_a_mesh_is_sent_once_per_message_and_by_hash_afterwards():
    mesh = _mesh()
    u = Field("displacement", np.zeros((mesh.n_points, 3)), mesh=mesh)
    v = Field("velocity", np.ones((mesh.n_points, 3)), mesh=mesh)
    first = encode([u, v])
    assert first.count(b'"$mesh"') == 1 and first.count(b'"$meshref"') == 1
    cache: dict[str, Mesh] = {}
    du, dv = decode(first, mesh_cache=cache)
    assert du.mesh is dv.mesh and set(cache) == {mesh.content_hash}
    second = encode(u, known_meshes={mesh.content_hash})
    assert len(second) < len(first) / 2 - mesh.points.nbytes / 2
    again = decode(second, mesh_cache=cache)
    assert again.mesh is du.mesh and same(again, u)
    with pytest.raises(MeshMissing) as e:
        decode(second, mesh_cache={})
    assert e.value.hash == mesh.content_hash and isinstance(e.value, CodecError)
    with pytest.raises(MeshMissing):
        decode(second)


def test_a_mesh_whose_bytes_do_not_match_its_hash_is_rejected():
    msg = bytearray(encode(_mesh()))
    msg[-8] ^= 0x01  # a bit of the last connectivity entry
    with pytest.raises(CodecError, match="hash"):
        decode(bytes(msg))


# --- bad bytes: CodecError and nothing else -------------------------------------------------------------
def _decode_or_codec_error(data: bytes):
    try:
        return decode(data)
    except CodecError:
        return None


@SETTINGS
@given(st.binary(max_size=200))
def test_garbage_raises_codec_error(data):
    with pytest.raises(CodecError):
        decode(data)


# headers shaped like real ones but unusable: at least one buffer of >= 1 byte and no data region after the
# header, so no buffer can fit; plus JSON that is not a header and bytes that are not JSON
_bad_buffers = st.lists(st.fixed_dictionaries({
    "dtype": st.sampled_from(["<f8", "|u1", "|b1", "|O", "<f2", "x"]),
    "shape": st.lists(st.integers(-1, 4), max_size=3),
    "offset": st.integers(-8, 64), "nbytes": st.integers(1, 64)}), min_size=1, max_size=2)
_bad_headers = (st.fixed_dictionaries({"v": st.integers(0, 2), "body": json_trees, "buffers": _bad_buffers})
                | json_trees.filter(lambda t: not (isinstance(t, dict) and set(t) == {"v", "body", "buffers"})))
_bad_tails = st.binary(max_size=200) | _bad_headers.map(lambda h: json.dumps(h).encode())


@SETTINGS
@given(_bad_tails)
def test_garbage_after_a_valid_prefix_raises_codec_error(tail):
    with pytest.raises(CodecError):
        decode(b"MPL1" + struct.pack("<I", len(tail)) + tail)


def _data_end(msg: bytes) -> int:
    """Where the last buffer's bytes end: only the padding after it may be cut without losing data."""
    (hlen,) = struct.unpack("<I", msg[4:8])
    header = json.loads(msg[8:8 + hlen])
    base = 8 + hlen + ((-(8 + hlen)) & 7)
    return max([base + b["offset"] + b["nbytes"] for b in header["buffers"]], default=8 + hlen)


@SETTINGS
@given(anything, st.data())
def test_truncated_messages_raise_codec_error(obj, data):
    msg = encode(obj)
    cut = data.draw(st.integers(0, len(msg) - 1))
    if cut < _data_end(msg):
        with pytest.raises(CodecError):
            decode(msg[:cut])
    else:
        assert same(decode(msg[:cut]), obj)


def _regions(msg: bytes) -> list[tuple[str, int, int]]:
    """The message's byte ranges by role: magic/length, header, data (one per buffer), padding."""
    (hlen,) = struct.unpack("<I", msg[4:8])
    header = json.loads(msg[8:8 + hlen])
    base = 8 + hlen + ((-(8 + hlen)) & 7)
    data = sorted((base + b["offset"], base + b["offset"] + b["nbytes"]) for b in header["buffers"])
    out, at = [("magic", 0, 8), ("header", 8, 8 + hlen)], 8 + hlen
    for lo, hi in data:
        out += [("padding", at, lo), ("data", lo, hi)]
        at = hi
    out.append(("padding", at, len(msg)))
    order = {"data": 0, "header": 1, "padding": 2, "magic": 3}    # hypothesis favours the first choices
    return sorted((r for r in out if r[2] > r[1]), key=lambda r: order[r[0]])


@settings(SETTINGS, max_examples=200)
@given(anything, st.data())
def test_bit_flips_raise_codec_error_or_decode(obj, data):
    """Where the flipped bit lies decides what must happen:
    - magic or header length: CodecError;
    - JSON header: CodecError, or a well-formed object (a flipped digit is a changed number that no
      decoder can notice without a checksum; the transport's TCP/SHM carry bytes intact);
    - array data: the message decodes to the changed array (re-encoding gives the flipped bytes back),
      except in a mesh, whose content hash (or connectivity check) catches it;
    - alignment padding: ignored, the object decodes unchanged."""
    msg = encode(obj)
    role, lo, hi = data.draw(st.sampled_from(_regions(msg)))
    pos = data.draw(st.integers(lo, hi - 1))
    flipped = bytearray(msg)
    flipped[pos] ^= 1 << data.draw(st.integers(0, 7))
    flipped = bytes(flipped)
    if role == "magic":
        with pytest.raises(CodecError):
            decode(flipped)
    elif role == "header":
        result = _decode_or_codec_error(flipped)
        event("header: " + ("error" if result is None else "decoded"))
        if result is not None:
            assert same(decode(encode(result)), result)
    elif role == "data":
        try:
            result = decode(flipped)
        except CodecError as e:              # a mesh's hash or its connectivity check caught it
            event("data: mesh refused")
            assert b'"$mesh"' in msg and ("hash" in str(e) or str(e).startswith("$mesh:")), e
        else:
            event("data: decoded")
            assert encode(result) == flipped
    else:
        assert same(decode(flipped), obj)
    event(role)


@pytest.mark.parametrize("header", [
    {"v": 1, "body": None, "buffers": [{"dtype": "<f8", "shape": [1] * 65, "offset": 0, "nbytes": 8}]},
    {"v": 1, "body": {"$ts": {"number": 1, "time": 10 ** 400, "dt": 1, "targetTime": 1}}, "buffers": []},
    {"v": 1, "body": {"$prop": {"quantity": "porosity", "value": 1, "unit": "1", "time": 10 ** 400}}, "buffers": []},
    {"v": 1, "body": {"$prop": {"quantity": "porosity", "value": 1, "unit": [1], "time": 0}}, "buffers": []},
    {"v": 1, "body": {"$field": {"quantity": "no pe!", "values": {"$nd": 0}, "location": "node", "unit": None,
                                 "time": 0, "mesh": None, "indices": None, "meta": {}}},
     "buffers": [{"dtype": "<f8", "shape": [1, 3], "offset": 0, "nbytes": 24}]},
    {"v": 1, "body": {"$field": {"quantity": "displacement", "values": {"$nd": 0}, "location": "moon", "unit": None,
                                 "time": 0, "mesh": None, "indices": None, "meta": {}}},
     "buffers": [{"dtype": "<f8", "shape": [1, 3], "offset": 0, "nbytes": 24}]},
    {"v": 1, "body": {"$mesh": {"hash": "x", "points": {"$nd": 0}, "cells": [["wedge", {"$nd": 0}]]}},
     "buffers": [{"dtype": "<f8", "shape": [1, 3], "offset": 0, "nbytes": 24}]},
    {"v": 1, "body": {"$nd": 3}, "buffers": []},
    {"v": 1, "body": {"$what": 1}, "buffers": []},
    {"v": 1, "body": {"$f": "1e400"}, "buffers": []},
    {"v": 1, "body": None, "buffers": [{"dtype": "|O", "shape": [1], "offset": 0, "nbytes": 8}]},
    {"v": 1, "body": None, "buffers": [{"dtype": "<f8", "shape": [2], "offset": 0, "nbytes": 8}]},
    {"v": 1, "body": None, "buffers": [{"dtype": "<f8", "shape": [1], "offset": 10 ** 6, "nbytes": 8}]},
    {"v": 2, "body": None, "buffers": []},
])
def test_crafted_headers_raise_codec_error(header):
    h = json.dumps(header).encode()
    msg = b"MPL1" + struct.pack("<I", len(h)) + h
    msg += b"\0" * ((-len(msg)) & 7) + b"\0" * 24
    with pytest.raises(CodecError):
        decode(msg)


def test_a_dollar_key_beside_other_keys_from_a_hostile_sender_is_refused_naming_the_key():
    """The encoder never writes a '$' key in user data; a single one is a tag (unknown ones are refused already),
    and one beside other keys is refused too instead of reaching the app as a user dict."""
    for body in ({"$nd": 0, "b": 1}, [{"a": {"b": 2, "$x": 1}}], {"k": {"$x": 1, "y": {"$nd": 0}}}):
        h = json.dumps({"v": 1, "body": body, "buffers": []}).encode()
        with pytest.raises(CodecError, match=r"dict keys must not start with '\$' \('\$\w+'\)"):
            decode(b"MPL1" + struct.pack("<I", len(h)) + h)
    assert decode(encode({"k": "$x", "n": [np.zeros(1)]}))["k"] == "$x"  # '$' in a string is fine


def test_oversized_numbers_and_deep_nesting_raise_codec_error():
    for body in (b"1" * 5000, b"[" * 100000 + b"]" * 100000):
        h = b'{"v":1,"body":' + body + b',"buffers":[]}'
        with pytest.raises(CodecError):
            decode(b"MPL1" + struct.pack("<I", len(h)) + h)


def test_a_quantity_unknown_here_is_learnt_from_the_message():
    from mupif_lite.quantities import quantity
    from mupif_lite import codec
    import json as _json
    values = np.ones((4, 6))
    header = {"v": 1, "body": {"$field": {"quantity": "app_specific_stress", "values": {"$nd": 0}, "location": "gauss",
                                          "unit": "kPa", "time": 0.0, "mesh": None, "indices": None, "meta": {}}},
              "buffers": [{"dtype": "<f8", "shape": [4, 6], "offset": 0, "nbytes": values.nbytes}]}
    h = _json.dumps(header).encode()
    pad = (-(8 + len(h))) % 8
    msg = codec.MAGIC + len(h).to_bytes(4, "little") + h + b"\0" * pad + values.tobytes()
    f = codec.decode(msg)
    assert f.quantity == "app_specific_stress" and f.unit == "kPa"
    assert quantity("app_specific_stress").kind == "voigt"
