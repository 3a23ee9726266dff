"""Wire format: a self-describing JSON header plus raw array buffers. No pickle, no eval.

Layout of one message::

    b"MPL1" | uint32 header_len (little endian) | header (UTF-8 JSON) | pad to 8 | buffer 0 | pad | buffer 1 ...

The header is ``{"v": 1, "body": <tree>, "buffers": [{"dtype", "shape", "offset", "nbytes"}, ...]}``
where the tree is JSON with tagged objects: ``{"$nd": i}`` (array buffer i), ``{"$field": {...}}``,
``{"$mesh": {...}}``, ``{"$meshref": hash}``, ``{"$ts": {...}}``, ``{"$prop": {...}}``, ``{"$f": "nan"}``
(non-finite floats), ``{"$t": [...]}`` (tuple). Only numeric and boolean dtypes travel. With
``"shm": {"seg", "off", "len", "gen"}`` in the header the buffers are not in the message but in that
shared-memory chunk, offsets counted from its start (:mod:`mupif_lite.shm`). A buffer descriptor with its own
``"shm"`` reference (``{..., "at"}``) is a sender's published output array lent where it lies (no copy at
all; its ``offset`` counts from that reference's bytes).

Meshes: :func:`encode` takes ``known_meshes`` (hashes the receiver already holds) and writes a
``$meshref`` for those; :func:`decode` resolves references from ``mesh_cache`` and adds every mesh it
decodes to it. An unresolved reference raises :class:`MeshMissing` so the sender can resend it.
"""
from __future__ import annotations

import json
import math
import struct
from typing import Any, Callable

import numpy as np

from .errors import CodecError
from .field import Field
from .mesh import Mesh
from .property import Property
from .quantities import KIND_SHAPES, is_registered, register_quantity
from .timestep import TimeStep

MAGIC = b"MPL1"
_ALLOWED_DTYPES = {np.dtype(t).str for t in (
    np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64,
    np.float32, np.float64, np.complex64, np.complex128)}
_MAX_HEADER = 64 * 1024 * 1024
_MAX_DIMS = 32  # numpy's limit is 64


def _no_default(obj: Any) -> Any:
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


# json.dumps and JSONEncoder.encode build a C encoder on every call (~2 us, a third of a tiny call's
# encode); this one is built once. Cycles cannot reach it: the writer's walk would recurse first.
_C_ENCODER = json.encoder.c_make_encoder and json.encoder.c_make_encoder(
    None, _no_default, json.encoder.encode_basestring_ascii, None, ":", ",", False, False, False)
_PY_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
_C_SCANNER = json.scanner.c_make_scanner and json.scanner.c_make_scanner(json.JSONDecoder())
_PADS = [b"\0" * i for i in range(8)]


def json_bytes(obj: Any) -> bytes:
    """Compact JSON of a plain tree (:func:`is_plain`), as UTF-8."""
    if _C_ENCODER is None:
        return _PY_ENCODER.encode(obj).encode()
    return "".join(_C_ENCODER(obj, 0)).encode()


def json_value(text: str) -> Any:
    """The value of one JSON document (``json.loads`` without building a decoder per call)."""
    if _C_SCANNER is None:
        return json.loads(text)
    try:
        value, end = _C_SCANNER(text, 0)
    except StopIteration as exc:
        raise json.JSONDecodeError("Expecting value", text, exc.value) from None
    if end != len(text) and text[end:].strip():
        raise json.JSONDecodeError("Extra data", text, end)
    return value


class MeshMissing(CodecError):
    """A ``$meshref`` named a mesh the receiver does not hold; ``.hash`` says which."""

    def __init__(self, mesh_hash: str):
        super().__init__(f"mesh {mesh_hash} is referred to by hash but not known here")
        self.hash = mesh_hash


