"""Call frames: requests and replies that carry arrays, Fields, time steps, properties and batches, packed with
``struct`` (a tag byte per value, raw array buffers after the header) instead of the codec's JSON header and
its generic tree walk on both sides (:mod:`mupif_lite.codec`). The coupled scenes' calls are of this kind:
``batch([("setField", positions), ("solveStep", ts), ("getField", "contact_node_force", t, "surface")])``
and its reply ``[None, None, Field(...)]``.

Layout (all little endian)::

    magic | uint8 method index | uint8 flags | uint8 token length (0 or 16) | shm token
          | uint32 header length | header: tagged values | pad to 8 | buffer section

``magic`` is ``b"MPLc"`` for a request (header: [shm ref,] args, kwargs, meshes — the hashes the caller
holds, as in the codec's request) and ``b"MPLo"`` for the reply ``{"ok": value}`` (header: the value; method
and token are 0). ``flags`` bit 0: the buffer section is not in the message but in the shared-memory chunk
named by the header's first value (as the codec's ``"shm"``). Values, one tag byte each::

    n t f                       None, True, False
    i int64 | d float64         int (within int64), float (nan and inf too)
    s uint32 n, UTF-8           str
    j uint32 n, UTF-8 JSON      a plain list or dict (codec.is_plain) of scalars, without floats unless it has
                                more than 16 items; or an int beyond int64
    l | u uint32 count, values  list | tuple
    m uint32 count, (key: s value, value) pairs                      dict
    e                                                                {} (no keyword arguments)
    B uint32 count, (uint8 method index, args, kwargs) per call      a batch's [[method, args, kwargs], ...]
    a uint8 dtype, uint8 ndim, int64 shape[ndim], uint64 offset      array (offset in the buffer section)
    F quantity (s) uint8 location, unit (s or n), float64 time, values (a), indices (a or n), meta (a dict),
      mesh (n, or M uint32 n + hash of a mesh the receiver holds)     Field
    T int64 number, float64 time, dt, targetTime                       TimeStep
    P quantity (s), value, unit (s or n), float64 time                 Property

What a frame does not carry — a mesh the receiver does not hold yet (the codec sends it in full and the
sender learns that the receiver now holds it), other objects, byte-swapped arrays — makes the encoder return
None and the call goes through the codec. Decoded arrays are read-only views on the message (or on the
shared-memory chunk): no copy. A malformed frame raises :class:`CodecError` naming what is wrong, never another
exception; nothing is evaluated or unpickled.

>>> import numpy as np
>>> from mupif_lite.field import Field
>>> f = Field("displacement", np.arange(6.0).reshape(2, 3), time=0.5, meta={"mode": "add"})
>>> method, token, args, kwargs, meshes = parse_call(call_frame("setField", "", [f, 0], {}, []))
>>> method, args[0].values.tolist(), args[0].meta, args[1], args[0].values.flags.writeable
('setField', [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], {'mode': 'add'}, 0, False)
>>> parse_reply(reply_frame([None, 2.5, "x"]))
[None, 2.5, 'x']
"""
from __future__ import annotations

import struct
from typing import Any, Callable

import numpy as np

from .codec import (_ALLOWED_DTYPES, _learn_quantity, MeshMissing, is_plain, json_bytes, json_value, reserved_key,
                    reserved_key_error)
from .errors import CodecError
from .field import Field, Location
from .frames import CALL_METHODS
from .mesh import Mesh
from .property import Property
from .timestep import TimeStep