class _Writer:
    def __init__(self, known_meshes: set[str] | None):
        self.buffers: list[np.ndarray] = []
        self.known = known_meshes if known_meshes is not None else set()
        self.sent_meshes: set[str] = set()

    def array(self, a: np.ndarray) -> dict[str, int]:
        if a.dtype.str not in _ALLOWED_DTYPES:
            a = np.asarray(a)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            if a.dtype.str not in _ALLOWED_DTYPES:
                raise CodecError(f"cannot encode arrays of dtype {a.dtype} (only numeric and bool)")
        self.buffers.append(np.ascontiguousarray(a).reshape(a.shape))  # ascontiguousarray makes 0-d arrays 1-d
        return {"$nd": len(self.buffers) - 1}

    def tree(self, obj: Any) -> Any:
        t = type(obj)  # exact-type fast path for what small calls are made of (isinstance chains cost ~2x)
        if t is str or t is bool or obj is None:
            return obj
        if t is int:
            return obj
        if t is float:
            return obj if math.isfinite(obj) else {"$f": repr(obj)}
        if t is list:
            return [self.tree(x) for x in obj]
        if t is dict:
            return self.mapping(obj)
        return self.other(obj)

    def mapping(self, obj: dict) -> dict[str, Any]:
        out = {}
        for k, v in obj.items():
            if type(k) is not str:
                raise CodecError(f"dict keys must be str, got {type(k).__name__} ({k!r})")
            if k[:1] == "$":
                raise reserved_key_error(k)
            out[k] = self.tree(v)
        return out

    def other(self, obj: Any) -> Any:
        if isinstance(obj, (bool, str)):
            return obj
        if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
            return int(obj)
        if isinstance(obj, (float, np.floating)):
            f = float(obj)
            return f if math.isfinite(f) else {"$f": repr(f)}
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.ndarray):
            return self.array(obj)
        if isinstance(obj, (list, tuple)):
            items = [self.tree(x) for x in obj]
            return items if isinstance(obj, list) else {"$t": items}
        if isinstance(obj, dict):
            return self.mapping(obj)
        if isinstance(obj, Field):
            return {"$field": {
                "quantity": obj.quantity, "values": self.array(obj.values), "location": obj.location.value,
                "unit": obj.unit, "time": self.tree(obj.time), "mesh": self.mesh(obj.mesh),
                "indices": None if obj.indices is None else self.array(obj.indices), "meta": self.tree(obj.meta)}}
        if isinstance(obj, Mesh):
            return self.mesh(obj)
        if isinstance(obj, TimeStep):
            return {"$ts": {"number": obj.number, "time": self.tree(obj.time), "dt": self.tree(obj.dt),
                            "targetTime": self.tree(obj.targetTime)}}
        if isinstance(obj, Property):
            return {"$prop": {"quantity": obj.quantity, "value": self.tree(obj.value), "unit": obj.unit,
                              "time": self.tree(obj.time)}}
        if hasattr(obj, "to_dict") and callable(obj.to_dict):
            return self.tree(obj.to_dict())
        raise CodecError(f"cannot encode objects of type {type(obj).__name__}")

    def mesh(self, mesh: Mesh | None) -> Any:
        if mesh is None:
            return None
        h = mesh.content_hash
        if h in self.known or h in self.sent_meshes:
            return {"$meshref": h}
        self.sent_meshes.add(h)
        return {"$mesh": {"hash": h, "points": self.array(mesh.points),
                          "cells": [[name, self.array(conn)] for name, conn in mesh.cells]}}


def reserved_key_error(key: str) -> CodecError:
    """The error for a user dict key that starts with '$': such keys are the codec's tags (``{"$nd": 0}`` is an
    array), so neither the codec nor the frames carry them, and a receiver refuses a message that has one."""
    return CodecError(f"dict keys must not start with '$' ({key!r}): '$' keys are reserved for the codec's tags")