CALL_MAGIC = b"MPLc"
OK_MAGIC = b"MPLo"
_METHOD_INDEX = {m: i for i, m in enumerate(CALL_METHODS)}
_FLAG_SHM = 1
_DTYPES = sorted(_ALLOWED_DTYPES)
_DTYPE_CODE = {d: i for i, d in enumerate(_DTYPES)}
_NP_DTYPES = [np.dtype(d) for d in _DTYPES]
_LOCATIONS = list(Location)
_LOCATION_CODE = {loc: i for i, loc in enumerate(_LOCATIONS)}
_LOCATION_BYTE = {loc: bytes((i,)) for i, loc in enumerate(_LOCATIONS)}
_MAX_DEPTH = 64
_U32 = struct.Struct("<I")
_I64 = struct.Struct("<q")
_F64 = struct.Struct("<d")
_ARRAY_HEAD = struct.Struct("<cBB")
_SHAPES = [struct.Struct(f"<{ndim}qQ") for ndim in range(33)]  # an array's shape and offset
_TS = struct.Struct("<cqddd")
_TS_BODY = struct.Struct("<qddd")
_PREFIX = struct.Struct("<4sBBB")
_PADS = [b"\0" * i for i in range(8)]
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
_NONE, _TRUE, _FALSE = b"n", b"t", b"f"
_SCALARS = frozenset((str, int, float, bool, type(None)))
# short lists and dicts of scalars go as one JSON value only without floats: a float's repr and its parse cost
# several times its tag and 8 bytes (callgrind: the contact batches' frames ~10 % fewer instructions)
_JSON_SCALARS = frozenset((str, int, bool, type(None)))
_SHORT = 16
_EMPTY = b"e"
# the packed form (tag, length, UTF-8) of short strings seen before: dict keys, quantity ids and units, method
# arguments repeat call after call; bounded, so a caller sending ever new strings only stops adding to it
_STRINGS: dict[str, bytes] = {}
_STRINGS_MAX = 4096
_STRING_CACHED_LEN = 64


class _Unframed(Exception):
    """What is being packed needs the codec (the caller falls back to it)."""


class _Packer:
    """Tagged values into ``parts``; arrays into ``buffers`` at 8-aligned offsets of the buffer section."""

    __slots__ = ("parts", "buffers", "offsets", "size", "known")

    def __init__(self, known_meshes: set[str] | frozenset[str]):
        self.parts: list[bytes] = []
        self.buffers: list[np.ndarray] = []
        self.offsets: list[int] = []
        self.size = 0
        self.known = known_meshes

    def value(self, v: Any, depth: int = 0) -> None:
        t = type(v)
        put = self.parts.append
        if t is float:
            put(b"d" + _F64.pack(v))
        elif t is str:
            self.string(v)
        elif v is None:
            put(_NONE)
        elif t is bool:
            put(_TRUE if v else _FALSE)
        elif t is int:
            if _INT64_MIN <= v <= _INT64_MAX:
                put(b"i" + _I64.pack(v))
            else:
                self.json(v)
        elif t is list or t is tuple:
            if depth > _MAX_DEPTH:
                raise _Unframed
            if t is list and (all(type(x) in _JSON_SCALARS for x in v) or len(v) > _SHORT
                              and all(type(x) in _SCALARS for x in v)) and self.json(v, nan_ok=False):
                return  # a list of scalars (finite floats when long): one JSON value
            put((b"l" if t is list else b"u") + _U32.pack(len(v)))
            for x in v:
                if type(x) is float:
                    put(b"d" + _F64.pack(x))
                else:
                    self.value(x, depth + 1)
        elif t is dict:
            if not v:
                put(_EMPTY)
                return
            if depth > _MAX_DEPTH:
                raise _Unframed
            if (all(type(x) in _JSON_SCALARS for x in v.values()) or len(v) > _SHORT
                    and all(type(x) in _SCALARS for x in v.values())) and is_plain(v) and self.json(v, nan_ok=False):
                return
            self.mapping(v, depth)
        elif t is np.ndarray:
            self.array(v)
        elif t is Field:
            self.field(v)
        elif t is TimeStep:
            if type(v.number) is not int or not _INT64_MIN <= v.number <= _INT64_MAX:
                raise _Unframed
            put(_TS.pack(b"T", v.number, v.time, v.dt, v.targetTime))
        elif t is Property:
            put(b"P")
            self.string(v.quantity)
            self.value(v.value, depth + 1)
            self.unit(v.unit)
            put(_F64.pack(v.time))
        else:
            self.other(v, depth)

    def batch(self, entries: Any) -> None:
        """A batch's ``[[method, args, kwargs], ...]`` (what ``batch_entries`` makes): tag B, uint32 count, then
        per call its method index (uint8), args and kwargs as values."""
        if type(entries) is not list:
            raise _Unframed
        self.parts.append(b"B" + _U32.pack(len(entries)))
        for entry in entries:
            if type(entry) is not list or len(entry) != 3 or type(entry[1]) is not list or type(entry[2]) is not dict:
                raise _Unframed  # the codec carries it and the app names what is wrong
            index = _METHOD_INDEX.get(entry[0]) if type(entry[0]) is str else None
            if index is None:
                raise _Unframed
            self.parts.append(bytes((index,)))
            self.value(entry[1], 2)
            self.value(entry[2], 2)

    def other(self, v: Any, depth: int) -> None:
        """numpy scalars as the Python numbers the codec makes of them; objects with ``to_dict``."""
        if isinstance(v, np.bool_):
            self.value(bool(v))
        elif isinstance(v, np.integer):
            self.value(int(v))
        elif isinstance(v, np.floating):
            self.value(float(v))
        elif not isinstance(v, (Mesh, Field, TimeStep, Property, np.ndarray, list, tuple, dict, str)) \
                and callable(getattr(v, "to_dict", None)):
            self.value(v.to_dict(), depth + 1)
        else:  # subclasses of the above, anything else: the codec encodes it or names what it cannot
            raise _Unframed

    def string(self, s: str) -> None:
        packed = _STRINGS.get(s)
        if packed is None:
            packed = _packed_string(s)
        self.parts.append(packed)

    def unit(self, unit: str | None) -> None:
        if unit is None:
            self.parts.append(_NONE)
        elif type(unit) is str:
            self.string(unit)
        else:
            raise _Unframed

    def json(self, v: Any, nan_ok: bool = True) -> bool:
        """``v`` as one JSON value; False (nothing packed) for a non-finite float when not ``nan_ok``."""
        try:
            b = json_bytes(v)
        except ValueError:
            if nan_ok:
                raise
            return False
        self.parts.append(b"j" + _U32.pack(len(b)) + b)
        return True

    def mapping(self, d: dict, depth: int) -> None:
        put = self.parts.append
        put(b"m" + _U32.pack(len(d)))
        strings = _STRINGS
        for k, x in d.items():
            if type(k) is not str:
                raise _Unframed  # the codec names the bad key
            packed = strings.get(k)
            if packed is None:  # '$' strings are never cached: a '$' key is always looked at here
                if k[:1] == "$":
                    raise _Unframed  # the codec refuses it, naming the key
                packed = _packed_string(k)
            put(packed)
            if type(x) is float:  # the common case, without a call
                put(b"d" + _F64.pack(x))
            else:
                self.value(x, depth + 1)

    def array(self, a: np.ndarray) -> None:
        code = _DTYPE_CODE.get(a.dtype.str)
        if code is None or a.ndim > 32:
            raise _Unframed  # byte-swapped or object arrays: the codec converts or refuses them
        if not a.flags.c_contiguous:
            a = np.ascontiguousarray(a)
        self.parts.append(_ARRAY_HEAD.pack(b"a", code, a.ndim) + _SHAPES[a.ndim].pack(*a.shape, self.size))
        self.buffers.append(a)
        self.offsets.append(self.size)
        self.size += (a.nbytes + 7) & ~7

    def field(self, f: Field) -> None:
        put = self.parts.append
        put(b"F")
        self.string(f.quantity)
        put(_LOCATION_BYTE[f.location])
        self.unit(f.unit)
        put(_F64.pack(f.time))
        values, indices = f.values, f.indices
        self.array(values if type(values) is np.ndarray else np.asarray(values))
        if indices is None:
            put(_NONE)
        else:
            self.array(indices if type(indices) is np.ndarray else np.asarray(indices))
        if type(f.meta) is not dict:
            raise _Unframed
        self.value(f.meta, 1)
        if f.mesh is None:
            put(_NONE)
        else:
            h = f.mesh.content_hash
            if h not in self.known:
                raise _Unframed  # the codec sends it in full once
            b = h.encode("ascii")
            put(b"M" + _U32.pack(len(b)) + b)

    def message(self, magic: bytes, method: int, token: bytes, shm: Callable[[int], tuple | None] | None) -> bytes:
        """The frame: prefix, header and the buffers (inline, or into a chunk from ``shm(nbytes)``)."""
        chunk = shm(self.size) if shm is not None and self.size else None
        flags = 0
        if chunk is not None:
            ref, view, *done = chunk
            complete = False
            try:
                for a, off in zip(self.buffers, self.offsets):
                    if a.nbytes:
                        view[off:off + a.nbytes] = memoryview(a).cast("B")
                complete = True
            finally:
                for mark_done in done:
                    mark_done(complete)
            ref_json = json_bytes(ref)
            self.parts.insert(0, b"j" + _U32.pack(len(ref_json)) + ref_json)
            flags = _FLAG_SHM
        header = b"".join(self.parts)
        head_len = 7 + len(token) + 4 + len(header)
        out: list[bytes | memoryview] = [_PREFIX.pack(magic, method, flags, len(token)), token, _U32.pack(len(header)),
                                         header, _PADS[-head_len & 7]]
        if chunk is None:
            for a in self.buffers:
                if a.nbytes:
                    out.append(memoryview(a).cast("B"))
                    out.append(_PADS[-a.nbytes & 7])
        return b"".join(out)