def reserved_key(tree: Any) -> str | None:
    """The first dict key in a decoded JSON tree (dicts, lists, scalars) that starts with '$', or None.

    >>> reserved_key([1, {"a": {"$nd": 0}}]), reserved_key({"a": "$x"})
    ('$nd', None)
    """
    stack = [tree]
    while stack:
        node = stack.pop()
        t = type(node)
        if t is dict:
            for k, v in node.items():
                if k[:1] == "$":
                    return k
                if type(v) is dict or type(v) is list:
                    stack.append(v)
        elif t is list:
            stack.extend(x for x in node if type(x) is dict or type(x) is list)
    return None


def check_encodable(obj: Any) -> None:
    """Raise the :class:`CodecError` that :func:`encode` would raise for ``obj`` (nothing is copied or packed):
    how a sender finds which of several values it cannot send."""
    _Writer(None).tree(obj)


def is_plain(obj: Any) -> bool:
    """True if ``obj`` is its own JSON tree: str, int, bool, None, finite floats, and lists and
    str-keyed dicts (no '$' keys) of them. Tuples, arrays and objects need the writer."""
    t = type(obj)
    if t is str or t is int or t is bool or obj is None:
        return True
    if t is float:
        return math.isfinite(obj)
    try:
        if t is list:
            for x in obj:
                if not is_plain(x):
                    return False
            return True
        if t is dict:
            for k, v in obj.items():
                if type(k) is not str or k[:1] == "$" or not is_plain(v):
                    return False
            return True
    except RecursionError:
        return False  # let the writer report it
    return False


def encode(obj: Any, known_meshes: set[str] | None = None, shm: Callable[[int], tuple | None] | None = None,
           sent_meshes: set[str] | None = None) -> bytes:
    """Encode ``obj`` into one message; meshes whose hash is in ``known_meshes`` are sent by reference, the hashes
    of those written in full are added to ``sent_meshes`` (so a sender learns what the receiver now holds
    without walking ``obj`` again).

    ``shm(nbytes)`` may return a shared-memory chunk ``(ref, writable view[, done])`` for the array
    buffers: they are written there (the only copy; then ``done(True)``) and the message carries ``ref``
    instead of the buffers."""
    message, fill = encode_deferred(obj, known_meshes, shm, sent_meshes)
    if fill is not None:
        fill()
    return message


def encode_deferred(obj: Any, known_meshes: set[str] | None = None, shm: Callable[[int], tuple | None] | None = None,
                    sent_meshes: set[str] | None = None,
                    lend: Callable[[np.ndarray], dict | None] | None = None) -> tuple[bytes, Callable[[], None] | None]:
    """:func:`encode` that leaves the copy into a shared-memory chunk to the caller: ``(message, fill)``
    where ``fill`` (None when nothing went to shared memory) writes the buffers into the chunk and calls
    its ``done(complete)``. A sender sends the message first and fills while it travels: the receiver's
    :meth:`ShmMaps.resolve <mupif_lite.shm.ShmMaps.resolve>` waits for the payload when the chunk came
    from an allocator with ``deferred`` (``(ref, view, done)``); ``fill`` must be called in any case.

    ``lend(array)`` may return a shared-memory reference for an array that already lies in the sender's
    shared memory, published (:meth:`ShmArena.lend <mupif_lite.shm.ShmArena.lend>`): that buffer is neither
    copied nor inlined, its descriptor carries the reference."""
    if is_plain(obj):  # JSON as it is (most small calls): no walk that rebuilds it
        header = json_bytes({"v": 1, "body": obj, "buffers": []})
        return b"".join((MAGIC, struct.pack("<I", len(header)), header, _PADS[(-(8 + len(header))) & 7])), None
    w = _Writer(known_meshes)
    body = w.tree(obj)
    if sent_meshes is not None:
        sent_meshes.update(w.sent_meshes)
    offset = 0
    descs = []
    buffers = []  # (array, descriptor) of the buffers the message carries (inline or in a chunk)
    for a in w.buffers:
        d = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": 0, "nbytes": a.nbytes}
        descs.append(d)
        lent = lend(a) if lend is not None else None
        if lent is not None:
            d["shm"] = lent
        else:
            d["offset"] = offset
            offset += (a.nbytes + 7) & ~7
            buffers.append((a, d))
    chunk = shm(offset) if shm is not None and offset else None
    if chunk is not None:
        ref, view, *done = chunk

        def fill() -> None:
            complete = False
            try:
                for a, d in buffers:
                    if a.nbytes:
                        view[d["offset"]:d["offset"] + a.nbytes] = memoryview(a).cast("B")
                complete = True
            finally:
                for mark_done in done:
                    mark_done(complete)
        try:
            header = json_bytes({"v": 1, "body": body, "buffers": descs, "shm": ref})
        except BaseException:
            for mark_done in done:  # no message will name the chunk: let the arena take it back
                mark_done(False)
            raise
        return b"".join((MAGIC, struct.pack("<I", len(header)), header)), fill
    header = json_bytes({"v": 1, "body": body, "buffers": descs})
    parts: list[bytes | memoryview] = [MAGIC, struct.pack("<I", len(header)), header, _PADS[(-(8 + len(header))) & 7]]
    for a, _ in buffers:
        parts.append(memoryview(a).cast("B") if a.nbytes else b"")
        parts.append(_PADS[(-a.nbytes) & 7])
    return b"".join(parts), None


class _Reader:
    def __init__(self, data: bytes | bytearray | memoryview, descs: Any, base: int, mesh_cache: dict[str, Mesh] | None,
                 copy: bool, shm: Callable[[Any], np.ndarray] | None = None):
        self.data = memoryview(data)
        self.base = base
        self.shm = shm
        self.cache = mesh_cache if mesh_cache is not None else {}
        self.copy = copy
        if not isinstance(descs, list):
            raise CodecError("header.buffers must be a list")
        self.arrays: list[np.ndarray] = [self._buffer(i, d) for i, d in enumerate(descs)]

    def _buffer(self, i: int, d: Any) -> np.ndarray:
        if type(d) is not dict or (d.keys() != _DESC_KEYS and d.keys() != _LENT_DESC_KEYS):
            raise CodecError(f"buffer {i}: descriptor must have dtype, shape, offset, nbytes[, shm]")
        dt, shape, off, nb = d["dtype"], d["shape"], d["offset"], d["nbytes"]
        if dt not in _ALLOWED_DTYPES:
            raise CodecError(f"buffer {i}: dtype {dt!r} not allowed")
        if not (type(shape) is list and len(shape) <= _MAX_DIMS and all(type(s) is int and s >= 0 for s in shape)):
            raise CodecError(f"buffer {i}: shape must be a list of at most {_MAX_DIMS} non-negative ints, got {str(shape)[:80]}")
        if not (type(off) is int and type(nb) is int and off >= 0 and nb >= 0):
            raise CodecError(f"buffer {i}: offset and nbytes must be non-negative ints")
        dtype = np.dtype(dt)
        count = math.prod(shape)
        if count * dtype.itemsize != nb:
            raise CodecError(f"buffer {i}: shape {shape} of {dt} needs {count * dtype.itemsize} bytes, header says {nb}")
        data, start = self.data, self.base + off
        if "shm" in d:  # lent where it lies in the sender's shared memory
            if self.shm is None:
                raise CodecError(f"buffer {i} is in shared memory, which this receiver does not read")
            data, start = self.shm(d["shm"]), off
        if start + nb > len(data):
            raise CodecError(f"buffer {i}: bytes {start}..{start + nb} lie beyond the end of its bytes ({len(data)})")
        a = np.frombuffer(data, dtype=dtype, count=count, offset=start).reshape(shape)
        return a.copy() if self.copy else a

    def tree(self, node: Any) -> Any:
        t = type(node)  # json.loads makes only these types
        if t is dict:
            if len(node) == 1:
                (tag, val), = node.items()
                if tag[:1] == "$":
                    return self.tagged(tag, val)
            for k in node:
                if k[:1] == "$":  # an encoder never writes one beside other keys: a hostile or broken sender
                    raise reserved_key_error(k)
            return {k: self.tree(v) for k, v in node.items()}
        if t is list:
            return [self.tree(x) for x in node]
        if node is None or t is str or t is float or t is int or t is bool:
            return node
        raise CodecError(f"unexpected JSON value of type {t.__name__}")

    def nd(self, node: Any) -> np.ndarray:
        if not (type(node) is dict and len(node) == 1 and type(node.get("$nd")) is int):
            raise CodecError(f"expected an array reference, got {str(node)[:80]}")
        i = node["$nd"]
        if not 0 <= i < len(self.arrays):
            raise CodecError(f"array reference {i} out of range (message has {len(self.arrays)} buffers)")
        return self.arrays[i]

    def _obj(self, val: Any, keys: set[str], what: str) -> dict[str, Any]:
        if type(val) is not dict or val.keys() != keys:
            got = sorted(val) if isinstance(val, dict) else type(val).__name__
            raise CodecError(f"{what}: expected keys {sorted(keys)}, got {got}")
        return val

    def tagged(self, tag: str, val: Any) -> Any:
        try:
            if tag == "$nd":
                return self.nd({"$nd": val})
            if tag == "$f":
                if val not in ("nan", "inf", "-inf"):
                    raise CodecError(f"$f: expected nan, inf or -inf, got {val!r}")
                return float(val)
            if tag == "$t":
                if not isinstance(val, list):
                    raise CodecError("$t: expected a list")
                return tuple(self.tree(x) for x in val)
            if tag == "$meshref":
                if not isinstance(val, str):
                    raise CodecError("$meshref: expected a hash string")
                if val not in self.cache:
                    raise MeshMissing(val)
                return self.cache[val]
            if tag == "$mesh":
                v = self._obj(val, {"hash", "points", "cells"}, "$mesh")
                if not isinstance(v["cells"], list) or not all(isinstance(c, list) and len(c) == 2 and isinstance(c[0], str)
                                                               for c in v["cells"]):
                    raise CodecError("$mesh.cells: expected a list of [cell_type, array]")
                mesh = Mesh(self.nd(v["points"]), [(c[0], self.nd(c[1])) for c in v["cells"]])
                if mesh.content_hash != v["hash"]:
                    raise CodecError(f"$mesh: content hash {mesh.content_hash} does not match the header's {v['hash']}")
                self.cache[mesh.content_hash] = mesh
                return mesh
            if tag == "$field":
                v = self._obj(val, {"quantity", "values", "location", "unit", "time", "mesh", "indices", "meta"}, "$field")
                mesh = self.tree(v["mesh"])
                if mesh is not None and not isinstance(mesh, Mesh):
                    raise CodecError("$field.mesh: expected a mesh")
                meta = self.tree(v["meta"])
                if not isinstance(meta, dict):
                    raise CodecError("$field.meta: expected a mapping")
                time = self.tree(v["time"])
                if not isinstance(v["quantity"], str) or not isinstance(v["unit"], (str, type(None))) \
                        or not isinstance(time, (int, float)):
                    raise CodecError("$field: quantity and unit must be strings, time a number")
                values = self.nd(v["values"])
                _learn_quantity(v["quantity"], v["unit"], values.shape[1:])
                return Field(v["quantity"], values, v["location"], v["unit"], float(time), mesh,
                             None if v["indices"] is None else self.nd(v["indices"]), meta)
            if tag == "$ts":
                v = self._obj(val, {"number", "time", "dt", "targetTime"}, "$ts")
                nums = [self.tree(v[k]) for k in ("time", "dt", "targetTime")]
                if not isinstance(v["number"], int) or not all(isinstance(x, (int, float)) for x in nums):
                    raise CodecError("$ts: number must be an int and time, dt, targetTime numbers")
                return TimeStep(v["number"], *map(float, nums))
            if tag == "$prop":
                v = self._obj(val, {"quantity", "value", "unit", "time"}, "$prop")
                time = self.tree(v["time"])
                if not isinstance(v["quantity"], str) or not isinstance(v["unit"], (str, type(None))) \
                        or not isinstance(time, (int, float)):
                    raise CodecError("$prop: quantity and unit must be strings and time a number")
                value = self.tree(v["value"])
                _learn_quantity(v["quantity"], v["unit"], np.shape(value) if isinstance(value, np.ndarray) else ())
                return Property(v["quantity"], value, v["unit"], float(time))
        except CodecError:
            raise
        except (ValueError, TypeError, KeyError, OverflowError) as exc:  # e.g. a Field failing its validation
            raise CodecError(f"{tag}: {exc}") from exc
        raise CodecError(f"unknown tag {tag!r}")