def _packed_string(s: str) -> bytes:
    """``s`` packed (tag s, uint32 length, UTF-8), kept in :data:`_STRINGS` when short."""
    try:
        b = s.encode("utf-8")
    except UnicodeEncodeError:  # lone surrogates: the codec's JSON escapes them
        raise _Unframed from None
    packed = b"s" + _U32.pack(len(b)) + b
    if len(s) <= _STRING_CACHED_LEN and len(_STRINGS) < _STRINGS_MAX and s[:1] != "$":
        _STRINGS[s] = packed
    return packed


def call_frame(method: str, shm_token: str, args: list, kwargs: dict, meshes: list[str],
               known_meshes: set[str] | frozenset[str] = frozenset(),
               shm: Callable[[int], tuple | None] | None = None) -> bytes | None:
    """The request frame of ``method(*args, **kwargs)``, or None when something in it needs the codec (a mesh
    not in ``known_meshes`` — those the app holds —, an object the frame has no tag for). ``shm(nbytes)``: as
    in :func:`codec.encode`, a chunk the buffers are written to (None: inline)."""
    index = _METHOD_INDEX.get(method)
    if index is None:
        return None
    p = _Packer(known_meshes)
    try:
        if method == "batch" and len(args) == 1:
            try:
                p.parts.append(b"l\x01\0\0\0")
                p.batch(args[0])
            except _Unframed:  # not a list of [method, args, kwargs]: as any other argument
                p = _Packer(known_meshes)
                p.value(list(args))
        else:
            p.value(list(args))
        p.mapping(kwargs, 0)
        p.json(meshes)
    except (_Unframed, RecursionError, struct.error, TypeError, ValueError):  # the codec names what is wrong
        return None
    return p.message(CALL_MAGIC, index, shm_token.encode("ascii"), shm)


def reply_frame(value: Any, known_meshes: set[str] | frozenset[str] = frozenset(),
                inline_max: int | None = None) -> bytes | None:
    """The reply frame of ``{"ok": value}`` with its buffers inline, or None when ``value`` needs the codec or
    its buffers come to ``inline_max`` bytes or more (they go through shared memory: the codec's deferred
    reply)."""
    p = _Packer(known_meshes)
    try:
        p.value(value)
    except (_Unframed, RecursionError, struct.error, TypeError, ValueError):
        return None
    if inline_max is not None and p.size >= inline_max:
        return None
    return p.message(OK_MAGIC, 0, b"", None)


class _Unpacker:
    """Reads tagged values from ``data`` at ``pos`` (header ends at ``end``); arrays are views on ``buffers``."""

    __slots__ = ("data", "pos", "end", "buffers", "base", "size", "cache")

    def __init__(self, data: bytes, pos: int, end: int, mesh_cache: dict[str, Mesh] | None):
        self.data, self.pos, self.end = data, pos, end
        self.buffers: Any = data    # the buffer section: buffers[base:base + size]
        self.base = self.size = 0
        self.cache = mesh_cache

    def take(self, n: int) -> int:
        """Advance over n bytes; the position where they start."""
        start = self.pos
        if start + n > self.end:
            raise CodecError(f"frame header: a value at byte {start} needs {n} bytes, the header ends at {self.end}")
        self.pos = start + n
        return start

    def tag(self) -> bytes:
        return self.data[self.take(1):self.pos]

    def length_prefixed(self) -> bytes:
        pos = self.pos
        if pos + 4 > self.end:
            raise CodecError(f"frame header: a length at byte {pos} runs past the header's end {self.end}")
        stop = pos + 4 + _U32.unpack_from(self.data, pos)[0]
        if stop > self.end:
            raise CodecError(f"frame header: {stop - pos - 4} bytes at byte {pos + 4} run past the header's end {self.end}")
        self.pos = stop
        return self.data[pos + 4:stop]

    def text(self, what: str) -> str:
        pos = self.pos
        if pos >= self.end or self.data[pos] != 115:  # b"s"
            raise CodecError(f"frame header: {what} must be a string (tag 's') at byte {pos}")
        self.pos = pos + 1
        try:
            return self.length_prefixed().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CodecError(f"frame header: {what} is not valid UTF-8: {exc}") from None

    def value(self, depth: int = 0) -> Any:
        data, pos = self.data, self.pos
        if pos >= self.end:
            raise CodecError(f"frame header: a value expected at byte {pos}, the header ends there")
        tag = data[pos]
        if tag == 100 or tag == 105:  # b"d", b"i": 8 bytes
            if pos + 9 > self.end:
                raise CodecError(f"frame header: a number at byte {pos} runs past the header's end {self.end}")
            self.pos = pos + 9
            return (_F64 if tag == 100 else _I64).unpack_from(data, pos + 1)[0]
        if tag == 115 or tag == 106:  # b"s", b"j": uint32 length + UTF-8
            self.pos = pos + 1
            raw = self.length_prefixed()
            try:
                text = raw.decode("utf-8")
                if tag == 115:
                    return text
                value = json_value(text)
            except (ValueError, RecursionError) as exc:  # UnicodeDecodeError, JSONDecodeError
                raise CodecError(f"frame header: the {'string' if tag == 115 else 'JSON value'} at byte {pos} "
                                 f"is not valid: {exc}") from None
            key = reserved_key(value) if "$" in text else None  # str search: ~5x faster than b"$" in bytes
            if key is not None:
                raise CodecError(f"frame header: the JSON value at byte {pos}: {reserved_key_error(key)}")
            return value
        self.pos = pos + 1
        if tag == 110:  # b"n"
            return None
        if tag == 108 or tag == 117 or tag == 109:  # b"l", b"u", b"m"
            if depth >= _MAX_DEPTH:
                raise CodecError(f"frame header: values nested deeper than {_MAX_DEPTH}")
            count = _U32.unpack_from(data, self.take(4))[0]
            if count > self.end - self.pos:  # each item takes at least one byte
                raise CodecError(f"frame header: a container of {count} items at byte {pos} does not fit the header")
            if tag == 109:
                return self.mapping(count, depth + 1)
            end, items = self.end, []
            for _ in range(count):
                pos = self.pos
                if pos + 9 <= end and data[pos] == 100:  # b"d": a float, without a call
                    self.pos = pos + 9
                    items.append(_F64.unpack_from(data, pos + 1)[0])
                else:
                    items.append(self.value(depth + 1))
            return items if tag == 108 else tuple(items)
        if tag == 101:  # b"e"
            return {}
        if tag == 97:  # b"a"
            return self.array()
        if tag == 66:  # b"B"
            return self.batch(depth)
        if tag == 70:  # b"F"
            return self.field(depth)
        if tag == 84:  # b"T"
            number, time, dt, target = _TS_BODY.unpack_from(data, self.take(_TS_BODY.size))
            return TimeStep(number, time, dt, target)
        if tag == 80:  # b"P"
            quantity = self.text("Property.quantity")
            value = self.value(depth + 1)
            unit = self.unit("Property.unit")
            time = _F64.unpack_from(data, self.take(8))[0]
            _learn_quantity(quantity, unit, np.shape(value) if isinstance(value, np.ndarray) else ())
            return self.built("Property", Property, quantity, value, unit, time)
        if tag == 116:
            return True
        if tag == 102:
            return False
        raise CodecError(f"frame header: unknown value tag {bytes((tag,))!r} at byte {pos}")

    def mapping(self, count: int, depth: int) -> dict[str, Any]:
        """A dict's ``count`` (key, value) pairs; the keys and float / int values read here, without a call each."""
        data, end, out = self.data, self.end, {}
        for _ in range(count):
            pos = self.pos
            if pos >= end or data[pos] != 115:  # b"s"
                raise CodecError(f"frame header: a dict key must be a string (tag 's') at byte {pos}")
            if pos + 5 > end:
                raise CodecError(f"frame header: a length at byte {pos + 1} runs past the header's end {end}")
            stop = pos + 5 + _U32.unpack_from(data, pos + 1)[0]
            if stop > end:
                raise CodecError(f"frame header: {stop - pos - 5} bytes at byte {pos + 5} run past the header's end {end}")
            try:
                key = data[pos + 5:stop].decode("utf-8")
            except UnicodeDecodeError as exc:
                raise CodecError(f"frame header: a dict key is not valid UTF-8: {exc}") from None
            if stop > pos + 5 and data[pos + 5] == 36:  # b"$"
                raise CodecError(f"frame header: the dict at byte {pos}: {reserved_key_error(key)}")
            tag = data[stop] if stop < end else 0
            if (tag == 100 or tag == 105) and stop + 9 <= end:  # b"d", b"i"
                self.pos = stop + 9
                out[key] = (_F64 if tag == 100 else _I64).unpack_from(data, stop + 1)[0]
            else:
                self.pos = stop
                out[key] = self.value(depth)
        return out

    def batch(self, depth: int) -> list[list]:
        count = _U32.unpack_from(self.data, self.take(4))[0]
        if count > self.end - self.pos:
            raise CodecError(f"frame header: a batch of {count} calls does not fit the header")
        entries = []
        for i in range(count):
            index = self.data[self.take(1)]
            if index >= len(CALL_METHODS):
                raise CodecError(f"frame header: batch call {i}: method index {index} out of range (0..{len(CALL_METHODS) - 1})")
            entries.append([CALL_METHODS[index], self.value(depth + 1), self.value(depth + 1)])
        return entries

    def unit(self, what: str) -> str | None:
        if self.pos < self.end and self.data[self.pos] == 110:  # b"n"
            self.pos += 1
            return None
        return self.text(what)

    def array(self) -> np.ndarray:
        pos = self.pos
        if pos + 2 > self.end:
            raise CodecError(f"frame header: an array at byte {pos} runs past the header's end {self.end}")
        code, ndim = self.data[pos], self.data[pos + 1]
        if code >= len(_NP_DTYPES) or ndim > 32:
            raise CodecError(f"frame header: array dtype code {code} (0..{len(_NP_DTYPES) - 1}) or ndim {ndim} (≤ 32) "
                             "out of range")
        head = _SHAPES[ndim]
        if pos + 2 + head.size > self.end:
            raise CodecError(f"frame header: the array at byte {pos} runs past the header's end {self.end}")
        *shape, off = head.unpack_from(self.data, pos + 2)
        self.pos = pos + 2 + head.size
        count = 1
        for s in shape:
            if s < 0:
                raise CodecError(f"frame header: array shape {shape} has a negative extent")
            count *= s
        dtype = _NP_DTYPES[code]
        nbytes = count * dtype.itemsize
        if off + nbytes > self.size:
            raise CodecError(f"frame: array of shape {shape} ({dtype.str}, {nbytes} bytes) at offset {off} lies beyond "
                             f"the buffer section ({self.size} bytes)")
        return np.frombuffer(self.buffers, dtype, count, self.base + off).reshape(shape)

    def field(self, depth: int) -> Field:
        quantity = self.text("Field.quantity")
        loc = self.data[self.take(1)]
        if loc >= len(_LOCATIONS):
            raise CodecError(f"frame header: Field location code {loc} out of range (0..{len(_LOCATIONS) - 1})")
        unit = self.unit("Field.unit")
        time = _F64.unpack_from(self.data, self.take(8))[0]
        if self.tag() != b"a":
            raise CodecError("frame header: Field.values must be an array (tag 'a')")
        values = self.array()
        tag = self.tag()
        if tag not in (b"a", b"n"):
            raise CodecError("frame header: Field.indices must be an array or None")
        indices = self.array() if tag == b"a" else None
        meta = self.value(depth + 1)
        if type(meta) is not dict:
            raise CodecError(f"frame header: Field.meta must be a dict, got {type(meta).__name__}")
        tag = self.tag()
        if tag == b"n":
            mesh = None
        elif tag == b"M":
            h = self.length_prefixed().decode("ascii", "replace")
            if self.cache is None or h not in self.cache:
                raise MeshMissing(h)
            mesh = self.cache[h]
        else:
            raise CodecError(f"frame header: Field.mesh must be None or a mesh reference (tag 'M'), got tag {tag!r}")
        _learn_quantity(quantity, unit, values.shape[1:])
        return self.built("Field", Field, quantity, values, _LOCATIONS[loc], unit, time, mesh, indices, meta)

    @staticmethod
    def built(what: str, cls: type, *args: Any) -> Any:
        try:
            return cls(*args)
        except (ValueError, TypeError, KeyError) as exc:  # a Field failing its validation (InvalidInput, unknown quantity)
            raise CodecError(f"frame: {what}: {exc}") from exc