def _learn_quantity(name: str, unit: Any, component_shape: tuple[int, ...] | None) -> None:
    """A quantity registered by the sender but not here (an app's own id): register it with the unit it
    came with and the kind its values have, so the registry extends itself across processes."""
    if is_registered(name):
        return
    if not (0 < len(name) <= 64 and name.replace("_", "").isalnum()):
        raise CodecError(f"quantity id {name[:80]!r} is not a short identifier")
    kind = next((k for k, shape in KIND_SHAPES.items() if shape is not None and shape == component_shape), "array")
    register_quantity(name, kind, unit if isinstance(unit, str) else "1", "learnt from a message")


_DESC_KEYS = frozenset(("dtype", "shape", "offset", "nbytes"))
_LENT_DESC_KEYS = _DESC_KEYS | {"shm"}
_HEADER_KEYS = ({"v", "body", "buffers"}, {"v", "body", "buffers", "shm"})


def decode(data: bytes | bytearray | memoryview, mesh_cache: dict[str, Mesh] | None = None, copy: bool = False,
           shm: Callable[[Any], np.ndarray] | None = None) -> Any:
    """Decode one message. Arrays are views on ``data`` (read-only for bytes) unless ``copy``.

    A message whose buffers are in shared memory needs ``shm(ref)``, which returns the chunk as a
    read-only array; the decoded arrays are then views on it (no copy unless ``copy``)."""
    if type(data) is not bytes:
        data = memoryview(data).cast("B")
    n = len(data)
    if n < 8 or data[:4] != MAGIC:
        raise CodecError("not a mupif_lite message (bad magic or shorter than 8 bytes)")
    hlen = int.from_bytes(data[4:8], "little")
    if hlen > _MAX_HEADER or 8 + hlen > n:
        raise CodecError(f"header length {hlen} exceeds the message ({n} bytes)")
    raw = bytes(data[8:8 + hlen])
    try:
        header = json_value(raw.decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError, JSONDecodeError, int longer than 4300 digits
        raise CodecError(f"header is not valid UTF-8 JSON: {exc}") from None
    if type(header) is not dict or header.keys() not in _HEADER_KEYS or header["v"] != 1:
        raise CodecError("header must be {v: 1, body, buffers[, shm]}")
    if header["buffers"] == [] and 36 not in raw:  # b"$"; an int is found by memchr, a bytes needle costs ~200 ns more
        return header["body"]  # no tags anywhere: the JSON tree is the value (the tiny-call path)
    mv = memoryview(data)
    base = 8 + hlen + ((-(8 + hlen)) & 7)
    if "shm" in header:
        if shm is None:
            raise CodecError("the message's buffers are in shared memory, which this receiver does not read")
        mv, base = memoryview(shm(header["shm"])), 0
    reader = _Reader(mv, header["buffers"], base, mesh_cache, copy, shm)
    try:
        return reader.tree(header["body"])
    except RecursionError:
        raise CodecError("message nested too deeply") from None