def _open(data: bytes, magic: bytes, mesh_cache: dict[str, Mesh] | None,
          shm: Callable[[Any], np.ndarray] | None) -> tuple[_Unpacker, int, bytes]:
    """The unpacker of a frame positioned at its header's first value (past an shm ref), its method index and token."""
    n = len(data)
    if n < 11:
        raise CodecError(f"call frame: shorter than its prefix ({n} bytes)")
    magic_got, method, flags, token_len = _PREFIX.unpack_from(data)
    if magic_got != magic:
        raise CodecError(f"call frame: magic {magic_got!r}, expected {magic!r}")
    if token_len not in (0, 16) or flags & ~_FLAG_SHM:
        raise CodecError(f"call frame: token length {token_len} (expected 0 or 16) or unknown flags {flags:#x}")
    token = data[7:7 + token_len]
    if token and not token.isalnum():
        raise CodecError("call frame: shm token must be ASCII letters and digits")
    if n < 11 + token_len:
        raise CodecError(f"call frame: shorter than its prefix ({n} bytes)")
    header_len = _U32.unpack_from(data, 7 + token_len)[0]
    start = 11 + token_len
    end = start + header_len
    if end > n:
        raise CodecError(f"call frame: header of {header_len} bytes exceeds the frame ({n} bytes)")
    u = _Unpacker(data, start, end, mesh_cache)
    if flags & _FLAG_SHM:
        if shm is None:
            raise CodecError("call frame: the buffers are in shared memory, which this receiver does not read")
        u.buffers = shm(u.value())
        u.size = len(u.buffers)
    else:
        u.base = end + (-end & 7)
        u.size = max(0, n - u.base)
    return u, method, token


def _finish(u: _Unpacker, what: str) -> None:
    if u.pos != u.end:
        raise CodecError(f"{what}: {u.end - u.pos} bytes after the header's last value")


def parse_call(data: bytes, mesh_cache: dict[str, Mesh] | None = None,
               shm: Callable[[Any], np.ndarray] | None = None) -> tuple[str, str, list, dict, list[str]]:
    """``(method, shm token, args, kwargs, meshes)`` of a request frame; ``mesh_cache`` resolves mesh
    references (:class:`~mupif_lite.codec.MeshMissing` when one is not there), ``shm(ref)`` opens a chunk."""
    u, method, token = _open(data, CALL_MAGIC, mesh_cache, shm)
    if method >= len(CALL_METHODS):
        raise CodecError(f"call frame: method index {method} out of range (0..{len(CALL_METHODS) - 1})")
    try:
        args, kwargs, meshes = u.value(), u.value(), u.value()
    except (struct.error, IndexError, OverflowError, MemoryError) as exc:
        raise CodecError(f"call frame: {exc}") from None
    if type(args) is not list or type(kwargs) is not dict or type(meshes) is not list \
            or not all(type(h) is str for h in meshes):
        raise CodecError("call frame: expected args (list), kwargs (dict), meshes (list of str)")
    _finish(u, "call frame")
    return CALL_METHODS[method], token.decode("ascii"), args, kwargs, meshes


def parse_reply(data: bytes, mesh_cache: dict[str, Mesh] | None = None) -> Any:
    """The value of a reply frame (``data`` starts with :data:`OK_MAGIC`)."""
    u, _, _ = _open(data, OK_MAGIC, mesh_cache, None)
    try:
        value = u.value()
    except (struct.error, IndexError, OverflowError, MemoryError) as exc:
        raise CodecError(f"reply frame: {exc}") from None
    _finish(u, "reply frame")
    return value
